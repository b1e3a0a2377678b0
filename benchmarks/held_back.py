"""Selecting on rooms the fine-tune never saw: does a label-free score there pick what generalises?

Under a walk (part ``conditions_adapt`` of :mod:`benchmarks.selection`) the adapted rooms' ``free_space`` pick falls
6.2 points of held-out 2D IoU below the best checkpoint, while on the adapted rooms themselves it stays close to their
best: the fine-tune goes on agreeing with itself on the rooms it trains on while it loses the next building. A score
computed on rooms outside the training set can see that loss. This benchmark measures it without training: for every
stored run of the 20 x 24 captures (exact, doorways, walk, real-capture; dev seeds), every checkpoint predicts the
held-out rooms, which are scored *without their labels* (each room's four views and poses only). The rooms are cut in
two halves; the checkpoint of lowest score on one half is evaluated (GT 2D IoU) on the other, and the other way round,
so that every room's 2D IoU comes from a pick made without it (two-fold, averaged over ``PARTITIONS`` random cuts). It
is compared, room by room, with the pick the run made on its adapted rooms.

The held-back rooms here are the next building's (four views, captured exactly): what selecting on rooms of the user's
own capture kept out of training would give is not measured here (those rooms would cost training data).

    .venv/bin/python -m benchmarks.held_back --write   # about 10 minutes once the runs' checkpoints exist

It needs ``.mlc/selection`` (or ``--work``) holding the runs and checkpoints of parts ``real_capture`` and
``conditions_adapt``; a missing run is trained by :func:`benchmarks.selection.run_part` first (about 12 minutes).
The held-out rooms' scores are kept in ``<work>/held_back/*.json`` and, with ``--write``, in
``benchmarks/results/held_back/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.common import points, store_files, write_section
from benchmarks.protocol import paired_interval
from benchmarks.selection import held_out_rooms_of, run_name, run_part, stored_checkpoint
from benchmarks.selection_captures import Capture
from benchmarks.selection_parts import PARTS
from benchmarks.selection_tables import signed
from mlc.atomic import write_text_atomic
from mlc.inference import room_predictions
from mlc.models.checkpoints import load_horizonnet
from mlc.selection import SELECTION_SCORES, scores_by

RESULTS = Path(__file__).resolve().parent / "results" / "held_back"
SCORES = ("free_space", "vote_spread")
PARTITIONS = 50  # random halvings of the held-out rooms; each room's 2D IoU is averaged over them
# (label, score, whether the starting model may be picked): free_space ranks the pre-trained model first on rooms it
# has not seen (its predictions there are too near, and a boundary too near contradicts no other frame).
SELECTORS = (
    ("held-back free_space", "free_space", True),
    ("held-back free_space, fine-tuned only", "free_space", False),
    ("held-back vote_spread", "vote_spread", True),
)


def captures() -> list[Capture]:
    """The 20 x 24 captures of parts real_capture and conditions_adapt, once each."""
    named = {c.name: c for part in ("real_capture", "conditions_adapt") for c in PARTS[part][0]}
    return list(named.values())


def held_out_scores(capture: Capture, seed: int, work: Path) -> list[dict[str, list[float]]]:
    """Per checkpoint (in epoch order), each of ``SCORES`` of every held-out room from its predictions, no labels."""
    name = run_name(capture, capture.learning_rates[0], seed)
    path = work / "held_back" / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    run = json.loads((work / "runs" / f"{name}.json").read_text())
    rooms = held_out_rooms_of(capture, seed, work / "data")
    rows = []
    for entry in run["epochs"]:
        checkpoint = stored_checkpoint(work, name, entry["round"], entry["epoch"])
        predictions = room_predictions(load_horizonnet(checkpoint), rooms)
        rows.append({score: list(scores_by(SELECTION_SCORES[score], rooms, predictions).values()) for score in SCORES})
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(rows))
    return rows


def cross_picked(iou: np.ndarray, scores: np.ndarray, any_epoch: bool, rng: np.random.Generator) -> tuple:
    """Each room's 2D IoU under the checkpoint picked on the other half of the rooms (two-fold, averaged over
    ``PARTITIONS`` halvings), and the share of picks that were the starting model. ``iou``, ``scores``: (epochs,
    rooms)."""
    first = 0 if any_epoch else 1
    picked, starting = np.zeros(iou.shape[1]), 0
    for _ in range(PARTITIONS):
        order = rng.permutation(iou.shape[1])
        for chooser, scored in ((order[::2], order[1::2]), (order[1::2], order[::2])):
            epoch = first + int(np.argmin(scores[first:, chooser].mean(axis=1)))
            picked[scored] += iou[epoch, scored]
            starting += epoch == 0
    return picked / PARTITIONS, starting / (2 * PARTITIONS)


def measure(work: Path) -> dict[str, dict]:
    """Per capture and seed: the held-out rooms' 2D IoU of the starting model, of the adapted-room pick and of each
    selector's cross pick."""
    results: dict[str, dict] = {}
    for capture in captures():
        for seed in PARTS["conditions_adapt"][1]:
            run = json.loads((work / "runs" / f"{run_name(capture, capture.learning_rates[0], seed)}.json").read_text())
            iou = np.array([entry["held_out_rooms"] for entry in run["epochs"]])
            scores = held_out_scores(capture, seed, work)
            adapted_pick = min(range(len(iou)), key=lambda k: run["epochs"][k]["scores"][run["selection"]])
            row = {"start": iou[0].tolist(), "adapted pick": iou[adapted_pick].tolist()}
            rng = np.random.default_rng(seed)
            for label, score, any_epoch in SELECTORS:
                per_room, starting = cross_picked(iou, np.array([r[score] for r in scores]), any_epoch, rng)
                row[label], row[f"{label}: starting model"] = per_room.tolist(), starting
            row["oracle"] = float(iou.mean(axis=1).max())
            results.setdefault(capture.name, {})[seed] = row
    return results


