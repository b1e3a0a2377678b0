"""How the flow `adapt` grows with rooms: cold run, cached re-run and one added room at 1 to 1,000 rooms.

Tiny frames (4 views at 64x128, resized to the model's 256x512 as always), 1 epoch, one learning
rate, so that orchestration and I/O dominate; the rooms come without labels, as a user's capture
does (``--labelled`` keeps them: the score stage then evaluates every checkpoint on every room).
One Prefect server (`prefect server start`, SQLite, on 127.0.0.1) serves every run, as a
deployment's runs on a running stack; each size runs in its own process, so its peak memory is its
own. Per size and run: wall time, seconds per room per stage (the Prefect task runs' own run time
summed over the stage's tasks, divided by the rooms), peak resident memory of the flow process,
task runs created, files written and the work directory's size.
With ``--profile`` each run of the largest size is sampled by py-spy (20 Hz, not pausing the
process), and a table says where each run's time went.

    # 1, 10, 100 and 1,000 rooms: about an hour on 2 cores
    .venv/bin/python -m benchmarks.pipeline_scale --profile --write
    .venv/bin/python -m benchmarks.pipeline_scale --sizes 1 10  # a smoke run
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Iterator

from benchmarks.common import run_again, write_section
from flows.servers import prefect_server
from flows.stages import STAGES
from flows.tasking import ROOMS_PER_TASK

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
VIEWS, HEIGHT, EPOCHS = 4, 64, 1
SIZES = (1, 10, 100, 1000)
RUNS = ("cold", "cached", "added room")
# Task run names start with their stage's name (the run name templates of flows/stages.py, up to their first field).
STAGE_PREFIXES = {stage.name: stage.task.task_run_name.split("{")[0] for stage in STAGES}
TARGETS = {
    "cold_marginal_s": 0.6,
    "cached_marginal_s": 0.030,
    "linearity": 1.2,
    "cached_1000_s": 60.0,
    "added_over_cold_1_plus_fine_tune": 2.0,
    "peak_gib": 2.0,
}


def make_data(data: Path, rooms: int, labelled: bool, seed: int = 0) -> None:
    """Target-domain rooms; unless ``labelled``, without their label files, as a user's capture comes
    (the score stage then has no GT metrics to compute, so it runs no model)."""
    from mlc.synth.generate import SynthConfig, generate_dataset

    generate_dataset(
        data, SynthConfig(domain="target", rooms=rooms, views=VIEWS, height=HEIGHT, split="training", seed=seed)
    )
    if not labelled:
        shutil.rmtree(data / "labels", ignore_errors=True)


def folder_stats(folder: Path) -> tuple[int, int]:
    """Files under ``folder`` and their bytes."""
    files = [p for p in folder.rglob("*") if p.is_file()]
    return len(files), sum(p.stat().st_size for p in files)


def task_runs_of_last_flow_run() -> tuple[list, float]:
    """The task runs of the newest flow run on the server, once the server has recorded all of them,
    and the seconds it needed for that after the flow returned. Task runs reach the server as events;
    the next run starts only when their count has stopped growing, so it does not share the CPU with
    the server catching up (a cached 100-room run took 41 s instead of 7 s right after a cold one)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId
    from prefect.client.schemas.sorting import FlowRunSort

    start = time.perf_counter()
    with get_client(sync_client=True) as client:
        (flow_run,) = client.read_flow_runs(sort=FlowRunSort.START_TIME_DESC, limit=1)
        of_flow_run = FlowRunFilter(id=FlowRunFilterId(any_=[flow_run.id]))
        counts = [-1]
        while len(counts) < 3 or counts[-1] != counts[-3] and time.perf_counter() - start < 300:
            time.sleep(1)
            counts.append(
                client.request(
                    "POST",
                    "/task_runs/count",
                    json={"flow_runs": of_flow_run.model_dump(mode="json", exclude_unset=True)},
                ).json()
            )
        caught_up = time.perf_counter() - start - 2  # the last two polls only confirmed it
        runs, page = [], 200
        while batch := client.read_task_runs(flow_run_filter=of_flow_run, limit=page, offset=len(runs)):
            runs.extend(batch)
            if len(batch) < page:
                break
    return runs, max(caught_up, 0.0)


def stage_seconds(task_runs: list) -> dict[str, float]:
    """Run time summed per stage."""
    seconds: Counter[str] = Counter()
    for run in task_runs:
        stage = next((s for s, prefix in STAGE_PREFIXES.items() if run.name.startswith(prefix)), "other")
        seconds[stage] += run.total_run_time.total_seconds()
    return dict(seconds)


