"""Why H_MLC misranks checkpoints on our data: the room-size bias of fixed top-view cells.

Reads the checkpoints of a finished adaptation run (``benchmarks/adaptation.py``, seed 0) and,
for the supervised run and 360-MLC (Setting 2), reports per checkpoint: the predicted floor
distance over the true one (median over frames), and the rank correlation with test 2D IoU of
the official H_MLC and of the scale-free variant, on the run's training rooms (6 views) and on
denser renderings of the same rooms (24 views).

    .venv/bin/python -m benchmarks.h_mlc_bias --write     # after adaptation.py --write; a few minutes
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.common import spearman, write_section
from mlc.entropy import h_mlc, h_mlc_scale_free
from mlc.geometry import FLOOR
from mlc.inference import room_predictions
from mlc.models.checkpoints import load_horizonnet
from mlc.scenes import load_split
from mlc.scenes.mvl import read_room_labels
from mlc.synth.generate import SynthConfig, generate_dataset

METHODS = ("Supervised upper bound", "360-MLC (Setting 2)")
DENSE_VIEWS = 24


def distance_ratio(rooms, predictions) -> float:
    """Median over labelled floor columns of predicted / true floor distance (cam_h / tan(phi))."""
    ratios = []
    for name, room in rooms.items():
        truth = read_room_labels(room)[:, FLOOR]
        predicted = predictions[name][:, FLOOR]
        usable = (truth > 0.05) & (predicted > 0.05)
        ratios.append(np.tan(truth[usable]) / np.tan(predicted[usable]))
    return float(np.median(np.concatenate(ratios)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(".mlc/adaptation/full"))
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    report = json.loads((args.work / "report.json").read_text())
    sparse = load_split(args.work / "data" / "seed0", "train").rooms
    dense_dir = args.work / "dense"
    if not (
        dense_dir / "scene_list__train.json"
    ).exists():  # the training rooms of seed 0 (same seed), seen by more cameras
        generate_dataset(
            dense_dir,
            SynthConfig(domain="target", rooms=len(sparse), views=DENSE_VIEWS, height=256, seed=1000, split="train"),
        )
    dense = load_split(dense_dir, "train").rooms
    results = {}
    for method in METHODS:
        rows = report["raw"][method]["0"]
        iou = [row["iou_2d"] for row in rows]
        scores = {key: [] for key in ("official_sparse", "scale_free_sparse", "official_dense", "scale_free_dense")}
        ratios = []
        for row in rows:
            model = load_horizonnet(
                args.work / "runs" / "seed0" / method.replace(" ", "_") / f"epoch_{row['epoch']:03d}.pth"
            )
            for density, rooms in (("sparse", sparse), ("dense", dense)):
                predictions = room_predictions(model, rooms)
                scores[f"official_{density}"].append(
                    np.mean([h_mlc(predictions[n], r.poses, r.cam_h) for n, r in rooms.items()])
                )
                scores[f"scale_free_{density}"].append(
                    np.mean([h_mlc_scale_free(predictions[n], r.poses, r.cam_h) for n, r in rooms.items()])
                )
                if density == "dense":
                    ratios.append(distance_ratio(rooms, predictions))
        results[method] = {
            "iou_2d": iou,
            "distance_ratio": ratios,
            "spearman": {key: spearman(values, iou) for key, values in scores.items()},
            "scores": scores,
        }
    print(
        json.dumps(
            {m: {"distance_ratio": r["distance_ratio"], "spearman": r["spearman"]} for m, r in results.items()},
            indent=1,
        )
    )
    if args.write:
        write_section("h_mlc_bias", render(results, len(sparse)), page="adaptation")


def render(results: dict, rooms: int) -> str:
    rows = []
    for method, r in results.items():
        s = r["spearman"]
        rows.append(
            f"| {method} | {r['distance_ratio'][0]:.2f} -> {r['distance_ratio'][-1]:.2f} | {100 * r['iou_2d'][0]:.1f}"
            f" -> {100 * r['iou_2d'][-1]:.1f} | {s['official_sparse']:.2f} | {s['official_dense']:.2f} |"
            f" {s['scale_free_sparse']:.2f} | {s['scale_free_dense']:.2f} |"
        )
    return "\n".join(
        [
            "## H_MLC and room size (diagnosis of the selection misses)",
            "",
            (
                f"Checkpoints of the adaptation run above (seed 0, epochs 0 to last), scored on its {rooms} training"
                f" rooms"
                f" (6 views) and on the same rooms rendered with {DENSE_VIEWS} views. Distance ratio: predicted over"
                f" true"
                " floor distance, median over the columns of the dense frames. Spearman: rank correlation with test 2D"
                " IoU"
                " across the run's checkpoints (the paper expects it negative). Command: `.venv/bin/python"
                " -m benchmarks.h_mlc_bias --write`."
            ),
            "",
            (
                "| run | distance ratio, first -> last epoch | test 2D IoU (%), first -> last | official, 6 views |"
                " official, 24 views | scale-free, 6 views | scale-free, 24 views |"
            ),
            "|---|---|---|---:|---:|---:|---:|",
            *rows,
        ]
    )


if __name__ == "__main__":
    main()
