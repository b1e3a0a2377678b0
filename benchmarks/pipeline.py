"""Pipeline caching: cold run, cached re-run and re-run with one added room of the flow `adapt`.

Data: the embedded default of `make demo` (6 target-domain rooms of 6 views, 256x512, 4 epochs).
Each repetition starts from an empty work directory. The flows run in this process against one
Prefect server that stays up (as deployments on a running stack do); the same three runs through
`mlc adapt` processes, each starting its own temporary Prefect server, are timed once beside them.

    .venv/bin/python -m benchmarks.pipeline --write     # about 10 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from benchmarks.common import write_section
from mlc.synth.generate import SynthConfig, generate_dataset

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
ROOMS, VIEWS, HEIGHT, EPOCHS = 6, 6, 256, 4
RUNS = ("cold", "cached", "added room")


def make_data(root: Path, rooms: int) -> Path:
    data = root / "data"
    generate_dataset(
        data, SynthConfig(domain="target", rooms=rooms, views=VIEWS, height=HEIGHT, split="training", seed=0)
    )
    return data


def add_room(data: Path) -> None:
    generate_dataset(data, SynthConfig(domain="target", rooms=1, views=VIEWS, height=HEIGHT, split="training", seed=99))


def three_runs(root: Path, rooms: int, adapt: Callable[[Path, Path], dict]) -> dict[str, dict]:
    """Cold, cached and added-room runs of ``adapt(data, work)`` from an empty work directory: seconds and stage
    counts."""
    data, work = make_data(root, rooms), root / "work"
    results = {}
    for name in RUNS:
        if name == "added room":
            add_room(data)
        start = time.perf_counter()
        summary = adapt(data, work)
        results[name] = {"seconds": time.perf_counter() - start, "stages": summary["stages"]}
    return results


def in_process(root: Path, rooms: int, epochs: int) -> dict[str, dict]:
    """The three runs in this process, against the Prefect server that is running."""
    from flows.adapt import run_adapt

    return three_runs(root, rooms, lambda data, work: run_adapt(data_dir=str(data), workdir=str(work), epochs=epochs))


def through_cli(root: Path, rooms: int, epochs: int) -> dict[str, float]:
    """The three runs as `mlc adapt` processes (each with its own temporary Prefect server): seconds."""
    command = [str(Path(sys.executable).parent / "mlc"), "adapt", "--epochs", str(epochs), "--json"]

    def adapt(data: Path, work: Path) -> dict:
        done = subprocess.run([*command, str(data), "--workdir", str(work)], check=True, capture_output=True, text=True)
        return json.loads(done.stdout)

    return {name: run["seconds"] for name, run in three_runs(root, rooms, adapt).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="2 rooms, 1 epoch, one repetition (a smoke run)")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    rooms, epochs, repeats = (2, 1, 1) if args.quick else (ROOMS, EPOCHS, args.repeats)

    from prefect.testing.utilities import prefect_test_harness

    runs = []
    with prefect_test_harness(server_startup_timeout=120):
        for _ in range(repeats):
            with tempfile.TemporaryDirectory() as root:
                runs.append(in_process(Path(root), rooms, epochs))
    with tempfile.TemporaryDirectory() as root:
        cli = through_cli(Path(root), rooms, epochs)
    median = {name: float(np.median([r[name]["seconds"] for r in runs])) for name in RUNS}
    report = {
        "median_seconds": median,
        "cached_over_cold": median["cached"] / median["cold"],
        "added_over_cold": median["added room"] / median["cold"],
        "stages": {name: runs[-1][name]["stages"] for name in RUNS},
        "cli_seconds": cli,
        "runs": runs,
    }
    print(json.dumps(report, indent=1))
    if args.write and not args.quick:
        write_section("pipeline", render(report, repeats), page="pipeline")


def render(report: dict, repeats: int) -> str:
    median, cli, stages = report["median_seconds"], report["cli_seconds"], report["stages"]

    def counts(name: str) -> str:
        return ", ".join(f"{stage} {c['computed']}/{c['cached']}" for stage, c in stages[name].items())

    rows = [
        f"| {name} | {median[name]:.1f} | {median[name] / median['cold']:.2f} | {cli[name]:.1f} | {counts(name)} |"
        for name in RUNS
    ]
    return "\n".join(
        [
            "## Pipeline: cold, cached and one added room (flow `adapt`)",
            "",
            (
                f"The embedded default of `make demo`: {ROOMS} target-domain rooms of {VIEWS} views,"
                f" {HEIGHT}x{2 * HEIGHT},"
                f" {EPOCHS} epochs, one learning rate; the added room has {VIEWS} views. In-process runs against one"
                f" running Prefect server, median of {repeats} repetitions from an empty work directory; `mlc adapt`"
                " processes (each starting a temporary Prefect server) timed once. Command: `.venv/bin/python"
                " -m benchmarks.pipeline --write`."
            ),
            "",
            (
                "| run | seconds (median) | / cold | `mlc adapt` seconds | tasks computed/cached per stage"
                " |\n|---|---:|---:|---:|---|"
            ),
            *rows,
            "",
            (
                f"Cached re-run / cold run: **{report['cached_over_cold']:.2f}** (target at most 0.20). One added room"
                f" /"
                f" cold run: {report['added_over_cold']:.2f} (its ingest, infer and pseudo-label tasks, and the"
                f" fine-tune"
                " and scoring, whose data changed). Through `mlc adapt` the cached re-run is"
                f" {cli['cached'] / cli['cold']:.2f} of the cold one: nearly all of its {cli['cached']:.0f} s is the"
                " process and its temporary Prefect server starting; on a running stack (deployments) the in-process"
                " figures apply."
            ),
        ]
    )


if __name__ == "__main__":
    main()