@contextlib.contextmanager
def sampled(profile: Path | None) -> Iterator[None]:
    """py-spy sampling this process (every thread, 20 Hz, without pausing it) into ``profile``; nothing if None."""
    if profile is None:
        yield
        return
    command = [
        str(Path(sys.executable).parent / "py-spy"),
        "record",
        "--pid",
        str(os.getpid()),
        "--rate",
        "20",
        "--nonblocking",
        "--format",
        "raw",
        "-o",
        str(profile),
    ]
    spy = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1)  # attached
    try:
        yield
    finally:
        spy.send_signal(signal.SIGINT)  # py-spy writes its file on Ctrl-C
        spy.wait(timeout=60)


def child(rooms: int, root: Path, profile: bool, labelled: bool, rooms_per_task: int) -> dict:
    """Cold, cached and added-room runs of ``rooms`` rooms in this process (the server is PREFECT_API_URL)."""
    from flows.adapt import run_adapt

    data, work = root / "data", root / "work"
    make_data(data, rooms, labelled)
    results = {}
    for name in RUNS:
        if name == "added room":
            make_data(data, 1, labelled, seed=99)
        files_before, _ = folder_stats(work) if work.exists() else (0, 0)
        samples = root / f"profile-{name.replace(' ', '-')}.txt" if profile else None
        with sampled(samples):
            start = time.perf_counter()  # py-spy's attaching and writing its file stay out of the time
            summary = run_adapt(data_dir=str(data), workdir=str(work), epochs=EPOCHS, rooms_per_task=rooms_per_task)
            seconds = time.perf_counter() - start
        task_runs, caught_up = task_runs_of_last_flow_run()
        files, size = folder_stats(work)
        results[name] = {
            "seconds": seconds,
            "server_catch_up_s": caught_up,
            "stages": summary["stages"],
            "stage_seconds": stage_seconds(task_runs),
            "task_runs": len(task_runs),
            "files_written": files - files_before,
            "workdir_mib": size / 2**20,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            **({"hotspots": where_time_goes(samples)} if samples else {}),
        }
        print(f"[{rooms} rooms] {name}: {seconds:.1f} s", file=sys.stderr, flush=True)
    results["tables"] = query_tables(Path(summary["tables"]))
    return results


def query_tables(tables: Path) -> dict[str, dict]:
    """Per table, its files and the seconds of one DuckDB query reading all of them whole (every
    column, into Arrow), in a fresh connection, as an analyst would run it."""
    import duckdb

    timings = {}
    for folder in sorted(p for p in tables.iterdir() if p.is_dir()):
        files = len(list(folder.glob("*/*.parquet")))
        start = time.perf_counter()
        with duckdb.connect() as connection:
            table = connection.sql(
                f"SELECT * FROM read_parquet('{folder}/*/*.parquet', union_by_name=true)"
            ).to_arrow_table()
        seconds = time.perf_counter() - start
        timings[folder.name] = {
            "files": files,
            "rows": table.num_rows,
            "rooms": len(set(table.column("room").to_pylist())),
            "seconds": seconds,
        }
    return timings


def run_size(rooms: int, api_url: str, profile: bool, labelled: bool, rooms_per_task: int) -> dict:
    """One size in a fresh process (each of its runs sampled by py-spy if ``profile``)."""
    with tempfile.TemporaryDirectory() as root:
        run_again(
            __spec__.name,
            "--child",
            str(rooms),
            "--root",
            root,
            "--rooms-per-task",
            str(rooms_per_task),
            *(["--profile"] if profile else []),
            *(["--labelled"] if labelled else []),
            env={**os.environ, "PREFECT_API_URL": api_url, "PREFECT_LOGGING_LEVEL": "WARNING"},
            stdout=subprocess.DEVNULL,
        )
        return json.loads((Path(root) / "results.json").read_text())


def where_time_goes(profile: Path, top: int = 12) -> list[tuple[str, float]]:
    """Share of the samples per library or module (the innermost frame of our own code or of a library's)."""
    owners: Counter[str] = Counter()
    total = 0
    for line in profile.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack:
            continue
        frames = stack.split(";")
        total += int(count)
        owners[owner(frames)] += int(count)
    return [(name, n / total) for name, n in owners.most_common(top)]


