"""Helpers shared by the benchmark scripts: timing, machine description, the experiments' sections."""

from __future__ import annotations

import argparse
import csv
import os
import platform
import re
import resource
import subprocess
import sys
import threading
import time
from datetime import date
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from mlc.atomic import write_text_atomic

REPO = Path(__file__).resolve().parent.parent
BENCHMARKS_MD = REPO / "BENCHMARKS.md"  # the report (benchmarks.report)
EXPERIMENTS = REPO / "docs" / "experiments"  # the history the report is made from, one page per topic


def run_again(module: str, *arguments: str, **options) -> subprocess.CompletedProcess:
    """Run benchmark ``module`` (its ``__spec__.name``) with ``arguments`` in a fresh process, as
    ``python -m`` from the repository root; ``options`` go to :func:`subprocess.run` (``check`` is on)."""
    return subprocess.run([sys.executable, "-m", module, *arguments], cwd=REPO, check=True, **options)


def median_seconds(run: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``repeats`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    times.sort()
    return times[len(times) // 2]


def resident_mib() -> float:
    """Current resident set size of this process."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * resource.getpagesize() / 2**20


def peak_memory_added(run: Callable[[], object], interval_s: float = 0.001) -> tuple[object, float]:
    """Run ``run()`` while sampling resident memory; returns its result and the peak MiB above the start."""
    before = resident_mib()
    peak = [before]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(interval_s):
            peak[0] = max(peak[0], resident_mib())

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        result = run()
    finally:
        done.set()
        sampler.join()
    return result, max(peak[0], resident_mib()) - before


def machine() -> str:
    """One line naming the CPU, core count, memory and Python of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {memory_gib:.0f} GiB, Python {platform.python_version()}"


def git_revision() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def stamp(stored: bool = False) -> str:
    """When, at which commit and on which machine a section was measured; for one ``stored`` (rendered again from
    stored results, which name their own commits) when and at which commit it was rendered."""
    if stored:
        return f"_Rendered {date.today().isoformat()} at commit {git_revision()} from the stored results._"
    return f"_Measured {date.today().isoformat()} at commit {git_revision()} on {machine()}._"


def replace_section(path: Path, name: str, text: str) -> None:
    """Replace the block between ``<!-- name:start -->`` and ``<!-- name:end -->`` of ``path`` with ``text`` (append it
    where there is none), atomically."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    block = f"{start}\n{text.strip()}\n{end}"
    old = path.read_text()
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.DOTALL)
    new = pattern.sub(lambda _: block, old) if pattern.search(old) else old.rstrip() + "\n\n" + block + "\n"
    write_text_atomic(path, new)


def write_section(name: str, body: str, page: str, stored: bool = False) -> None:
    """Write a benchmark's section ``name`` into ``docs/experiments/<page>.md``, stamped (:func:`stamp`)."""
    path = EXPERIMENTS / f"{page}.md"
    if not path.exists():
        pages = ", ".join(sorted(p.stem for p in EXPERIMENTS.glob("*.md")))
        raise FileNotFoundError(f"{path}: no such experiments page (there are: {pages})")
    replace_section(path, name, f"{stamp(stored)}\n\n{body}")


def store_files(paths: Iterable[Path], destination: Path) -> None:
    """Copy each of ``paths`` that exists into ``destination`` (atomically, by name): a benchmark's per-run files
    kept in the repository beside the tables made from them."""
    destination.mkdir(parents=True, exist_ok=True)
    for path in paths:
        if path.exists():
            write_text_atomic(destination / path.name, path.read_text())


def spearman(a: list[float], b: list[float]) -> float:
    """Spearman rank correlation (no ties expected); NaN for fewer than three pairs."""
    ranks_a, ranks_b = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ranks_a, ranks_b)[0, 1]) if len(a) > 2 else float("nan")


def points(value: float) -> str:
    """``value`` in signed points of 2D IoU, one decimal; a value that rounds to zero prints +0.0, never -0.0."""
    return f"{round(100 * value, 1) + 0.0:+.1f}"


def verdict(met: bool) -> str:
    """A target's verdict in a table."""
    return "met" if met else "**MISSED**"


def seed_arguments(description: str) -> tuple[argparse.Namespace, tuple[int, ...]]:
    """A benchmark's ``--dev`` and ``--write`` and the seeds they mean: the first three dev seeds with ``--dev``, else
    the first three test seeds."""
    from benchmarks.protocol import benchmark_seeds

    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dev", action="store_true", help="the dev seeds (0-2); the default reports the test seeds")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    return args, benchmark_seeds("dev" if args.dev else "test", 3)


def write_rows(path: Path, rows: list[dict]) -> None:
    """Per-frame or per-room result rows as a CSV file, every key of any row in the header (a row without one leaves
    its cell empty), written whole or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial")  # renamed when whole: a failed run leaves the last file as it was
    with open(partial, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(key for row in rows for key in row)))
        writer.writeheader()
        writer.writerows(rows)
    partial.replace(path)


def cell(text: str) -> int | float | str:
    """One CSV cell as the value :func:`write_rows` was given: an int, a float or the text."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def read_rows(path: Path) -> list[dict]:
    """The rows :func:`write_rows` wrote, each with the keys it had (an empty cell is a key the row did not have)."""
    with open(path, newline="") as handle:
        return [{key: cell(text) for key, text in row.items() if text != ""} for row in csv.DictReader(handle)]
