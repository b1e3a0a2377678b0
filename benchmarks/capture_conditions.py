"""What each real-capture condition of ``mlc synth`` costs before any adaptation (issue 26, item 2's first half).

Per dev seed, the same target rooms (``data_seed("adapted", s)``) are written once per condition:
exact and scattered (the reference), then each condition alone, then ``--preset real-capture``.
On each: the shipped model's predictions and their multi-view pseudo-labels (median, mode, ray
casting; fused with the *written* poses and camera heights, so pose errors count; the median and
mode also with votes weighted by their distance from the camera that cast them, ``d^-k``), scored
with GT 2D IoU per room. Every condition is compared with the reference room by room (the same rooms; a
walk moves the cameras, the other conditions keep them), with a 95% bootstrap interval over
seeds, then rooms (:mod:`benchmarks.protocol`). Per-room rows go to
``benchmarks/results/capture_conditions_rooms.csv``.

    .venv/bin/python -m benchmarks.capture_conditions --write   # 3 dev seeds, about 5 minutes on 2 cores
    .venv/bin/python -m benchmarks.capture_conditions --quick   # one seed, 2 rooms, nothing written
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from benchmarks.common import git_revision, points, write_section
from benchmarks.protocol import benchmark_seeds, data_seed, mean_interval, paired_interval
from mlc.align import align_split
from mlc.camera_heights import consistent_heights
from mlc.evaluation import score_predictions, score_pseudo_labels
from mlc.inference import best_device, room_predictions
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.scenes import load_split
from mlc.synth.generate import PRESETS, SynthConfig, generate_dataset

RESULTS = Path(__file__).resolve().parent / "results"
# The pseudo-labels scored: name -> (aggregate, the votes' distance power of mlc.pseudo_labels; 0: every vote alike).
LABELS: dict[str, tuple[str, float]] = {
    "median": ("median", 0.0),
    "mode": ("mode", 0.0),
    "ray_casting": ("ray_casting", 0.0),
    "median d^-2": ("median", 2.0),
    "mode d^-1": ("mode", 1.0),
    "mode d^-2": ("mode", 2.0),
    "mode d^-4": ("mode", 4.0),
}
# Each weighted label against the same aggregate with every vote alike, in the second table.
WEIGHTED = {name: aggregate for name, (aggregate, power) in LABELS.items() if power}
# Each condition alone at the preset's value (clutter, which the preset leaves off, at a third of the walls), then all.
CONDITIONS: dict[str, dict] = {
    "exact, scattered": {},
    "walk": {"placement": "walk"},
    "doorways": {"doorways": PRESETS["real-capture"]["doorways"]},
    "clutter 0.3": {"clutter": 0.3},
    "camera-height error": {"cam_h_error": PRESETS["real-capture"]["cam_h_error"]},
    "drift": {"drift": PRESETS["real-capture"]["drift"], "drift_deg": PRESETS["real-capture"]["drift_deg"]},
    "tilt": {"tilt_deg": PRESETS["real-capture"]["tilt_deg"]},
    "real-capture (all)": dict(PRESETS["real-capture"]),
}
REFERENCE = "exact, scattered"
# The conditions measured again corrected (issue 42): the panoramas turned upright (mlc.align) and the camera heights
# re-estimated from the shipped model's boundaries (mlc.camera_heights), as the pipeline can correct them.
CORRECTED = ("exact, scattered", "camera-height error", "tilt", "real-capture (all)")
ROOMS, VIEWS, HEIGHT = 6, 12, 256  # per dev seed


def condition_rooms(
    root: Path,
    condition: str,
    seed: int,
    model,
    rooms: int = ROOMS,
    views: int = VIEWS,
    height: int = HEIGHT,
    corrected: bool = False,
) -> tuple[dict, dict]:
    """The target rooms of benchmark seed ``seed`` written under ``condition`` (into ``root``), and the
    model's predictions of their frames; ``corrected``: of their upright copy, with the camera heights
    re-estimated from those predictions."""
    data = root / f"{condition.replace(' ', '_')}-s{seed}"
    config = SynthConfig(
        domain="target", rooms=rooms, views=views, height=height, seed=data_seed("adapted", seed), split="train"
    )
    if not (data / "geometry_info").is_dir():
        generate_dataset(data, replace(config, **CONDITIONS[condition]))
    if corrected:
        align_split(load_split(data, "train"), data.with_name(data.name + "-upright"))
        data = data.with_name(data.name + "-upright")
    scenes = load_split(data, "train").rooms
    predictions = room_predictions(model, scenes)
    if corrected:
        scenes = {
            name: room.with_cam_h(consistent_heights(predictions[name], room.poses, room.cam_h))
            for name, room in scenes.items()
        }
    return scenes, predictions


def condition_rows(
    root: Path, condition: str, seed: int, rooms: int, views: int, height: int, model, corrected: bool = False
) -> list[dict]:
    """Per room of ``seed`` written under ``condition`` (``corrected``: see :func:`condition_rooms`): GT 2D IoU of
    the predictions and of each pseudo-label."""
    scenes, predictions = condition_rooms(root, condition, seed, model, rooms, views, height, corrected)
    scored = {"predictions": score_predictions(scenes, predictions).per_room}
    for name, (aggregate, power) in LABELS.items():
        scored[name] = score_pseudo_labels(scenes, predictions, aggregate, distance_power=power).per_room
    return [
        {
            "condition": f"{condition}, corrected" if corrected else condition,
            "seed": seed,
            # The room's index in its stream: the same room under every condition.
            "room": name.rsplit("room", 1)[1],
            **{what: per_room[name]["iou_2d"] for what, per_room in scored.items()},
        }
        for name in scenes
    ]


def by_seed(rows: list[dict], condition: str, what: str) -> list[list[float]]:
    """``what`` per room of ``condition``, grouped by seed (rooms in their order)."""
    seeds = sorted({r["seed"] for r in rows})
    return [[r[what] for r in rows if r["condition"] == condition and r["seed"] == s] for s in seeds]


def table(rows: list[dict]) -> list[str]:
    """Per condition: each quantity's mean 2D IoU and its paired difference from the reference, with intervals."""
    whats = ("predictions", *LABELS)
    lines = [
        "| condition | "
        + " | ".join(f"{w.replace('_', ' ')}: 2D IoU (%), minus the exact capture [95% interval]" for w in whats)
        + " |",
        "|---|" + "---|" * len(whats),
    ]
    for condition in dict.fromkeys(r["condition"] for r in rows):
        cells = []
        for what in whats:
            mean = mean_interval(by_seed(rows, condition, what)).mean
            if condition == REFERENCE:
                cells.append(f"{100 * mean:.1f}")
                continue
            difference = paired_interval(by_seed(rows, condition, what), by_seed(rows, REFERENCE, what))
            cells.append(
                f"{100 * mean:.1f}, {points(difference.mean)} [{points(difference.low)}, {points(difference.high)}]"
            )
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    return lines