def render(results: dict[str, dict]) -> str:
    """The table: held-out gain of each pick and its paired difference with the adapted-room pick."""
    lines = [
        "## Selection on rooms the fine-tune never saw: `benchmarks.held_back`",
        "",
        "Held-out 2D IoU gain over the pre-trained model (mean over the 30 held-out rooms of 3 dev seeds, 95% interval;"
        " per seed), for the checkpoint picked by `free_space` on the adapted rooms (what `mlc adapt` does) and by a"
        " score on held-out rooms it never scored (two-fold cross-picks, labels read only to evaluate). Oracle: the"
        " best checkpoint of the whole held-out set."
        " Command: `.venv/bin/python -m benchmarks.held_back --write` (over the stored runs and checkpoints of parts"
        " `real_capture` and `conditions_adapt`).",
        "",
        "| capture | pick | held-out gain | per seed | minus the adapted-room pick | picks the pre-trained model |",
        "|---|---|---|---|---|---|",
    ]
    for capture, seeds in results.items():
        start = [row["start"] for row in seeds.values()]
        for label in ("adapted pick", *(selector[0] for selector in SELECTORS)):
            picked = [row[label] for row in seeds.values()]
            gain = paired_interval(picked, start)
            per_seed = " / ".join(points(np.mean(p) - np.mean(s)) for p, s in zip(picked, start))
            minus = (
                ""
                if label == "adapted pick"
                else signed(paired_interval(picked, [r["adapted pick"] for r in seeds.values()]))
            )
            starting = (
                ""
                if label == "adapted pick"
                else " / ".join(f"{row[f'{label}: starting model']:.0%}" for row in seeds.values())
            )
            lines.append(f"| {capture} | {label} | {signed(gain)} | {per_seed} | {minus} | {starting} |")
        oracle = [row["oracle"] - np.mean(row["start"]) for row in seeds.values()]
        lines.append(f"| {capture} | oracle | {points(np.mean(oracle))} | {' / '.join(map(points, oracle))} | | |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path(".mlc/selection"))
    parser.add_argument(
        "--write", action="store_true", help="write the section in docs/experiments and store the scores"
    )
    args = parser.parse_args()
    for part in ("real_capture", "conditions_adapt"):
        run_part(part, args.work)
    text = render(measure(args.work))
    print(text)
    if args.write:
        write_section("held_back", text, page="adaptation")
        store_files(sorted((args.work / "held_back").glob("*.json")), RESULTS)


if __name__ == "__main__":
    main()
