"""The tables of BENCHMARKS.md, rendered from the stored results of the benchmarks (never re-measured here).

BENCHMARKS.md is the report: what the default pipeline achieves on the test seeds, one short section per topic. Its
tables sit between ``<!-- report_<name>:start -->`` and ``<!-- report_<name>:end -->`` and are made by this module
from the per-run and per-room results in ``benchmarks/results/``; the text around them is written by hand. The history
of every experiment (each benchmark's own section, dev and test) is in ``docs/experiments/``.

    .venv/bin/python -m benchmarks.report            # print the tables
    .venv/bin/python -m benchmarks.report --write    # and put them into BENCHMARKS.md

``tests/test_report.py`` renders them again and checks that BENCHMARKS.md holds exactly these tables.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks import adversarial, camera_heights, floor_plan, upright
from benchmarks.common import BENCHMARKS_MD, REPO, points, read_rows, replace_section
from benchmarks.selection import run_part
from benchmarks.selection_tables import ceiling_table, over_seeds, paired_rooms, picks_against, seed_means
from mlc.recipe import ADAPT_LEARNING_RATE
from mlc.selection import DEFAULT_SELECTION

RESULTS = REPO / "benchmarks" / "results"

# The adaptation table's rows: (part of benchmarks.selection, capture, what it is), all on the test seeds.
ADAPTATION_ROWS = (
    ("test_default_adapt", "sparse, mode+L1", "`mlc adapt` defaults, sparse capture (40 rooms x 6 views)"),
    ("test_default_adapt", "dense, mode+L1", "`mlc adapt` defaults, dense capture (16 rooms x 24 views)"),
    ("test_paper_recipe", "sparse, median+WBC", "the paper's recipe (median + WBC), sparse"),
    ("test_paper_recipe", "dense, median+WBC", "the paper's recipe (median + WBC), dense"),
    ("test_mean_teacher", "sparse, SSLayout360-ST", "SSLayout360-ST (mean teacher), sparse"),
    ("test_mean_teacher", "dense, SSLayout360-ST", "SSLayout360-ST (mean teacher), dense"),
    ("test_bound", "sparse, supervised", "supervised bound (labels; best checkpoint held out), sparse"),
    ("test_bound", "dense, supervised", "supervised bound (labels; best checkpoint held out), dense"),
    ("test_real_capture", "exact, mode+L1", "`mlc adapt` defaults, 20 x 24 captured exactly"),
    ("test_real_capture", "real-capture, mode+L1", "the same rooms under `--preset real-capture`"),
    ("test_real_capture_upright", "real-capture upright, mode+L1", "the same, turned upright first (align stage)"),
)


# The paired comparisons: (part, capture, the capture it is compared with, what the difference is), test seeds.
DIFFERENCE_ROWS = (
    ("test_paper_recipe", "sparse, mode+L1", "sparse, median+WBC", "defaults minus the paper's recipe, sparse"),
    ("test_paper_recipe", "dense, mode+L1", "dense, median+WBC", "defaults minus the paper's recipe, dense"),
    ("test_mean_teacher", "sparse, mode+L1", "sparse, SSLayout360-ST", "defaults minus SSLayout360-ST, sparse"),
    ("test_mean_teacher", "dense, mode+L1", "dense, SSLayout360-ST", "defaults minus SSLayout360-ST, dense"),
    ("test_real_capture", "real-capture, mode+L1", "exact, mode+L1", "`--preset real-capture` minus the exact capture"),
    (
        "test_real_capture_upright",
        "real-capture upright, mode+L1",
        "real-capture, mode+L1",
        "the preset turned upright minus the preset as it is",
    ),
)


def adaptation_row(runs: list[dict], capture: str, what: str) -> str:
    """One capture's runs: held-out 2D IoU before and after, the gains with t intervals over seeds, the pick's gap."""
    chosen = [r for r in runs if r["capture"] == capture]
    pairs = paired_rooms(chosen, capture, chosen[0]["selection"])
    supervised = chosen[0]["method"] == "supervised"
    # The bound reads labels to pick: its best checkpoint held out, so it has no gap and no label-free adapted rooms.
    held_out = (
        {s: (best, pairs["held_out"][s][1]) for s, (best, _) in pairs["below"].items()}
        if supervised
        else pairs["held_out"]
    )
    before = np.mean([np.mean(start) for _, start in held_out.values()])
    after = np.mean([np.mean(picked) for picked, _ in held_out.values()])
    gains, adapted, gaps = seed_means(held_out), seed_means(pairs["adapted"]), seed_means(pairs["below"])
    return (
        f"| {what} | {100 * before:.1f} → {100 * after:.1f} | {over_seeds(gains)} | {' / '.join(map(points, gains))}"
        f" | {'' if supervised else over_seeds(adapted)} |"
        f" {'(picked by labels)' if supervised else f'{100 * np.median(gaps):.1f}'} |"
    )


def adaptation_table(work: Path = RESULTS / "selection") -> list[str]:
    """The headline: every method and capture of :data:`ADAPTATION_ROWS` on its test seeds, from the stored runs."""
    lines = [
        (
            "| what (test seeds 10-14) | held-out 2D IoU, pre-trained → pick (%) | held-out gain, points [95% t"
            " interval over seeds] | per seed | adapted-room gain [95% t interval over seeds] | pick below the best"
            " checkpoint held out, median seed (points) |"
        ),
        "|---|---:|---:|---|---:|---:|",
    ]
    parts: dict[str, list[dict]] = {}
    commits: set[str] = set()
    for part, capture, what in ADAPTATION_ROWS:
        runs = parts.setdefault(part, run_part(part, work, train=False))
        commits |= {r["commit"] for r in runs if r["capture"] == capture}
        lines.append(adaptation_row(runs, capture, what))
    return [*lines, "", f"Runs recorded at commits {', '.join(sorted(commits))}."]


def differences_table(work: Path = RESULTS / "selection") -> list[str]:
    """Each comparison of :data:`DIFFERENCE_ROWS`: one pick minus the other, room by room, the seed as the unit."""
    lines = [
        (
            "| comparison (test seeds 10-14, each at its label-free pick) | held-out, points [95% t interval over"
            " seeds] | per seed | adapted rooms, points [95% t interval over seeds] | per seed |"
        ),
        "|---|---:|---|---:|---|",
    ]
    for part, capture, baseline, what in DIFFERENCE_ROWS:
        runs = run_part(part, work, train=False)
        pairs = picks_against(runs, capture, baseline, runs[0]["selection"])
        held_out, adapted = seed_means(pairs["held_out"]), seed_means(pairs["adapted"])
        lines.append(
            f"| {what} | {over_seeds(held_out)} | {' / '.join(map(points, held_out))} | {over_seeds(adapted)} |"
            f" {' / '.join(map(points, adapted))} |"
        )
    return lines


# The runs whose picks the ceiling table explains: the captures under each condition, dev (where the cause was looked
# for) and test (the reported runs), each run once.
CEILING_PARTS = {"dev": ("conditions_adapt", "real_capture"), "test": ("test_real_capture_upright", "test_anchored")}


def ceiling(split: str, work: Path = RESULTS / "selection") -> list[str]:
    """:func:`benchmarks.selection_tables.ceiling_table` over the runs of :data:`CEILING_PARTS`'s ``split``, at the
    default rate."""
    runs = {}
    for part in CEILING_PARTS[split]:
        for run in run_part(part, work, train=False):
            if run["lr"] == ADAPT_LEARNING_RATE:
                runs.setdefault((run["capture"], run["seed"]), run)
    return ceiling_table(list(runs.values()), DEFAULT_SELECTION)


def stored(name: str) -> list[dict]:
    return read_rows(RESULTS / name)


def tables() -> dict[str, list[str]]:
    """Every table of the report by its block's name."""
    return {
        "adaptation": adaptation_table(),
        "differences": differences_table(),
        "ceiling_dev": ceiling("dev"),
        "ceiling_test": ceiling("test"),
        "floor_plans": floor_plan.summary_rows([r for r in stored("floor_plan_rooms.csv") if r["plan"] == "walls"]),
        "upright": upright.summary_lines(stored("upright_frames.csv")),
        "camera_heights": camera_heights.summary_lines(stored("camera_heights_frames.csv")),
        "selection_scores": adversarial.summary(stored("adversarial_rooms_test.csv")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="put the tables into BENCHMARKS.md")
    args = parser.parse_args()
    for name, lines in tables().items():
        print(f"{name}:", *lines, "", sep="\n")
        if args.write:
            replace_section(BENCHMARKS_MD, f"report_{name}", "\n".join(lines))


if __name__ == "__main__":
    main()