def labels_table(rows: list[dict]) -> list[str]:
    """Per condition, room by room: ray casting and the mode against the median (where ray casting should pay), and
    each weighted vote against the same aggregate with every vote alike."""
    pairs = [("ray_casting", "median"), ("mode", "median"), *WEIGHTED.items()]
    header = " | ".join(f"{what.replace('_', ' ')} minus {base}, points [95% interval]" for what, base in pairs)
    lines = [f"| condition | {header} |", "|---|" + "---|" * len(pairs)]
    for condition in dict.fromkeys(r["condition"] for r in rows):
        cells = []
        for what, base in pairs:
            d = paired_interval(by_seed(rows, condition, what), by_seed(rows, condition, base))
            cells.append(f"{points(d.mean)} [{points(d.low)}, {points(d.high)}]")
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="one seed, 2 rooms of 6 views; nothing written")
    parser.add_argument(
        "--write", action="store_true", help="write the section in docs/experiments and the per-room CSV"
    )
    args = parser.parse_args()
    seeds, rooms, views = ((0,), 2, 6) if args.quick else (benchmark_seeds("dev", 3), ROOMS, VIEWS)
    height = HEIGHT
    model = load_horizonnet(SHIPPED_CHECKPOINT).to(best_device())
    rows: list[dict] = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as work:
        for seed in seeds:
            for condition, corrected in [(c, False) for c in CONDITIONS] + [(c, True) for c in CORRECTED]:
                rows += condition_rows(Path(work), condition, seed, rooms, views, height, model, corrected)
                done = f"{condition}, corrected" if corrected else condition
                print(f"[{time.perf_counter() - start:5.0f} s] seed {seed}: {done}", file=sys.stderr, flush=True)
    command = "python -m benchmarks.capture_conditions" + (" --write" if args.write else "")
    body = "\n".join(
        [
            "## Capture conditions: what each costs the pre-trained model and its pseudo-labels",
            "",
            (
                f"The shipped checkpoint on target rooms of the dev seeds {', '.join(map(str, seeds))}"
                f" ({rooms} rooms x {views} views per seed, {height}x{2 * height}), each written under every"
                " condition of `mlc synth` (alone, at the value of `--preset real-capture`; clutter, which the preset"
                " leaves off, at 0.3 of the walls), then with the preset. GT 2D IoU per room, then pooled; each"
                " condition minus the exact scattered capture, room by room, with 95% bootstrap intervals over"
                " seeds, then rooms. Pseudo-labels are fused with the written poses and camera heights;"
                " `corrected`: the same rooms turned upright by `mlc align` and their camera heights re-estimated from"
                " the model's boundaries (`mlc.camera_heights`), as the pipeline can correct them. Per-room"
                f" rows: `benchmarks/results/capture_conditions_rooms.csv`. Commit {git_revision()}; run time"
                f" {(time.perf_counter() - start) / 60:.0f} min. Command: `.venv/bin/{command}`."
            ),
            "",
            *table(rows),
            "",
            (
                "Which pseudo-label pays under which condition (room by room; `d^-k`: each vote weighted by its"
                " distance from the camera that cast it, to the power -k):"
            ),
            "",
            *labels_table(rows),
        ]
    )
    print(body)
    if args.write and not args.quick:
        write_section("capture_conditions", body, page="capture")
        RESULTS.mkdir(parents=True, exist_ok=True)
        path = RESULTS / "capture_conditions_rooms.csv"
        with open(path.with_suffix(".tmp"), "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        path.with_suffix(".tmp").replace(path)


if __name__ == "__main__":
    main()
