"""Estimated poses: scale recovery and what up-to-scale and noisy poses cost 360-MLC (the paper's Table 7).

Per seed, the same target-domain training rooms (the same images) are written three times:
with exact poses, with translations multiplied by an unknown 3.7 (as monocular SLAM leaves
them), and with position noise on half the frames. 360-MLC (Setting 2) adapts the shipped
checkpoint on each; up-to-scale rooms first get their scale recovered from the shipped
model's boundaries (:func:`mlc.scale.recover_scale`), unscalable rooms are set aside. Every
run is scored on the same labelled target test rooms, its model being the lowest-H_MLC epoch.
The error of the recovered scale is reported for the model's boundaries on target and source
rooms and for exact (ground-truth) boundaries.

    .venv/bin/python -m benchmarks.poses --quick            # a minute, no tables written
    .venv/bin/python -m benchmarks.poses --write            # the full run
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.adaptation import fresh_model, score_run
from benchmarks.common import write_section
from benchmarks.protocol import benchmark_seeds, data_seed
from mlc.inference import best_device, room_predictions
from mlc.models.checkpoints import load_horizonnet
from mlc.scale import recover_scale
from mlc.scenes import load_split
from mlc.scenes.mvl import read_room_labels
from mlc.synth.generate import SynthConfig, generate_dataset
from mlc.training.self_training import SelfTrainingConfig, predicted_pseudo_labels, self_train

POSE_SCALE = 3.7
NOISE_M = 0.25  # about 10% of the camera-to-wall distances of these rooms
NOISE_FRACTION = 0.5
CONDITIONS = ("exact poses", "up-to-scale poses, scale recovered", f"noisy poses ({NOISE_M} m on half the frames)")
# Where the shipped model is good enough to recover scales: its own (source) domain.
SOURCE_CONDITIONS = ("source domain, exact poses", "source domain, up-to-scale poses, scale recovered")


@dataclass(frozen=True)
class Size:
    train_rooms: int
    test_rooms: int
    views: int
    height: int
    epochs: int
    seeds: tuple[int, ...]


FULL = Size(train_rooms=10, test_rooms=10, views=6, height=256, epochs=8, seeds=benchmark_seeds("dev", 3))
QUICK = Size(train_rooms=2, test_rooms=1, views=3, height=64, epochs=1, seeds=(0,))


def make_data(root: Path, size: Size, seed: int) -> dict[str, Path]:
    """The three writings of one seed's training rooms (same images), the test rooms, and source rooms for the scale
    table."""
    paths = {
        condition: root / f"seed{seed}" / name for condition, name in zip(CONDITIONS, ("exact", "scaled", "noisy"))
    }
    for key in ("test", "source", "source exact", "source test"):
        paths[key] = root / f"seed{seed}" / key.replace(" ", "_")
    train = dict(
        domain="target", rooms=size.train_rooms, views=size.views, height=size.height, seed=data_seed("adapted", seed)
    )
    configs = {
        CONDITIONS[0]: SynthConfig(**train),
        CONDITIONS[1]: SynthConfig(**train, pose_scale=POSE_SCALE),
        CONDITIONS[2]: SynthConfig(**train, pose_noise_m=NOISE_M, pose_noise_fraction=NOISE_FRACTION),
        "test": SynthConfig(
            domain="target", rooms=size.test_rooms, views=4, height=size.height, seed=data_seed("held_out", seed)
        ),
        "source": SynthConfig(
            domain="source",
            rooms=size.train_rooms,
            views=size.views,
            height=size.height,
            seed=data_seed("source", seed),
            pose_scale=POSE_SCALE,
        ),
        "source exact": SynthConfig(
            domain="source",
            rooms=size.train_rooms,
            views=size.views,
            height=size.height,
            seed=data_seed("source", seed),
        ),
        "source test": SynthConfig(
            domain="source", rooms=size.test_rooms, views=4, height=size.height, seed=4000 + seed
        ),
    }
    for key, config in configs.items():
        if not (paths[key] / "scene_list__training.json").exists():
            generate_dataset(paths[key], config)
    return paths


def scale_errors(rooms: dict, boundaries: dict[str, np.ndarray]) -> list[dict]:
    """Per room: the recovered pose scale (1 / the factor on the translations) and its relative error, or unscalable."""
    rows = []
    for name, room in rooms.items():
        estimate = recover_scale(boundaries[name], room.poses, room.cam_h)
        recovered = None if estimate.scale is None else 1 / estimate.scale
        rows.append(
            {
                "room": name,
                "pose_scale": recovered,
                "error": None if recovered is None else abs(recovered / POSE_SCALE - 1),
                "reason": estimate.reason,
            }
        )
    return rows


def rescaled(rooms: dict, estimates: list[dict]) -> dict:
    """The rooms whose scale was recovered, their translations brought into cam_h units; the others set aside."""
    return {e["room"]: rooms[e["room"]].rescaled(1 / e["pose_scale"]) for e in estimates if e["pose_scale"] is not None}


def ground_truth(rooms: dict) -> dict[str, np.ndarray]:
    return {name: read_room_labels(room) for name, room in rooms.items()}


def adapt(rooms: dict, out: Path, config: SelfTrainingConfig, test_rooms: dict) -> list[dict]:
    model = fresh_model()
    record = self_train(model, rooms, predicted_pseudo_labels(model, rooms), out, config)
    return score_run(record, rooms, test_rooms)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--work", type=Path, default=Path(".mlc/poses"))
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    size = QUICK if args.quick else FULL
    work = args.work / ("quick" if args.quick else "full")
    start = time.perf_counter()
    runs: dict[str, list[dict]] = {c: [] for c in CONDITIONS + SOURCE_CONDITIONS}
    scales: dict[str, list[dict]] = {
        "target, shipped model": [],
        "target, model adapted with exact poses": [],
        "target, exact boundaries": [],
        "source, shipped model": [],
    }
    used: dict[str, list[int]] = {c: [] for c in runs}
    for seed in size.seeds:
        paths = make_data(work / "data", size, seed)
        config = SelfTrainingConfig(
            epochs=size.epochs, seed=seed, selection="official"
        )  # its tables pick by the official H_MLC
        target_test, source_test = load_split(paths["test"]).rooms, load_split(paths["source test"]).rooms
        scaled, source = load_split(paths[CONDITIONS[1]]).rooms, load_split(paths["source"]).rooms
        target_estimates = scale_errors(scaled, room_predictions(fresh_model(), scaled))
        source_estimates = scale_errors(source, room_predictions(fresh_model(), source))
        scales["target, shipped model"] += target_estimates
        scales["target, exact boundaries"] += scale_errors(scaled, ground_truth(scaled))
        scales["source, shipped model"] += source_estimates
        plan = {
            CONDITIONS[0]: (load_split(paths[CONDITIONS[0]]).rooms, target_test),
            CONDITIONS[1]: (rescaled(scaled, target_estimates), target_test),
            CONDITIONS[2]: (load_split(paths[CONDITIONS[2]]).rooms, target_test),
            SOURCE_CONDITIONS[0]: (load_split(paths["source exact"]).rooms, source_test),
            SOURCE_CONDITIONS[1]: (rescaled(source, source_estimates), source_test),
        }
        for condition, (rooms, test_rooms) in plan.items():
            used[condition].append(len(rooms))
            if not rooms:
                print(f"seed {seed} {condition}: no room left", file=sys.stderr)
                continue
            runs[condition].append(
                adapt(
                    rooms,
                    work / "runs" / f"seed{seed}" / condition.replace(" ", "_").replace(",", ""),
                    config,
                    test_rooms,
                )
            )
            if condition == CONDITIONS[0]:  # would a better model recover the scale? the one adapted with exact poses
                selected = min(runs[condition][-1], key=lambda r: r["h_mlc_train"])
                adapted = load_horizonnet(selected["checkpoint"]).to(best_device())
                scales["target, model adapted with exact poses"] += scale_errors(
                    scaled, room_predictions(adapted, scaled)
                )
            print(
                f"[{time.perf_counter() - start:6.0f} s] seed {seed} {condition}: {len(rooms)} rooms",
                file=sys.stderr,
                flush=True,
            )
    report = {"runs": runs, "scales": scales, "rooms_used": used, "seconds": time.perf_counter() - start}
    (work / "report.json").write_text(json.dumps(report, indent=1))
    print(render(report, size))
    if args.write and not args.quick:
        write_section("poses", render(report, size), page="pipeline")


def render(report: dict, size: Size) -> str:
    def cell(values: list[float], percent: bool = True) -> str:
        if not values:
            return "n/a"
        factor = 100 if percent else 1
        return (
            f"{factor * np.mean(values):.1f} ± {factor * np.std(values):.1f}"
            if percent
            else f"{np.mean(values):.3f} ± {np.std(values):.3f}"
        )

    rows = []
    for condition, per_seed in report["runs"].items():
        selected = [min(rows_, key=lambda r: r["h_mlc_train"]) for rows_ in per_seed]
        oracle = [max(rows_, key=lambda r: r["iou_2d"]) for rows_ in per_seed]
        label = (
            f"{condition} ({sum(report['rooms_used'][condition])} of {size.train_rooms * len(size.seeds)} rooms"
            " scalable)"
            if "up-to-scale" in condition
            else condition
        )
        rows.append(
            f"| 360-MLC, {label} | {cell([r['iou_2d'] for r in selected])} | {cell([r['iou_3d'] for r in selected])} |"
            f" {cell([r['rmse'] for r in selected], False)} | {cell([r['delta_1'] for r in selected])} |"
            f" {cell([r['iou_2d'] for r in oracle])} |"
        )
    for position, condition in ((0, CONDITIONS[0]), (len(CONDITIONS) + 1, SOURCE_CONDITIONS[0])):
        pre = [rows_[0] for rows_ in report["runs"][condition]]
        where = "target" if condition == CONDITIONS[0] else "source"
        rows.insert(
            position,
            f"| pre-trained, {where} test rooms | {cell([r['iou_2d'] for r in pre])} |"
            f" {cell([r['iou_3d'] for r in pre])} | {cell([r['rmse'] for r in pre], False)} |"
            f" {cell([r['delta_1'] for r in pre])} | |",
        )
    scale_rows = []
    for kind, estimates in report["scales"].items():
        errors = [e["error"] for e in estimates if e["error"] is not None]
        scale_rows.append(
            f"| {kind} | {len(estimates)} | {len(errors)} | {sum(e < 0.05 for e in errors)} | "
            + (f"{100 * np.median(errors):.1f} | {100 * np.max(errors):.1f} |" if errors else "n/a | n/a |")
        )
    return "\n".join(
        [
            "## Estimated poses (scale recovery, noisy poses)",
            "",
            (
                f"Target-domain rooms: {size.train_rooms} training rooms of {size.views} views and {size.test_rooms}"
                f" labelled test rooms of 4 views per seed, {size.height}x{2 * size.height} images, {size.epochs}"
                f" epochs of"
                f" 360-MLC (Setting 2) from the shipped checkpoint, seeds {', '.join(map(str, size.seeds))} (mean ± std"
                " over seeds; the model of a run is its lowest-H_MLC epoch). The same images are written with exact"
                " poses,"
                f" with translations x{POSE_SCALE} (up to scale; the scale is then recovered per room from the shipped"
                f" model's boundaries, and unscalable rooms are set aside), and with {NOISE_M} m position noise on"
                f" {NOISE_FRACTION:.0%} of the frames. The source-domain rows repeat exact against recovered scale on"
                " source-domain rooms (training and test), where the shipped model's boundaries are consistent enough"
                " to"
                f" recover scales. Run time {report['seconds'] / 60:.0f} min. Command: `.venv/bin/python"
                " -m benchmarks.poses --write`."
            ),
            "",
            (
                "| training poses | 2D IoU (%) | 3D IoU (%) | RMSE (m) | delta_1 (%) | 2D IoU, oracle epoch (%)"
                " |\n|---|---:|---:|---:|---:|---:|"
            ),
            *rows,
            "",
            (
                f"Recovered scale (true pose scale {POSE_SCALE}; relative error of the recovered one, over the rooms"
                f" found"
                " scalable):"
            ),
            "",
            (
                "| boundaries | rooms | scalable | within 5% | median error (%) | max error (%)"
                " |\n|---|---:|---:|---:|---:|---:|"
            ),
            *scale_rows,
        ]
    )


if __name__ == "__main__":
    main()
