"""The fine-tune's epochs averaged, against picking one: does a weight average escape the epochs' swing?

Under the 20 x 24 captures of issue 26 the held-out 2D IoU of consecutive epochs swings by 1.3-3.4 points (part
``held_back_adapt`` of :mod:`benchmarks.selection`), so a label-free pick lands about where a blind choice would. An
average of a run's fine-tuned checkpoints (epochs 1 to the last, uniform weights, BatchNorm statistics averaged with
them) needs no choice at all. This benchmark builds it from the stored checkpoints of every run of part
``held_back_adapt`` whose checkpoints are in the work folder, evaluates it on the run's held-out and adapted rooms
(labels read only to evaluate), and compares it room by room with the run's own pick and with the mean over its
epochs.

    .venv/bin/python -m benchmarks.weight_average --write   # about 3 minutes once the checkpoints exist

Its per-room 2D IoU is kept in ``<work>/weight_average/*.json`` and, with ``--write``, in
``benchmarks/results/weight_average/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import points, store_files, write_section
from benchmarks.protocol import paired_interval
from benchmarks.selection import adapted_rooms_of, held_out_rooms_of, run_name, stored_checkpoint
from benchmarks.selection_captures import Capture
from benchmarks.selection_parts import PARTS
from benchmarks.selection_tables import pick, signed
from mlc.atomic import write_text_atomic
from mlc.evaluation import evaluate_rooms, score_predictions
from mlc.inference import room_predictions
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet, read_checkpoint

PART = "held_back_adapt"
RESULTS = Path(__file__).resolve().parent / "results" / "weight_average"


def average_state_dicts(state_dicts: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The uniform average of ``state_dicts`` (one model's), computed in float64 and stored in each tensor's dtype;
    a tensor that is not floating point (BatchNorm's batch counter) is the last one's."""
    if not state_dicts:
        raise ValueError("averaging needs at least one state dict")
    averaged = {}
    for key, last in state_dicts[-1].items():
        if last.is_floating_point():
            averaged[key] = (sum(d[key].double() for d in state_dicts) / len(state_dicts)).to(last.dtype)
        else:
            averaged[key] = last.clone()
    return averaged


def averaged_rooms(capture: Capture, seed: int, work: Path, run: dict) -> dict[str, list[float]] | None:
    """Per room, the held-out and adapted 2D IoU of the average of ``run``'s fine-tuned epochs (its stored rows);
    None when its checkpoints are not in ``work``."""
    name = run_name(capture, capture.learning_rates[0], seed)
    path = work / "weight_average" / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    fine_tuned = [stored_checkpoint(work, name, e["round"], e["epoch"]) for e in run["epochs"] if e["epoch"] > 0]
    if not all(checkpoint.exists() for checkpoint in fine_tuned):
        return None
    model = load_horizonnet(SHIPPED_CHECKPOINT)
    model.load_state_dict(average_state_dicts([read_checkpoint(p)["state_dict"] for p in fine_tuned]))
    held_out, adapted = held_out_rooms_of(capture, seed, work / "data"), adapted_rooms_of(capture, seed, work / "data")
    row = {
        "epochs": len(fine_tuned),
        "held_out": [room["iou_2d"] for room in evaluate_rooms(model, held_out).per_room.values()],
        "adapted": [
            room["iou_2d"] for room in score_predictions(adapted, room_predictions(model, adapted)).per_room.values()
        ],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(row))
    return row


def measure(work: Path) -> dict[str, dict[int, dict]]:
    """Per capture and seed, per room set: the starting model, the run's pick, the mean over its fine-tuned epochs
    and the average of their weights."""
    results: dict[str, dict[int, dict]] = {}
    captures, seeds = PARTS[PART]
    for capture in captures:
        for seed in seeds:
            run = json.loads((work / "runs" / f"{run_name(capture, capture.learning_rates[0], seed)}.json").read_text())
            averaged = averaged_rooms(capture, seed, work, run)
            if averaged is None:
                print(f"{capture.name}, seed {seed}: no checkpoints in {work}; left out", file=sys.stderr)
                continue
            epochs = run["epochs"]
            picked = pick(epochs, run["selection"])  # as the run's part picks: fine-tuned epochs only, held back
            results.setdefault(capture.name, {})[seed] = {
                rooms: {
                    "start": epochs[0][f"{rooms}_rooms"],
                    "pick": picked[f"{rooms}_rooms"],
                    "epoch mean": np.mean([e[f"{rooms}_rooms"] for e in epochs[1:]], axis=0).tolist(),
                    "average": averaged[rooms],
                }
                for rooms in ("held_out", "adapted")
            }
    return results


def render(results: dict[str, dict[int, dict]]) -> str:
    """Per capture and room set: the gain of each model over the starting one, and the average minus the pick."""
    lines = [
        "## The fine-tune's epochs averaged: `benchmarks.weight_average`",
        "",
        "2D IoU gain over the pre-trained model (mean over the rooms of the dev seeds, 95% interval; per seed) of the"
        " run's `free_space` pick, of the mean over its fine-tuned epochs (what a blind choice gets on average) and of"
        " one model whose weights are the uniform average of those epochs; last column: the average minus the pick,"
        " room by room. Held out: the next building's 30 rooms; adapted: the capture's 20 rooms (the held-back ones"
        " included). Runs of part `held_back_adapt` whose checkpoints were stored. Command:"
        " `.venv/bin/python -m benchmarks.weight_average --write`.",
        "",
        "| capture | rooms | pick | mean over epochs | weights averaged | per seed (averaged) | averaged minus pick |",
        "|---|---|---|---|---|---|---|",
    ]
    for capture, seeds in results.items():
        for rooms in ("held_out", "adapted"):
            rows = [row[rooms] for row in seeds.values()]
            start = [r["start"] for r in rows]
            cells = [signed(paired_interval([r[m] for r in rows], start)) for m in ("pick", "epoch mean", "average")]
            per_seed = " / ".join(points(np.mean(r["average"]) - np.mean(r["start"])) for r in rows)
            minus = signed(paired_interval([r["average"] for r in rows], [r["pick"] for r in rows]))
            label = f"{capture} (seeds {', '.join(map(str, seeds))}) | {rooms.replace('_', '-')}"
            lines.append(f"| {label} | {' | '.join(cells)} | {per_seed} | {minus} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path(".mlc/selection"))
    parser.add_argument(
        "--write", action="store_true", help="write the section in docs/experiments and store the 2D IoU"
    )
    args = parser.parse_args()
    text = render(measure(args.work))
    print(text)
    if args.write:
        write_section("weight_average", text, page="adaptation")
        store_files(sorted((args.work / "weight_average").glob("*.json")), RESULTS)


if __name__ == "__main__":
    main()
