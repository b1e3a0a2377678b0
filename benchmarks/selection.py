"""Label-free selection and the size of the capture: which score picks the checkpoint, how much to capture.

360-MLC (Setting 2, official fine-tuning defaults) runs on unlabelled target-domain rooms; every
epoch's checkpoint is scored with every selection candidate of :mod:`mlc.selection` (and the
density score at other cell sizes) on the adapted rooms, from its own predictions, and with GT
2D IoU on the adapted rooms themselves (labels read only to score) and on held-out rooms of
other seeds. Per run: the Spearman rank correlation of each score with held-out 2D IoU across
the checkpoints, and the 2D IoU of each score's pick against the oracle epoch's. The
pseudo-labels' own GT 2D IoU (median, mean, mode, ray casting of the pre-trained predictions) is reported
beside the predictions they come from.

Named parts, each within an hour on 2 cores:

    .venv/bin/python -m benchmarks.selection --part views --write      # 2-32 views per room, 10 rooms
    # sparse (40 x 6) and dense (16 x 24) captures, 3 learning rates
    .venv/bin/python -m benchmarks.selection --part regimes --write
    .venv/bin/python -m benchmarks.selection --part rounds --write     # 1-3 self-training rounds, 10 x 6
    .venv/bin/python -m benchmarks.selection --part rounds_sparse --write  # 1-3 rounds at the default recipe, 40 x 6
    .venv/bin/python -m benchmarks.selection --part rounds_dense --write   # the same, 16 x 24
    .venv/bin/python -m benchmarks.selection --part rooms --write      # 10, 20, 40 rooms of 6 views
    .venv/bin/python -m benchmarks.selection --part ablations --write  # median / mode / mean / L1 on the sparse capture
    # 360-MLC against SSLayout360-ST and the supervised bound, same budget
    .venv/bin/python -m benchmarks.selection --part methods --write
    # at the default rate: median+WBC, mode+L1, ray casting in both regimes
    .venv/bin/python -m benchmarks.selection --part recipes --write
    # the recipe of mlc adapt (mode+L1, lr 3e-4) in both regimes: which score picks best
    .venv/bin/python -m benchmarks.selection --part default_recipe --write
    # 3 rounds of 3 epochs picked and stopped by free_space against mlc adapt's one round of 10, both regimes
    .venv/bin/python -m benchmarks.selection --part rounds_free_space --write
    # mlc adapt's defaults (10 epochs) in both regimes, and the same runs cut at 6 epochs
    .venv/bin/python -m benchmarks.selection --part default_adapt --write
    # mlc adapt's recipe (mode+L1) against median+WBC and ray casting+WBC at its rate and budget, both regimes
    .venv/bin/python -m benchmarks.selection --part recipes_adapt --write
    .venv/bin/python -m benchmarks.selection --part test_default_adapt --write  # the reported numbers: test seeds
    .venv/bin/python -m benchmarks.selection --part test_bound --write  # the supervised bound on the same test seeds
    .venv/bin/python -m benchmarks.selection --part test_paper_recipe --write  # the paper's recipe, same test seeds
    .venv/bin/python -m benchmarks.selection --part mean_teacher_rates --write  # SSLayout360-ST's rate, on dev
    # SSLayout360-ST at the rate dev chose, beside mlc adapt's defaults on the same test seeds
    .venv/bin/python -m benchmarks.selection --part test_mean_teacher --write
    # mlc adapt on 20 x 24 rooms captured exactly and under --preset real-capture, held out on shifted rooms
    .venv/bin/python -m benchmarks.selection --part real_capture --write
    # the same under the doorways alone and the walk alone, beside the exact capture
    .venv/bin/python -m benchmarks.selection --part conditions_adapt --write
    # walk, preset and exact capture with a fifth of the rooms held back from training, picked on their scores
    .venv/bin/python -m benchmarks.selection --part held_back_adapt --write
    # a walk's pseudo-labels from and training on a random third of its frames, beside the walk on all of them
    .venv/bin/python -m benchmarks.selection --part walk_frames --write
    # the same third of the frames on the exact capture and under the preset, beside them on all frames
    .venv/bin/python -m benchmarks.selection --part frames_left_out --write
    # the preset with the weights pulled back to the pre-trained ones at every step, three strengths, beside it free
    .venv/bin/python -m benchmarks.selection --part anchored --write
    # an anchor of 30 on the exact capture, beside it free
    .venv/bin/python -m benchmarks.selection --part anchored_exact --write
    # the reported numbers of issue 26: exact capture and --preset real-capture on the test seeds
    .venv/bin/python -m benchmarks.selection --part test_real_capture --write
    .venv/bin/python -m benchmarks.selection --part quick              # a minute, nothing written

Every checkpoint's 2D IoU is kept per room too (adapted and held-out rooms, in their order), so the
tables give 95% intervals over seeds and rooms (:mod:`benchmarks.protocol`); each run records the
commit and command that made it. Every run's rows are kept in ``<work>/runs/*.json`` as it
finishes, named by what it computes, so an interrupted part resumes where it stopped and parts
that share a run (the 40-room sparse capture at lr 1e-4 is in ``regimes``, ``rooms`` and
``ablations``) train it once; checkpoints stay
under ``<work>/checkpoints`` (about 6 MB each), so deleting the rows scores them again without
training. ``--write`` also copies the part's rows into ``benchmarks/results/selection/runs/`` (a few
kB a run), which ``--stored --work benchmarks/results/selection`` renders again.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from benchmarks.capture_conditions import CONDITIONS, REFERENCE
from benchmarks.common import git_revision, store_files, write_section
from benchmarks.protocol import data_seed
from benchmarks.selection_captures import CANDIDATES, HEIGHT, HELD_OUT_VIEWS, Capture
from benchmarks.selection_parts import PARTS
from benchmarks.selection_report import render
from benchmarks.selection_tables import labels_name
from mlc.align import align_split
from mlc.evaluation import evaluate_rooms, score_predictions, score_pseudo_labels
from mlc.inference import best_device, room_predictions
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.pseudo_labels import AGGREGATES
from mlc.scenes import load_split
from mlc.selection import mean_score
from mlc.synth.generate import SynthConfig, generate_dataset
from mlc.training.mean_teacher import MeanTeacherConfig, mean_teacher_train
from mlc.training.self_training import SelfTrainingConfig
from mlc.training.supervised import ground_truth_fine_tune
from mlc.training.tuning import Candidate, hold_back_rooms, tune_without_labels

RUNS = Path(__file__).resolve().parent / "results" / "selection" / "runs"  # the runs behind the parts' tables


def condition_suffix(conditions: str) -> str:
    """What names a capture condition in folder and run names: nothing for the exact capture, else its first word."""
    return "" if conditions == REFERENCE else "-" + conditions.split(" ")[0]


def rooms_of(
    root: Path,
    domain_seed: int,
    rooms: int,
    views: int,
    split: str,
    domain: str = "target",
    conditions: str = REFERENCE,
    upright: bool = False,
) -> dict:
    """Rooms of ``domain`` under ``conditions`` (a name of ``CONDITIONS``) generated once into ``root`` (deterministic
    for the seed); ``upright``: their copy turned upright by :func:`mlc.align.align_split` (made once beside them)."""
    data = root / f"{domain}-{split}-s{domain_seed}-{rooms}x{views}{condition_suffix(conditions)}"
    if not (data / f"scene_list__{split}.json").exists():
        config = SynthConfig(domain=domain, rooms=rooms, views=views, height=HEIGHT, seed=domain_seed, split=split)
        generate_dataset(data, replace(config, **CONDITIONS[conditions]))
    if upright:
        aligned = data.with_name(data.name + "-upright")
        if not (aligned / f"scene_list__{split}.json").exists():
            align_split(load_split(data, split), aligned)
        data = aligned
    return load_split(data, split).rooms


def adapted_rooms_of(capture: Capture, seed: int, root: Path) -> dict:
    """The rooms ``capture`` adapts to for ``seed``, captured under its conditions (generated once into ``root``)."""
    return rooms_of(
        root,
        data_seed("adapted", seed),
        capture.rooms,
        capture.views,
        "train",
        capture.domain,
        capture.conditions,
        capture.upright,
    )


def held_out_rooms_of(capture: Capture, seed: int, root: Path) -> dict:
    """The next building's rooms that ``capture``'s runs for ``seed`` are evaluated on (captured exactly)."""
    return rooms_of(
        root,
        data_seed("held_out", seed),
        capture.held_out_rooms,
        HELD_OUT_VIEWS,
        "test",
        capture.held_out_domain or capture.domain,
    )


def stored_checkpoint(work: Path, name: str, round_number: int, epoch: int) -> Path:
    """Where run ``name`` (:func:`run_name`) keeps the checkpoint of ``epoch`` of round ``round_number``."""
    return work / "checkpoints" / name / f"round{round_number}" / "mlc" / f"epoch_{epoch:03d}.pth"


def pseudo_label_quality(rooms: dict, predictions: dict, capture: Capture) -> dict[str, float]:
    """GT 2D IoU of the pre-trained predictions and of their pseudo-labels per aggregate, on the adapted rooms (and of
    the capture's own, where its votes are weighted)."""
    quality = {"predictions": score_predictions(rooms, predictions).iou_2d}
    for aggregate in AGGREGATES:
        quality[aggregate] = score_pseudo_labels(rooms, predictions, aggregate).iou_2d
    if capture.distance_power:
        quality[labels_name(capture.aggregate, capture.distance_power)] = score_pseudo_labels(
            rooms, predictions, capture.aggregate, distance_power=capture.distance_power
        ).iou_2d
    return quality


def fine_tune_capture(capture: Capture, model, train: dict, out: Path, lr: float, seed: int) -> list:
    """The training records of one run of ``capture.method`` from ``model`` (one per self-training
    round); 360-MLC runs through the driver the flow runs (:func:`mlc.training.tuning.tune_without_labels`)."""
    if capture.method == "SSLayout360-ST":
        return [mean_teacher_train(model, train, out, MeanTeacherConfig(epochs=capture.epochs, lr=lr, seed=seed))]
    config = SelfTrainingConfig(
        epochs=capture.epochs,
        lr=lr,
        seed=seed,
        aggregate=capture.aggregate,
        distance_power=capture.distance_power,
        loss=capture.loss,
        anchor_decay=capture.anchor_decay,
        selection=capture.selection,
    )
    if capture.method == "supervised":
        return [ground_truth_fine_tune(model, train, out, config)]
    result = tune_without_labels(
        lambda: copy.deepcopy(model),
        train,
        [Candidate("mlc", config, frame_fraction=capture.frame_fraction)],
        out,
        capture.rounds,
        held_back=capture.held_back,
    )
    return [records["mlc"] for records in result.rounds]


def adapt_and_score(capture: Capture, lr: float, seed: int, root: Path) -> dict:
    """One 360-MLC run; per checkpoint every candidate score and GT 2D IoU on adapted and held-out rooms."""
    train, test = adapted_rooms_of(capture, seed, root / "data"), held_out_rooms_of(capture, seed, root / "data")
    model = load_horizonnet(SHIPPED_CHECKPOINT).to(best_device())
    predictions = room_predictions(model, train)
    quality = pseudo_label_quality(train, predictions, capture)
    start = time.perf_counter()
    records = fine_tune_capture(capture, model, train, root / "checkpoints" / run_name(capture, lr, seed), lr, seed)
    training_s = time.perf_counter() - start
    # The rooms the selection scores: all of them, or those held back from training.
    scored = hold_back_rooms(train, capture.held_back)[1] if capture.held_back else train
    rows = []
    for number, entry in ((k, e) for k, record in enumerate(records, 1) for e in record.epochs):
        checkpoint = load_horizonnet(entry.checkpoint).to(best_device())
        # The fine-tune's own scoring predicted them, when it scored every room.
        predicted = (not capture.held_back and entry.predictions) or room_predictions(checkpoint, train)
        adapted, held_out = score_predictions(train, predicted), evaluate_rooms(checkpoint, test)
        rows.append(
            {
                "round": number,
                "epoch": entry.epoch,
                # Held back, a round's starting model is no pick (mlc.training.tuning.tune_without_labels).
                "selectable": not capture.held_back or entry.epoch > 0,
                "adapted_iou_2d": adapted.iou_2d,
                "held_out_iou_2d": held_out.iou_2d,
                # Per room, in the rooms' order: the intervals resample them.
                "adapted_rooms": [room["iou_2d"] for room in adapted.per_room.values()],
                "held_out_rooms": [room["iou_2d"] for room in held_out.per_room.values()],
                "scores": {name: mean_score(score, scored, predicted) for name, score in CANDIDATES.items()},
            }
        )
    return {
        "commit": git_revision(),
        "command": " ".join(["python -m benchmarks.selection", *sys.argv[1:]]),
        "capture": capture.name,
        "method": capture.method,
        "domain": capture.domain,
        "rooms": capture.rooms,
        "views": capture.views,
        "lr": lr,
        "seed": seed,
        "aggregate": capture.aggregate,
        "distance_power": capture.distance_power,
        "loss": capture.loss,
        "anchor_decay": capture.anchor_decay,
        "selection": capture.selection,
        "held_back_rooms": list(scored) if capture.held_back else [],
        "training_s": training_s,
        "pseudo_label_quality": quality,
        "epochs": rows,
    }


def run_name(capture: Capture, lr: float, seed: int) -> str:
    """A run's name from what it computes (not its part's label), so parts that share a run train it once."""
    method = "" if capture.method == "360-MLC" else f"-{capture.method}"
    domain = "" if capture.domain == "target" else f"{capture.domain}-"
    # The score decides what later rounds start from; one round's checkpoints are the same under any.
    selection = f"-{capture.selection}" if capture.rounds > 1 and capture.selection != "vote_spread" else ""
    votes = f"-d{capture.distance_power:g}" if capture.distance_power else ""
    anchor = f"-anchor{capture.anchor_decay:g}" if capture.anchor_decay else ""
    recipe = f"e{capture.epochs}-r{capture.rounds}{selection}-{capture.aggregate}{votes}-{capture.loss}{anchor}{method}"
    conditions = condition_suffix(capture.conditions) + ("-upright" if capture.upright else "")
    held_out = f"{capture.held_out_rooms}" + (f"-{capture.held_out_domain}" if capture.held_out_domain else "")
    held_back = f"-back{capture.held_back:g}" if capture.held_back else ""
    frames = f"-frames{capture.frame_fraction:.2f}" if capture.frame_fraction < 1 else ""
    return (
        f"{domain}{capture.rooms}x{capture.views}{conditions}-{recipe}{held_back}{frames}-lr{lr:g}-seed{seed}"
        f"-held{held_out}"
    )


def run_part(part: str, work: Path, train: bool = True) -> list[dict]:
    """Every run of ``part`` (trained and scored when missing; with ``train=False`` only the stored ones)."""
    captures, seeds = PARTS[part]
    (work / "runs").mkdir(parents=True, exist_ok=True)
    runs = []
    start = time.perf_counter()
    for seed in seeds:
        for capture in captures:
            for lr in capture.learning_rates:
                path = work / "runs" / f"{run_name(capture, lr, seed)}.json"
                if not path.exists() and not train:
                    continue
                if not path.exists():
                    result = adapt_and_score(capture, lr, seed, work)
                    path.with_suffix(".tmp").write_text(json.dumps(result))
                    path.with_suffix(".tmp").replace(path)
                # The capture names what picks: one round's checkpoints are the same whatever scores them.
                stored = json.loads(path.read_text())
                runs.append(
                    {**stored, "capture": capture.name, "method": capture.method, "selection": capture.selection}
                )
                print(
                    f"[{time.perf_counter() - start:6.0f} s] {part}: {capture.name} lr {lr:g} seed {seed} done",
                    file=sys.stderr,
                    flush=True,
                )
    return runs


def store_runs(part: str, work: Path) -> None:
    """Copy the part's stored runs (every checkpoint's scores and 2D IoU) into ``benchmarks/results/selection/runs``,
    so that its tables can be rendered again, and other scores compared on them, without the work folder."""
    captures, seeds = PARTS[part]
    names = (run_name(c, lr, seed) for seed in seeds for c in captures for lr in c.learning_rates)
    store_files((work / "runs" / f"{name}.json" for name in names), RUNS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=list(PARTS), default="quick")
    parser.add_argument("--work", type=Path, default=Path(".mlc/selection"))
    parser.add_argument("--write", action="store_true")
    parser.add_argument(
        "--stored", action="store_true", help="only the runs already stored (the table says when it is partial)"
    )
    args = parser.parse_args()
    start = time.perf_counter()
    runs = run_part(args.part, args.work, train=not args.stored)
    body = render(args.part, runs, None if args.stored else time.perf_counter() - start)
    print(body)
    if args.write and args.part != "quick":
        write_section(f"selection_{args.part}", body, page="selection-parts", stored=args.stored)
        store_runs(args.part, args.work)


if __name__ == "__main__":
    main()