def owner(frames: list[str]) -> str:
    """What a sample is spent in: the innermost frame that is a library we use, or our own module."""
    libraries = (
        "torch",
        "prefect",
        "pyarrow",
        "pandas",
        "mlflow",
        "sqlalchemy",
        "httpx",
        "httpcore",
        "pydantic",
        "numpy",
        "cv2",
        "numba",
        "anyio",
        "asyncio",
        "json",
        "hashlib",
        "cloudpickle",
    )
    for frame in reversed(frames):
        location = frame[frame.rfind("(") + 1 :]
        for library in libraries:
            if f"/{library}/" in location or location.startswith(f"{library}/"):
                return library
        for ours in ("mlc/", "flows/"):
            if ours in location:
                module = location.split(ours, 1)[1].split(":", 1)[0]
                return f"{ours}{module}"
    return "other"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument(
        "--profile",
        action="store_true",
        help="sample each run of the largest size with py-spy and report where its time went",
    )
    parser.add_argument(
        "--labelled",
        action="store_true",
        help="keep the rooms' label files (the score stage then evaluates every checkpoint on them)",
    )
    parser.add_argument(
        "--rooms-per-task",
        type=int,
        default=ROOMS_PER_TASK,
        help=f"the flow's rooms per task of a per-room stage (default {ROOMS_PER_TASK}; 1 is a task per room)",
    )
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--root", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        (args.root / "results.json").write_text(
            json.dumps(child(args.child, args.root, args.profile, args.labelled, args.rooms_per_task))
        )
        return

    with tempfile.TemporaryDirectory() as home, prefect_server(Path(home)) as url:
        sizes = sorted(args.sizes)
        results = {
            rooms: run_size(rooms, url, args.profile and rooms == sizes[-1], args.labelled, args.rooms_per_task)
            for rooms in sizes
        }
    report = {"results": results, "labelled": args.labelled, "rooms_per_task": args.rooms_per_task}
    print(json.dumps(report, indent=1))
    if args.write:
        write_section(section_name(args.labelled, args.rooms_per_task), render(report), page="pipeline")


def section_name(labelled: bool, rooms_per_task: int) -> str:
    """The experiments section: one per kind of room and, besides the default, per rooms per task."""
    return (
        "pipeline_scale"
        + ("_labelled" if labelled else "")
        + ("" if rooms_per_task == ROOMS_PER_TASK else f"_{rooms_per_task}_per_task")
    )


def marginal(results: dict, run: str, small: int, large: int) -> float:
    return (results[large][run]["seconds"] - results[small][run]["seconds"]) / (large - small)


def render(report: dict) -> str:
    results = {int(k): v for k, v in report["results"].items()}
    sizes = sorted(results)
    stages = [s for s in STAGE_PREFIXES if any(s in r[run]["stage_seconds"] for r in results.values() for run in RUNS)]
    rows = []
    for rooms in sizes:
        for run in RUNS:
            r = results[rooms][run]
            per_stage = ", ".join(f"{s} {1000 * r['stage_seconds'].get(s, 0.0) / rooms:.0f}" for s in stages)
            rows.append(
                f"| {rooms} | {run} | {r['seconds']:.1f} | {1000 * r['seconds'] / rooms:.0f} |"
                f" {r['server_catch_up_s']:.0f} | {per_stage} | {r['peak_rss_mib']:.0f} | {r['task_runs']} |"
                f" {r['files_written']} | {r['workdir_mib']:.1f} |"
            )
    partial = (
        ""
        if sizes == list(SIZES)
        else f" (PARTIAL: {', '.join(map(str, sizes))} rooms of {', '.join(map(str, SIZES))})"
    )
    labelled, per_task = report.get("labelled", False), report.get("rooms_per_task", 1)
    lines = [
        (
            f"## Pipeline at building scale: cost per room (flow `adapt`), {'labelled' if labelled else 'unlabelled'}"
            f" rooms, {per_task} {'room' if per_task == 1 else 'rooms'} per task{partial}"
        ),
        "",
        f"Rooms of {VIEWS} views at {HEIGHT}x{2 * HEIGHT} (the model reads them at 256x512), "
        + (
            "with their labels, so the score stage evaluates every checkpoint on them; "
            if labelled
            else "without labels, as a user's capture comes; "
        )
        + f"{EPOCHS} epoch, one learning rate; the added room has {VIEWS} views. One Prefect server (SQLite) for all"
        " runs, each size in its own process from an empty work directory. Stage times are the Prefect task runs'"
        " run time summed over the stage (tasks run 4 at a time on threads, so they add up to more than the wall"
        " time). Server catch-up: how long after the flow returned the server took to record all of its task runs"
        " (they arrive as events); the next run waits for it. Command: `.venv/bin/python"
        " -m benchmarks.pipeline_scale"
        + (f" --sizes {' '.join(map(str, sizes))}" if partial else "")
        + ("" if per_task == ROOMS_PER_TASK else f" --rooms-per-task {per_task}")
        + (" --profile" if any("hotspots" in results[rooms][run] for rooms in sizes for run in RUNS) else "")
        + " --write"
        + (" --labelled" if labelled else "")
        + "`.",
        "",
        (
            "| rooms | run | wall s | ms per room | server catch-up s | per room per stage (ms of task run time) | peak"
            " RSS of the flow process (MiB) | task runs | files written | work directory (MiB) |"
        ),
        "|---:|---|---:|---:|---:|---|---:|---:|---:|---:|",
        *rows,
    ]
    if len(sizes) >= 2:
        small, large = sizes[-2], sizes[-1]
        cold, cached = marginal(results, "cold", small, large), marginal(results, "cached", small, large)
        linearity = results[large]["cold"]["seconds"] / (large / small * results[small]["cold"]["seconds"])
        fine_tune = results[large]["added room"]["stage_seconds"].get("fine_tune", 0.0)
        added = results[large]["added room"]["seconds"] / (results[sizes[0]]["cold"]["seconds"] + fine_tune)
        peak = max(r[run]["peak_rss_mib"] for r in results.values() for run in RUNS) / 1024

        def verdict(value: float, target: float) -> str:
            return "met" if value <= target else "missed"

        lines += [
            "",
            f"Targets (issue 16), from the {small}- and {large}-room runs:",
            "",
            "| quantity | measured | target | |",
            "|---|---:|---:|---|",
            (
                f"| a room's marginal cost, cold | {cold:.2f} s | {TARGETS['cold_marginal_s']} s |"
                f" {verdict(cold, TARGETS['cold_marginal_s'])} |"
            ),
            (
                f"| a room's marginal cost, cached | {1000 * cached:.0f} ms | {1000 * TARGETS['cached_marginal_s']:.0f}"
                f" ms | {verdict(cached, TARGETS['cached_marginal_s'])} |"
            ),
            (
                f"| cold {large} rooms / ({large // small} x cold {small} rooms) | {linearity:.2f} |"
                f" {TARGETS['linearity']} | {verdict(linearity, TARGETS['linearity'])} |"
            ),
            (
                f"| cached re-run of {large} rooms | {results[large]['cached']['seconds']:.0f} s |"
                f" {TARGETS['cached_1000_s']:.0f} s |"
                f" {verdict(results[large]['cached']['seconds'], TARGETS['cached_1000_s'])} |"
            ),
            (
                f"| one added room to {large} / (cold {sizes[0]}-room run + the fine-tune) | {added:.2f} |"
                f" {TARGETS['added_over_cold_1_plus_fine_tune']} |"
                f" {verdict(added, TARGETS['added_over_cold_1_plus_fine_tune'])} |"
            ),
            (
                f"| peak memory of the flow process | {peak:.2f} GiB | {TARGETS['peak_gib']} GiB |"
                f" {verdict(peak, TARGETS['peak_gib'])} |"
            ),
        ]
    if all("tables" in results[rooms] for rooms in sizes):
        lines += [
            "",
            (
                "The tables after the added room's run, each read whole by one DuckDB query (`SELECT * FROM"
                " read_parquet('<workdir>/tables/<table>/*/*.parquet')` into Arrow, a fresh connection; one file per"
                " room per table):"
            ),
            "",
            "| rooms | table | files | rows | query s |",
            "|---:|---|---:|---:|---:|",
            *(
                f"| {rooms} | `{name}` | {t['files']} | {t['rows']} | {t['seconds']:.2f} |"
                for rooms in sizes
                for name, t in results[rooms]["tables"].items()
            ),
        ]
    largest = results[sizes[-1]]
    if all("hotspots" in largest[run] for run in RUNS):
        shares = [{name: share for name, share in largest[run]["hotspots"]} for run in RUNS]
        names = list(dict.fromkeys(name for run in RUNS for name, _ in largest[run]["hotspots"]))
        lines += [
            "",
            (
                f"Where the {sizes[-1]}-room runs spent their time (py-spy samples of the flow process's busy threads,"
                " by the innermost frame that is a library's or one of our modules'; the biggest owners of each run):"
            ),
            "",
            f"| in | {' | '.join(RUNS)} |",
            "|---|" + "---:|" * len(RUNS),
            *(
                f"| `{name}` | {' | '.join(f'{share[name]:.0%}' if name in share else '-' for share in shares)} |"
                for name in names
            ),
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
