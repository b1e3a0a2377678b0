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
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np

from benchmarks.capture_conditions import CONDITIONS, REFERENCE
from benchmarks.common import git_revision, points, spearman, store_files, verdict, write_section
from benchmarks.protocol import Interval, benchmark_seeds, data_seed, paired_interval, seed_interval
from mlc.align import align_split
from mlc.entropy import h_mlc_density
from mlc.evaluation import evaluate_rooms, score_predictions, score_pseudo_labels
from mlc.inference import best_device, room_predictions
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.pseudo_labels import AGGREGATES
from mlc.scenes import load_split
from mlc.selection import DEFAULT_SELECTION, SELECTION_SCORES, lowest_score, mean_score
from mlc.synth.generate import SynthConfig, generate_dataset
from mlc.training.mean_teacher import MeanTeacherConfig, mean_teacher_train
from mlc.training.self_training import SelfTrainingConfig
from mlc.training.supervised import ground_truth_fine_tune
from mlc.training.tuning import Candidate, hold_back_rooms, tune_without_labels

HEIGHT = 256
DEV = benchmark_seeds("dev", 3)  # every part chooses: the defaults came from these
# Held-out rooms per seed. Measured at 30 (parts default_adapt, test_default_adapt): one seed's held-out gain has a
# standard error of 2.4-2.6 points and the 95% interval over 5 seeds is about 6 points wide (1.5 per seed would take
# about 90 rooms); the interval table prints both.
HELD_OUT_ROOMS, HELD_OUT_VIEWS = 30, 4
EPOCH_BUDGET = 6  # the epochs every run before part default_adapt trained
RUNS = Path(__file__).resolve().parent / "results" / "selection" / "runs"  # the runs behind BENCHMARKS.md's tables
# The measured candidates: the library's scores and the density score at other cell sizes.
CANDIDATES = {**SELECTION_SCORES, **{f"density_{m}": partial(h_mlc_density, points_per_cell=m) for m in (8, 128)}}


METHODS = ("360-MLC", "SSLayout360-ST", "supervised")


@dataclass(frozen=True)
class Capture:
    """One adaptation configuration: rooms x views of target-domain training data, learning rates, epochs."""

    name: str
    rooms: int
    views: int
    epochs: int
    learning_rates: tuple[float, ...] = (5e-5,)
    rounds: int = 1  # self-training rounds (mlc.training.rounds.self_training_rounds), each of ``epochs``
    aggregate: str = "median"
    distance_power: float = 0.0  # the pseudo-labels' votes weigh d^-distance_power (mlc.pseudo_labels)
    loss: str = "wbc"
    # Each step pulls the weights lr * anchor_decay of the way back to the pre-trained ones (SelfTrainingConfig).
    anchor_decay: float = 0.0
    # or "SSLayout360-ST" (mean teacher, no source data) or "supervised" (the labels, L1: the upper bound)
    method: str = "360-MLC"
    # of the adapted and the held-out rooms: or "nonconvex" (L, T, U rooms, cluttered: occlusion is common)
    domain: str = "target"
    # the score that picks each round's model and stops the rounds (every checkpoint is scored by every candidate)
    selection: str = DEFAULT_SELECTION
    held_out_rooms: int = HELD_OUT_ROOMS  # of HELD_OUT_VIEWS views each
    # Of the adapted rooms: a capture condition of benchmarks.capture_conditions (the held-out rooms stay exact).
    conditions: str = REFERENCE
    held_out_domain: str | None = None  # the held-out rooms' domain when not the adapted rooms' ("shifted")
    # The share of the adapted rooms kept out of training, whose label-free scores alone pick the checkpoint
    # (mlc.training.tuning.hold_back_rooms); the adapted rooms' 2D IoU still covers them all.
    held_back: float = 0.0
    # The share of each adapted room's frames that its pseudo-labels come from and the fine-tune trains on
    # (mlc.training.self_training.subsample_frames, a random subset); every frame is still scored.
    frame_fraction: float = 1.0
    # The adapted rooms turned upright first (mlc.align, as the flow's align stage does); held-out rooms stay exact.
    upright: bool = False


REGIMES = (("sparse", 40, 6), ("dense", 16, 24))  # (name, rooms, views): a sparse and a dense capture


def adapt_recipe(
    name: str, rooms: int, views: int, rounds: int = 1, selection: str = DEFAULT_SELECTION, epochs: int | None = None
) -> Capture:
    """The recipe of ``mlc adapt`` (mode pseudo-labels, L1, lr 3e-4): by default one round of 6 epochs, or rounds
    of 3."""
    return Capture(
        name,
        rooms=rooms,
        views=views,
        epochs=(6 if rounds == 1 else 3) if epochs is None else epochs,
        learning_rates=(3e-4,),
        rounds=rounds,
        aggregate="mode",
        loss="l1",
        selection=selection,
    )


DEFAULT_ADAPT = tuple(adapt_recipe(f"{regime}, mode+L1", rooms, views, epochs=10) for regime, rooms, views in REGIMES)
# The recipes mlc adapt's is compared with at its rate and budget: the paper's, and the ray-cast labels (which averaged
# most on dense captures in part ``recipes``, on the earlier target rooms and 6 epochs).
OTHER_RECIPES = (
    ("median+WBC", {"aggregate": "median", "loss": "wbc"}),
    ("ray casting+WBC", {"aggregate": "ray_casting", "loss": "wbc"}),
)
# SSLayout360-ST's rates. With its batch-norm statistics re-estimated (before mlc.training.mean_teacher froze them)
# it stayed within a point of the pre-trained model at 1e-5, 3e-5 and 1e-4 alike; frozen, it still rose at every
# epoch at 1e-4 (dev seed 0, dense), so the sweep went up to 3e-4, and to 1e-3 when 3e-4 was best.
MEAN_TEACHER_RATES = (3e-5, 1e-4, 3e-4, 1e-3)
# The rate dev chose from them (part mean_teacher_rates): its free_space pick was the best of the four in both regimes
# and seeds.
MEAN_TEACHER_RATE = 3e-4
MEAN_TEACHER = tuple(
    replace(
        adapt_recipe(f"{regime}, SSLayout360-ST", rooms, views, epochs=10),
        method="SSLayout360-ST",
        learning_rates=(MEAN_TEACHER_RATE,),
    )
    for regime, rooms, views in REGIMES
)
PAPER_RECIPE = tuple(
    replace(adapt_recipe(f"{regime}, median+WBC", rooms, views, epochs=10), **dict(OTHER_RECIPES)["median+WBC"])
    for regime, rooms, views in REGIMES
)
# Issue 26: mlc adapt's defaults on 20 rooms of 24 views under a capture condition, held out on exact rooms of the
# shifted domain (the next building, another style).
CAPTURED = {
    name: replace(adapt_recipe(f"{name}, mode+L1", 20, 24, epochs=10), conditions=conditions, held_out_domain="shifted")
    for name, conditions in (
        ("exact", REFERENCE),
        ("real-capture", "real-capture (all)"),
        ("doorways", "doorways"),
        ("walk", "walk"),
    )
}
# The preset's rooms turned upright first, as mlc adapt's align stage does.
UPRIGHT_PRESET = replace(CAPTURED["real-capture"], name="real-capture upright, mode+L1", upright=True)
HELD_BACK_CAPTURES = ("walk", "real-capture", "exact")
ANCHOR_DECAYS = (10.0, 30.0, 100.0)  # part anchored
EXACT_ANCHOR_DECAY = 30.0  # part anchored_exact: the best of part anchored when it held 10 and 30
# The supervised bound at the same rate and budget: the labels with L1.
BOUND = tuple(
    replace(adapt_recipe(f"{regime}, supervised", rooms, views, epochs=10), method="supervised")
    for regime, rooms, views in REGIMES
)

PARTS: dict[str, tuple[tuple[Capture, ...], tuple[int, ...]]] = {
    "views": (tuple(Capture(f"{v} views", rooms=10, views=v, epochs=10) for v in (2, 4, 6, 8, 16, 32)), DEV),
    "regimes": (
        (
            Capture("sparse", rooms=40, views=6, epochs=6, learning_rates=(5e-5, 1e-4, 3e-4)),
            Capture("dense", rooms=16, views=24, epochs=6, learning_rates=(5e-5, 1e-4, 3e-4)),
        ),
        DEV,
    ),
    "rounds": (
        (Capture("3 rounds", rooms=10, views=6, epochs=4, learning_rates=(1e-4,), rounds=3, selection="vote_spread"),),
        DEV,
    ),
    "rooms": (
        tuple(Capture(f"{n} rooms", rooms=n, views=6, epochs=6, learning_rates=(1e-4,)) for n in (10, 20, 40)),
        DEV,
    ),
    "ablations": (
        tuple(
            Capture(f"sparse, {name}", rooms=40, views=6, epochs=6, learning_rates=(1e-4,), **change)
            for name, change in (
                ("median", {}),
                ("mode", {"aggregate": "mode"}),
                ("mean", {"aggregate": "mean"}),
                ("L1", {"loss": "l1"}),
            )
        ),
        DEV,
    ),
    # The default rate (3e-4) with the ablations' winners (mode labels, L1 loss) and the ray-cast labels, in both
    # regimes.
    "recipes": (
        tuple(
            Capture(f"{regime}, {name}", rooms=rooms, views=views, epochs=6, learning_rates=(3e-4,), **change)
            for regime, rooms, views in (("sparse", 40, 6), ("dense", 16, 24))
            for name, change in (
                ("median+WBC", {}),
                ("mode+L1", {"aggregate": "mode", "loss": "l1"}),
                ("ray casting+WBC", {"aggregate": "ray_casting"}),
            )
        ),
        DEV,
    ),
    # Each method at the recipe of ``mlc adapt`` (lr 3e-4; mode labels and L1 for 360-MLC; the labels and L1 for the
    # bound).
    "methods": (
        tuple(
            Capture(
                f"sparse, {method}",
                rooms=40,
                views=6,
                epochs=6,
                learning_rates=(3e-4,),
                aggregate="mode",
                loss="l1",
                method=method,
            )
            for method in METHODS
        ),
        DEV,
    ),
    # Median against ray-cast labels where occlusion is common (non-convex rooms, adapted and held out),
    # and the default recipe (mode + L1) against ray casting with L1.
    "nonconvex": (
        tuple(
            Capture(
                f"non-convex, {name}", rooms=40, views=6, epochs=6, learning_rates=(3e-4,), domain="nonconvex", **change
            )
            for name, change in (
                ("median+WBC", {}),
                ("ray casting+WBC", {"aggregate": "ray_casting"}),
                ("mode+L1", {"aggregate": "mode", "loss": "l1"}),
                ("ray casting+L1", {"aggregate": "ray_casting", "loss": "l1"}),
            )
        ),
        DEV,
    ),
    # Rounds at the recipe of ``mlc adapt`` and realistic sizes, beside one round of 6 epochs (the recipes' run), picked
    # by what these parts measured before free_space became the default.
    **{
        f"rounds_{regime}": (
            tuple(adapt_recipe(f"{regime}, {n} round{'s' * (n > 1)}", rooms, views, n, "vote_spread") for n in (1, 3)),
            DEV,
        )
        for regime, rooms, views in REGIMES
    },
    # Rounds picked and stopped by the occlusion-aware score (3 epochs a round, as parts rounds_sparse and rounds_dense
    # ran them), beside mlc adapt's one round of 10 epochs (the runs of ``default_adapt``), on the current target rooms.
    "rounds_free_space": (
        tuple(adapt_recipe(f"{regime}, 3 rounds", rooms, views, 3, "free_space") for regime, rooms, views in REGIMES)
        + DEFAULT_ADAPT,
        DEV,
    ),
    # The recipe of ``mlc adapt`` in both regimes, the runs every selection score is chosen on (the first captures of
    # ``rounds_sparse`` and ``rounds_dense``).
    "default_recipe": (
        tuple(adapt_recipe(f"{regime}, mode+L1", rooms, views) for regime, rooms, views in REGIMES),
        DEV,
    ),
    # ``mlc adapt`` with its defaults (10 epochs) in both regimes; its first 6 epochs are what a 6-epoch run trains
    # (the rate decays per epoch and each epoch's data order has its own seed), so one run measures both budgets.
    "default_adapt": (DEFAULT_ADAPT, DEV),
    # The recipe default re-derived on dev: mlc adapt's defaults (the runs of default_adapt) beside the other recipes at
    # the same rate and budget, in both regimes.
    "recipes_adapt": (
        DEFAULT_ADAPT
        + tuple(
            replace(adapt_recipe(f"{regime}, {name}", rooms, views, epochs=10), **change)
            for regime, rooms, views in REGIMES
            for name, change in OTHER_RECIPES
        ),
        DEV,
    ),
    # The numbers reported against the targets: the same on 5 test seeds, run once, after dev chose the defaults.
    "test_default_adapt": (DEFAULT_ADAPT, benchmark_seeds("test", 5)),
    # The supervised bound on the same test seeds beside the runs of test_default_adapt: the share of its gain kept.
    "test_bound": (DEFAULT_ADAPT + BOUND, benchmark_seeds("test", 5)),
    # The paper's recipe (median pseudo-labels and WBC) on the same test seeds beside the runs of test_default_adapt, at
    # mlc adapt's rate and budget: the baseline of issue 25, item 4.
    "test_paper_recipe": (DEFAULT_ADAPT + PAPER_RECIPE, benchmark_seeds("test", 5)),
    # Issue 26: mlc adapt's defaults on 20 rooms of 24 views captured exactly and under --preset real-capture, held
    # out on exact rooms of the shifted domain (the next building, another style).
    "real_capture": ((CAPTURED["exact"], CAPTURED["real-capture"]), DEV),
    # Issue 26's numbers against its targets: the same on 5 test seeds, run once, after dev chose the defaults (the
    # anchor stays off: dev measured it on the preset only, not in the default regimes).
    "test_real_capture": ((CAPTURED["exact"], CAPTURED["real-capture"]), benchmark_seeds("test", 5)),
    # Issue 42: the same with the preset's rooms turned upright first, as mlc adapt's align stage now does (the exact
    # and the unaligned runs are those of test_real_capture).
    "test_real_capture_upright": (
        (CAPTURED["exact"], CAPTURED["real-capture"], UPRIGHT_PRESET),
        benchmark_seeds("test", 5),
    ),
    # Issue 26, item 2: mlc adapt under each of the two conditions that cost the labels most (part capture_conditions),
    # alone, beside the exact capture of real_capture (the same runs), held out on the same shifted rooms.
    "conditions_adapt": ((CAPTURED["exact"], CAPTURED["doorways"], CAPTURED["walk"]), DEV),
    # Issue 26, item 3: a fifth of the adapted rooms held back from training, the checkpoint picked by their label-free
    # score (benchmarks.held_back measured what unseen rooms can give), beside the same captures trained on every room.
    "held_back_adapt": (
        tuple(replace(CAPTURED[name], name=f"{name}, held back 20%", held_back=0.2) for name in HELD_BACK_CAPTURES)
        + tuple(CAPTURED[name] for name in HELD_BACK_CAPTURES),
        DEV,
    ),
    # Issue 26, item 3: a walk's frames are neighbours along one path; its pseudo-labels from and training on a random
    # third of them (further apart on average), beside the walk on all of them.
    "walk_frames": (
        (replace(CAPTURED["walk"], name="walk, a third of the frames", frame_fraction=1 / 3), CAPTURED["walk"]),
        DEV,
    ),
    # Issue 26, item 3: the same third of each room's frames on the exact capture and under --preset real-capture, to
    # see whether scoring on frames never trained on picks better beyond the walk.
    "frames_left_out": (
        tuple(
            replace(CAPTURED[name], name=f"{name}, a third of the frames", frame_fraction=1 / 3)
            for name in ("exact", "real-capture")
        )
        + (CAPTURED["exact"], CAPTURED["real-capture"]),
        DEV,
    ),
    # Issue 26, item 3: the mode with votes weighted d^-2 (part capture_conditions: the doorways' labels gained 7.3
    # points, the preset's 1.7 with an interval across zero) under the preset and the doorways, beside the same
    # captures' runs with every vote alike.
    "weighted_votes": (
        tuple(
            replace(CAPTURED[name], name=f"{name}, mode d^-2+L1", distance_power=2.0)
            for name in ("real-capture", "doorways")
        )
        + (CAPTURED["real-capture"], CAPTURED["doorways"]),
        DEV,
    ),
    # Issue 26, item 3: under the preset the fine-tune fits the adapted rooms and loses the next building (part
    # weighted_votes); a lower rate beside mlc adapt's, the label-free pick over both (mlc adapt --lr 1e-4 --lr 3e-4).
    "real_capture_rates": (
        (
            replace(
                CAPTURED["real-capture"], name="real-capture, mode+L1, lr 1e-4 or 3e-4", learning_rates=(1e-4, 3e-4)
            ),
            CAPTURED["real-capture"],
        ),
        DEV,
    ),
    # Issue 26, item 3: the preset's fine-tune fits the adapted rooms and loses the next building (parts weighted_votes,
    # real_capture_rates); every step pulls the weights back towards the pre-trained ones (L2-SP in AdamW's decoupled
    # form), at three strengths: after a step the deviation keeps 1 - lr * anchor_decay of itself, so at lr 3e-4 it
    # forgets over about 1 / (3e-4 * anchor_decay) steps (96 steps an epoch here): about 3.5 epochs at 10, 1.2 at 30,
    # a third of one at 100.
    "anchored": (
        tuple(
            replace(CAPTURED["real-capture"], name=f"real-capture, mode+L1, anchor {decay:g}", anchor_decay=decay)
            for decay in ANCHOR_DECAYS
        )
        + (CAPTURED["real-capture"],),
        DEV,
    ),
    # Part anchored's stronger anchor on the exact capture, beside it free: does the held-out gain under the preset
    # cost captures without its conditions?
    "anchored_exact": (
        (
            replace(
                CAPTURED["exact"],
                name=f"exact, mode+L1, anchor {EXACT_ANCHOR_DECAY:g}",
                anchor_decay=EXACT_ANCHOR_DECAY,
            ),
            CAPTURED["exact"],
        ),
        DEV,
    ),
    # Issue 25, item 4: SSLayout360-ST (mean teacher) at its own rates, 10 epochs, in both regimes, beside mlc adapt's
    # defaults; dev chooses its rate (its label-free pick over the rates is what a user of it would get). Two dev
    # seeds, not three: 8 runs of about 6 minutes a seed, and the pick agreed in all four seed-regime pairs.
    "mean_teacher_rates": (
        tuple(replace(capture, learning_rates=MEAN_TEACHER_RATES) for capture in MEAN_TEACHER) + DEFAULT_ADAPT,
        benchmark_seeds("dev", 2),
    ),
    # Issue 25, item 4: SSLayout360-ST at the rate dev chose, on the same test seeds beside the runs of
    # test_default_adapt.
    "test_mean_teacher": (DEFAULT_ADAPT + MEAN_TEACHER, benchmark_seeds("test", 5)),
    "quick": ((Capture("quick", rooms=2, views=3, epochs=1, held_out_rooms=3),), (0,)),
}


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


def labels_name(aggregate: str, distance_power: float) -> str:
    """The pseudo-labels' name in a stored run's ``pseudo_label_quality``: the aggregate, and ``d^-k`` where the votes
    are weighted."""
    return f"{aggregate} d^-{distance_power:g}" if distance_power else aggregate


def trained_labels(run: dict) -> str:
    """The name in a stored run's ``pseudo_label_quality`` of the pseudo-labels it trained on."""
    return labels_name(run.get("aggregate", "median"), run.get("distance_power", 0.0))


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


def pick(rows: list[dict], candidate: str) -> dict:
    """The checkpoint ``candidate`` selects, by the rule the flow applies (:func:`mlc.selection.lowest_score`)."""
    return lowest_score((row for row in rows if row.get("selectable", True)), lambda row: row["scores"][candidate])


def run_summary(rows: list[dict], candidate: str) -> dict:
    """One score on one run: its pick against the oracle on held-out and adapted rooms, and its Spearman."""
    chosen = pick(rows, candidate)
    return {
        "epoch": chosen["epoch"],
        "held_out": chosen["held_out_iou_2d"],
        "adapted": chosen["adapted_iou_2d"],
        "held_out_gap": max(r["held_out_iou_2d"] for r in rows) - chosen["held_out_iou_2d"],
        "spearman_held_out": spearman([r["scores"][candidate] for r in rows], [r["held_out_iou_2d"] for r in rows]),
        "spearman_adapted": spearman([r["scores"][candidate] for r in rows], [r["adapted_iou_2d"] for r in rows]),
    }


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


def percent(value: float) -> str:
    return f"{100 * value:.1f}"


def per_seed(summaries: list[dict], key: str, form: str) -> str:
    return " / ".join(form.format(x[key]).rstrip("%") for x in summaries)


def candidate_table(runs: list[dict]) -> list[str]:
    """Per capture and candidate: Spearman with held-out IoU and the pick's gap to the oracle, per seed."""
    lines = [
        (
            "| capture | score | Spearman held-out, per seed | Spearman adapted, per seed | held-out 2D IoU of the"
            " pick, per seed (%) | points below the oracle, per seed | worst gap |"
        ),
        "|---|---|---|---|---|---|---:|",
    ]
    for capture in dict.fromkeys(r["capture"] for r in runs):
        first_lr = next(r["lr"] for r in runs if r["capture"] == capture)
        chosen = [r for r in runs if r["capture"] == capture and r["lr"] == first_lr]
        for candidate in CANDIDATES:
            s = [run_summary(r["epochs"], candidate) for r in chosen]
            lines.append(
                f"| {capture} | `{candidate}` | {per_seed(s, 'spearman_held_out', '{:+.2f}')} |"
                f" {per_seed(s, 'spearman_adapted', '{:+.2f}')} | {per_seed(s, 'held_out', '{:.1%}')} |"
                f" {per_seed(s, 'held_out_gap', '{:.1%}')} | {100 * max(x['held_out_gap'] for x in s):.1f} |"
            )
    return lines


def candidate_summary(runs: list[dict]) -> list[str]:
    """Per candidate over every run (all captures, seeds and learning rates): how far its pick falls
    below the oracle epoch, and how well it ranks the checkpoints."""
    lines = [
        (
            "| score | mean points below the oracle | worst | runs within 1.5 points | mean Spearman, held-out | mean"
            " Spearman, adapted | runs with Spearman <= -0.6 |"
        ),
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for candidate in CANDIDATES:
        s = [run_summary(r["epochs"], candidate) for r in runs]
        gaps = np.array([x["held_out_gap"] for x in s]) * 100
        rho = np.array([x["spearman_held_out"] for x in s])
        lines.append(
            f"| `{candidate}` | {gaps.mean():.1f} | {gaps.max():.1f} | {np.sum(gaps <= 1.5)} of {len(s)} |"
            f" {np.nanmean(rho):+.2f} | {np.nanmean([x['spearman_adapted'] for x in s]):+.2f} | {np.sum(rho <= -0.6)}"
            f" of {len(s)} |"
        )
    return lines


def gain_table(runs: list[dict], candidate: str) -> list[str]:
    """Per capture and seed: pre-trained, pseudo-labels, the pick of ``candidate`` (over epochs and learning rates) and
    the oracle."""
    lines = [
        (
            "| capture | seed | predictions, adapted rooms (%) | median / mean / mode / ray-cast pseudo-labels (%) |"
            f" adapted rooms: pre-trained -> `{candidate}` pick (gain) | share of the pseudo-labels' gain kept |"
            " held-out rooms: pre-trained -> pick (gain) | oracle held-out (%) | picked lr, epoch |"
        ),
        "|---|---:|---:|---|---|---:|---|---:|---|",
    ]
    for capture in dict.fromkeys(r["capture"] for r in runs):
        for seed in sorted({r["seed"] for r in runs if r["capture"] == capture}):
            group = [r for r in runs if r["capture"] == capture and r["seed"] == seed]
            checkpoints = [(r["lr"], row) for r in group for row in r["epochs"]]
            lr, chosen = min(checkpoints, key=lambda c: c[1]["scores"][candidate])
            first = group[0]["epochs"][0]
            q = group[0]["pseudo_label_quality"]
            oracle = max(row["held_out_iou_2d"] for _, row in checkpoints)
            labels_gain = q[trained_labels(group[0])] - first["adapted_iou_2d"]
            lines.append(
                f"| {capture} | {seed} | {percent(q['predictions'])} |"
                f" {' / '.join(percent(q[a]) if a in q else '-' for a in AGGREGATES)} |"
                f" {percent(first['adapted_iou_2d'])} -> {percent(chosen['adapted_iou_2d'])}"
                f" ({100 * (chosen['adapted_iou_2d'] - first['adapted_iou_2d']):+.1f}) |"
                f" {(chosen['adapted_iou_2d'] - first['adapted_iou_2d']) / labels_gain:.0%}"
                f" | {percent(first['held_out_iou_2d'])} -> {percent(chosen['held_out_iou_2d'])}"
                f" ({100 * (chosen['held_out_iou_2d'] - first['held_out_iou_2d']):+.1f}) | {percent(oracle)} | {lr:g},"
                f" {chosen['epoch']} |"
            )
    return lines


def signed(interval: Interval) -> str:
    return f"{points(interval.mean)} [{points(interval.low)}, {points(interval.high)}]"


def paired_rooms(runs: list[dict], capture: str, candidate: str) -> dict[str, dict[int, tuple[list, list]]]:
    """Per seed of ``capture``, room by room: ``held_out`` and ``adapted`` (the pick of ``candidate`` over the seed's
    epochs and learning rates, and the pre-trained model), ``below`` (the oracle checkpoint and the pick) and ``blind``
    (the pick and the mean over the fine-tuned checkpoints: what a choice without any score gets on average; the
    oracle is the maximum of a series that swings by points between epochs)."""
    pairs: dict[str, dict[int, tuple[list, list]]] = {"held_out": {}, "adapted": {}, "below": {}, "blind": {}}
    for seed in sorted({r["seed"] for r in runs if r["capture"] == capture}):
        group = [r for r in runs if r["capture"] == capture and r["seed"] == seed]
        checkpoints = [row for r in group for row in r["epochs"]]
        chosen = pick(checkpoints, candidate)
        oracle = max(checkpoints, key=lambda row: row["held_out_iou_2d"])
        first = group[0]["epochs"][0]
        # Every round's epochs from 1: a round's epoch 0 is the model it starts from, counted once already.
        tuned = [row["held_out_rooms"] for row in checkpoints if row["epoch"] > 0]
        pairs["held_out"][seed] = (chosen["held_out_rooms"], first["held_out_rooms"])
        pairs["adapted"][seed] = (chosen["adapted_rooms"], first["adapted_rooms"])
        pairs["below"][seed] = (oracle["held_out_rooms"], chosen["held_out_rooms"])
        pairs["blind"][seed] = (chosen["held_out_rooms"], np.mean(tuned, axis=0).tolist())
    return pairs


def pooled(pairs: dict[int, tuple[list, list]]) -> Interval:
    """The paired difference over every seed's rooms, with its interval."""
    return paired_interval([a for a, _ in pairs.values()], [b for _, b in pairs.values()])


def in_regime(capture: str, recipe: str) -> str:
    """The capture of ``recipe`` in ``capture``'s regime (the first word of a capture's name)."""
    return f"{capture.split(',')[0]}, {recipe}"


def picks_against(runs: list[dict], capture: str, baseline: str, candidate: str) -> dict[str, dict[int, tuple]]:
    """Room by room on the seeds both ran: ``held_out`` and ``adapted`` of ``capture``'s pick by ``candidate``
    against ``baseline``'s pick."""
    ours, theirs = paired_rooms(runs, capture, candidate), paired_rooms(runs, baseline, candidate)
    seeds = sorted(set(ours["held_out"]) & set(theirs["held_out"]))
    return {key: {s: (ours[key][s][0], theirs[key][s][0]) for s in seeds} for key in ("held_out", "adapted")}


def seed_means(pairs: dict[int, tuple[list, list]]) -> list[float]:
    return [float(np.mean(np.subtract(a, b))) for a, b in pairs.values()]


def interval_table(runs: list[dict], candidate: str) -> list[str]:
    """Per capture, pooled over its seeds and their rooms: the gain of ``candidate``'s pick (over the epochs and
    learning rates of each seed) on held-out and adapted rooms, how far it falls below the oracle checkpoint and how
    far it is above the fine-tuned checkpoints' mean, each a paired difference room by room with its 95% bootstrap
    interval (:mod:`benchmarks.protocol`)."""
    lines = [
        (
            f"| capture | seeds | held-out gain of the `{candidate}` pick, points [95% interval] | per seed |"
            " adapted-room gain [95% interval] | per seed | pick below the oracle [95% interval] | held-out: pick"
            " minus the fine-tuned checkpoints' mean [95% interval] | per seed | standard error of one seed's"
            " held-out gain |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for capture in dict.fromkeys(r["capture"] for r in runs):
        pairs = paired_rooms(runs, capture, candidate)

        def per_seed(key: str) -> str:
            return " / ".join(map(points, seed_means(pairs[key])))

        errors = [np.std(np.subtract(a, b), ddof=1) / np.sqrt(len(a)) for a, b in pairs["held_out"].values()]
        lines.append(
            f"| {capture} | {', '.join(map(str, pairs['held_out']))} | {signed(pooled(pairs['held_out']))} |"
            f" {per_seed('held_out')} | {signed(pooled(pairs['adapted']))} | {per_seed('adapted')} |"
            f" {signed(pooled(pairs['below']))} | {signed(pooled(pairs['blind']))} | {per_seed('blind')} |"
            f" {100 * np.median(errors):.1f} (median) |"
        )
    return lines


# Issue 25's targets for mlc adapt's defaults on the test seeds: the held-out gain's mean and its interval's lower end
# per regime (the first word of a capture's name), the adapted rooms' mean gain, and the pick's distance to the oracle.
HELD_OUT_TARGETS = {"sparse": (0.15, 0.10), "dense": (0.20, 0.15)}
ADAPTED_TARGET = 0.15
ORACLE_WITHIN, ORACLE_SHARE, ORACLE_WORST = 0.015, 0.9, 0.03


def targets_table(runs: list[dict], candidate: str) -> list[str]:
    """Each target, what the runs measured, and whether it is met."""
    lines = ["| target | measured | verdict |", "|---|---|---|"]
    gaps = []
    for capture in dict.fromkeys(r["capture"] for r in runs):
        pairs = paired_rooms(runs, capture, candidate)
        mean_target, low_target = HELD_OUT_TARGETS[capture.split(",")[0]]
        held_out, adapted = pooled(pairs["held_out"]), pooled(pairs["adapted"])
        gaps += seed_means(pairs["below"])
        lines += [
            (
                f"| {capture}: held-out gain at least {100 * mean_target:+.0f}, interval's lower end at least"
                f" {100 * low_target:+.0f} | {signed(held_out)} |"
                f" {verdict(held_out.mean >= mean_target and held_out.low >= low_target)} |"
            ),
            (
                f"| {capture}: adapted-room gain at least {100 * ADAPTED_TARGET:+.0f} | {signed(adapted)} |"
                f" {verdict(adapted.mean >= ADAPTED_TARGET)} |"
            ),
        ]
    within = sum(gap <= ORACLE_WITHIN for gap in gaps)
    lines.append(
        f"| the pick within {100 * ORACLE_WITHIN:.1f} points of the oracle in {ORACLE_SHARE:.0%} of runs, never more"
        f" than {100 * ORACLE_WORST:.0f} below | {within} of {len(gaps)} runs within, worst {100 * max(gaps):.1f}"
        f" below | {verdict(within >= ORACLE_SHARE * len(gaps) and max(gaps) <= ORACLE_WORST)} |"
    )
    return lines


# Issue 26's targets under --preset real-capture (on the test seeds): the held-out gain and its interval's lower end,
# the adapted rooms' gain, the share of the exact capture's gain kept, and the ray-cast labels' lead over the median's.
PRESET_HELD_OUT_TARGETS = (0.12, 0.08)
PRESET_ADAPTED_TARGET = 0.10
PRESET_SHARE = 0.7
RAY_CAST_LEAD = 0.03


def share_of(gain: float, reference: float) -> str:
    """``gain`` as a share of ``reference``; where the reference gained nothing a share means nothing: both gains."""
    return f"{gain / reference:.0%}" if reference > 0 else f"{points(gain)} against {points(reference)}"


def capture_targets_table(runs: list[dict], candidate: str, preset: str, exact: str) -> list[str]:
    """Issue 26's targets: capture ``preset``'s gains at its pick by ``candidate``, their share of capture ``exact``'s
    gains on the same seeds (pooled means; met when the preset's gain is at least that share of the exact capture's,
    which also decides where the exact capture lost), and its ray-cast pseudo-labels minus its median ones (the mean
    over seeds of each run's mean over rooms)."""
    ours, theirs = paired_rooms(runs, preset, candidate), paired_rooms(runs, exact, candidate)
    held_out, adapted = pooled(ours["held_out"]), pooled(ours["adapted"])
    mean_target, low_target = PRESET_HELD_OUT_TARGETS
    lines = [
        "| target | measured | per seed | verdict |",
        "|---|---|---|---|",
        (
            f"| {preset}: held-out gain at least {100 * mean_target:+.0f}, interval's lower end at least"
            f" {100 * low_target:+.0f} | {signed(held_out)} | {' / '.join(map(points, seed_means(ours['held_out'])))}"
            f" | {verdict(held_out.mean >= mean_target and held_out.low >= low_target)} |"
        ),
        (
            f"| {preset}: adapted-room gain at least {100 * PRESET_ADAPTED_TARGET:+.0f} | {signed(adapted)} |"
            f" {' / '.join(map(points, seed_means(ours['adapted'])))} |"
            f" {verdict(adapted.mean >= PRESET_ADAPTED_TARGET)} |"
        ),
    ]
    for key, where in (("held_out", "held-out"), ("adapted", "adapted-room")):
        seeds = sorted(set(ours[key]) & set(theirs[key]))
        mine, reference = (pooled({s: rooms[key][s] for s in seeds}).mean for rooms in (ours, theirs))
        per_seed = zip(*(seed_means({s: rooms[key][s] for s in seeds}) for rooms in (ours, theirs)))
        lines.append(
            f"| {preset}: {where} gain at least {PRESET_SHARE:.0%} of {exact}'s | {share_of(mine, reference)} |"
            f" {' / '.join(share_of(a, b) for a, b in per_seed)} | {verdict(mine >= PRESET_SHARE * reference)} |"
        )
    quality = [r["pseudo_label_quality"] for r in runs if r["capture"] == preset]
    leads = [q["ray_casting"] - q["median"] for q in quality]
    lines.append(
        f"| {preset}: ray-cast pseudo-labels at least {100 * RAY_CAST_LEAD:.0f} points above the median's (adapted"
        f" rooms) | {points(float(np.mean(leads)))} | {' / '.join(map(points, leads))} |"
        f" {verdict(np.mean(leads) >= RAY_CAST_LEAD)} |"
    )
    return lines


# Issue 42's targets for the preset turned upright: adapted-room and held-out gains, and the pick's distance from the
# best checkpoint held out in the median run.
UPRIGHT_ADAPTED_TARGET, UPRIGHT_HELD_OUT_TARGET, UPRIGHT_PICK_GAP = 0.16, 0.08, 0.02


def over_seeds(values: list[float]) -> str:
    """Points per seed as their mean with its 95% t interval over the seeds."""
    interval = seed_interval(values)
    return f"{points(interval.mean)} [{points(interval.low)}, {points(interval.high)}]"


def upright_targets_table(runs: list[dict], candidate: str, upright: str, unaligned: str) -> list[str]:
    """Issue 42's targets for capture ``upright`` at its pick by ``candidate``, with 95% t intervals over seeds (the
    seed is the unit) and the rooms' bootstrap beside them, then its picks minus those of capture ``unaligned`` (the
    same rooms, not turned upright) seed by seed."""
    ours, theirs = paired_rooms(runs, upright, candidate), paired_rooms(runs, unaligned, candidate)
    adapted, held_out = seed_means(ours["adapted"]), seed_means(ours["held_out"])
    gaps = seed_means(ours["below"])
    lines = [
        "| target | measured: seeds' mean [t interval over seeds] | rooms' bootstrap | per seed | verdict |",
        "|---|---|---|---|---|",
        (
            f"| {upright}: adapted-room gain at least {100 * UPRIGHT_ADAPTED_TARGET:+.0f} | {over_seeds(adapted)} |"
            f" {signed(pooled(ours['adapted']))} | {' / '.join(map(points, adapted))} |"
            f" {verdict(np.mean(adapted) >= UPRIGHT_ADAPTED_TARGET)} |"
        ),
        (
            f"| {upright}: held-out gain at least {100 * UPRIGHT_HELD_OUT_TARGET:+.0f}, its interval's lower end"
            f" above 0 | {over_seeds(held_out)} | {signed(pooled(ours['held_out']))} |"
            f" {' / '.join(map(points, held_out))} |"
            f" {verdict(np.mean(held_out) >= UPRIGHT_HELD_OUT_TARGET and seed_interval(held_out).low > 0)} |"
        ),
        (
            f"| {upright}: the pick within {100 * UPRIGHT_PICK_GAP:.0f} points of the best checkpoint held out, median"
            f" run | {points(float(np.median(gaps)))} below (median) | | {' / '.join(map(points, gaps))} |"
            f" {verdict(np.median(gaps) <= UPRIGHT_PICK_GAP)} |"
        ),
    ]
    for key, where in (("adapted", "adapted rooms"), ("held_out", "held out")):
        seeds = sorted(set(ours[key]) & set(theirs[key]))
        differences = [float(np.mean(np.subtract(ours[key][s][0], theirs[key][s][0]))) for s in seeds]
        lines.append(
            f"| {upright} minus {unaligned}, the picks on the {where} (no target) | {over_seeds(differences)} | |"
            f" {' / '.join(map(points, differences))} | |"
        )
    return lines


def variant_table(runs: list[dict], candidate: str, variants: list[str]) -> list[str]:
    """Per capture of ``variants`` (rooms held back, frames left out): the held-out and adapted-room 2D IoU of its pick
    minus the pick of the same capture trained on all of it (the capture of the same first word, "..., mode+L1"), room
    by room, per seed."""
    lines = [
        (
            "| capture | seeds | held-out: this capture minus all of it trained on, points [95% interval] | per seed |"
            " adapted rooms, the same | per seed |"
        ),
        "|---|---|---|---|---|---|",
    ]
    for capture in variants:
        pairs = picks_against(runs, capture, in_regime(capture, "mode+L1"), candidate)
        if not pairs["held_out"]:
            continue
        cells = [f"{signed(pooled(pairs[key]))} | {' / '.join(map(points, seed_means(pairs[key])))}" for key in pairs]
        lines.append(f"| {capture} | {', '.join(map(str, pairs['held_out']))} | {' | '.join(cells)} |")
    return lines


def recipe_table(runs: list[dict], candidate: str, reference: str = "mode+L1") -> list[str]:
    """Per capture of another recipe or method (not the supervised bound): the held-out and adapted-room 2D IoU of
    its pick by ``candidate`` minus the pick of the ``reference`` recipe in the same regime (the first word of a
    capture's name), room by room on the seeds both ran, with its interval."""
    lines = [
        (
            f"| capture | seeds | held-out: this recipe minus {reference}, points [95% interval] | per seed |"
            " adapted rooms, the same | per seed |"
        ),
        "|---|---|---|---|---|---|",
    ]
    for capture in dict.fromkeys(r["capture"] for r in runs if r["method"] != "supervised"):
        baseline = in_regime(capture, reference)
        if capture == baseline:
            continue
        pairs = picks_against(runs, capture, baseline, candidate)
        if not pairs["held_out"]:
            continue
        lines.append(
            f"| {capture} | {', '.join(map(str, pairs['held_out']))} | {signed(pooled(pairs['held_out']))} |"
            f" {' / '.join(map(points, seed_means(pairs['held_out'])))} |"
            f" {signed(pooled(pairs['adapted']))} |"
            f" {' / '.join(map(points, seed_means(pairs['adapted'])))} |"
        )
    return lines


BOUND_SHARE = 0.75  # issue 25: the share of the supervised bound's mean held-out gain the champion recovers


def bound_table(runs: list[dict], candidate: str) -> list[str]:
    """Per regime (the first word of a capture's name): the held-out gain of 360-MLC's pick by ``candidate`` and of the
    supervised bound at its oracle checkpoint (labels read to pick it, so the bound is optimistic and the share
    conservative), and the share of the bound's mean gain that 360-MLC recovers, against the target."""
    lines = [
        (
            f"| regime | seeds | 360-MLC held-out gain (`{candidate}` pick) [95% interval] | per seed | supervised"
            " bound, oracle checkpoint [95% interval] | per seed | share of the bound's gain recovered | per seed |"
            f" at least {BOUND_SHARE:.0%} |"
        ),
        "|---|---|---|---|---|---|---:|---|---|",
    ]
    mlc_captures = dict.fromkeys(r["capture"] for r in runs if r["method"] == "360-MLC")
    for capture in mlc_captures:
        regime = capture.split(",")[0]
        bound = next(
            (r["capture"] for r in runs if r["method"] == "supervised" and r["capture"].startswith(regime)), None
        )
        if bound is None:
            continue
        ours, supervised = paired_rooms(runs, capture, candidate)["held_out"], paired_rooms(runs, bound, candidate)
        seeds = sorted(set(ours) & set(supervised["held_out"]))
        mlc = {s: ours[s] for s in seeds}
        # The oracle's rooms against the pre-trained model's (the first row of every run).
        oracle = {s: (supervised["below"][s][0], supervised["held_out"][s][1]) for s in seeds}
        mlc_gain, bound_gain = pooled(mlc), pooled(oracle)
        share = mlc_gain.mean / bound_gain.mean
        shares = [m / b for m, b in zip(seed_means(mlc), seed_means(oracle))]
        lines.append(
            f"| {regime} | {', '.join(map(str, seeds))} | {signed(mlc_gain)} |"
            f" {' / '.join(map(points, seed_means(mlc)))} | {signed(bound_gain)} |"
            f" {' / '.join(map(points, seed_means(oracle)))} | {share:.0%} |"
            f" {' / '.join(f'{x:.0%}' for x in shares)} | {'met' if share >= BOUND_SHARE else '**MISSED**'} |"
        )
    return lines


def within_epochs(runs: list[dict], budget: int) -> list[dict]:
    """The runs as a run of ``budget`` epochs would have them: their checkpoints up to that epoch."""
    return [
        {
            **run,
            "capture": f"{run['capture']}, first {budget} epochs",
            "epochs": [r for r in run["epochs"] if r["epoch"] <= budget],
        }
        for run in runs
    ]


def budget_table(runs: list[dict], candidate: str, budget: int) -> list[str]:
    """Per capture: the held-out 2D IoU of ``candidate``'s pick over every epoch minus its pick over the first
    ``budget`` epochs, room by room with its interval, and the epochs picked."""
    lines = [
        (
            f"| capture | seeds | held-out: all epochs minus the first {budget}, points [95% interval] | per seed |"
            " adapted rooms, the same | epoch picked (all epochs) |"
        ),
        "|---|---|---|---|---|---|",
    ]
    for capture in dict.fromkeys(r["capture"] for r in runs):
        group = sorted((r for r in runs if r["capture"] == capture), key=lambda r: r["seed"])
        full = [pick(r["epochs"], candidate) for r in group]
        cut = [pick(r["epochs"], candidate) for r in within_epochs(group, budget)]
        pairs = {
            key: {r["seed"]: (a[key], b[key]) for r, a, b in zip(group, full, cut)}
            for key in ("held_out_rooms", "adapted_rooms")
        }
        lines.append(
            f"| {capture} | {', '.join(str(r['seed']) for r in group)} | {signed(pooled(pairs['held_out_rooms']))} |"
            f" {' / '.join(map(points, seed_means(pairs['held_out_rooms'])))} |"
            f" {signed(pooled(pairs['adapted_rooms']))} | {', '.join(str(row['epoch']) for row in full)} |"
        )
    return lines


def rounds_table(runs: list[dict]) -> list[str]:
    """Per seed: each round's checkpoint picked by the run's own selection score (2D IoU on held-out and adapted
    rooms)."""
    lines = [
        (
            "| capture | picked by | seed | rounds run | held-out 2D IoU per round (%) | adapted 2D IoU per round (%)"
            " | picked epoch per round |"
        ),
        "|---|---|---:|---:|---|---|---|",
    ]
    for run in runs:
        numbers = sorted({row["round"] for row in run["epochs"]})
        candidate = run["selection"]
        picks = [pick([row for row in run["epochs"] if row["round"] == k], candidate) for k in numbers]
        first = run["epochs"][0]
        lines.append(
            f"| {run['capture']} | `{candidate}` | {run['seed']} | {len(numbers)} |"
            f" {percent(first['held_out_iou_2d'])} ->"
            f" {' -> '.join(percent(p['held_out_iou_2d']) for p in picks)} | {percent(first['adapted_iou_2d'])} ->"
            f" {' -> '.join(percent(p['adapted_iou_2d']) for p in picks)} |"
            f" {', '.join(str(p['epoch']) for p in picks)} |"
        )
    return lines


def rounds_gain_table(runs: list[dict], candidate: str, reference: str = "mode+L1") -> list[str]:
    """Per capture of several rounds: the round its pick by ``candidate`` comes from, and that pick's held-out and
    adapted-room 2D IoU minus round 1's pick in the same run, and minus the one-round ``reference`` capture of its
    regime (the first word of a capture's name), room by room with their intervals."""
    lines = [
        (
            "| capture | seeds | round picked, per seed | held-out: pick minus round 1's pick [95% interval] |"
            f" per seed | held-out: pick minus one round of {reference} [95% interval] | per seed | adapted rooms:"
            f" pick minus one round of {reference} [95% interval] | per seed |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for capture in dict.fromkeys(r["capture"] for r in runs if any(row["round"] > 1 for row in r["epochs"])):
        group = {r["seed"]: r for r in runs if r["capture"] == capture}
        against_one_round = picks_against(runs, capture, in_regime(capture, reference), candidate)
        seeds = list(against_one_round["held_out"])
        picked = {s: pick(group[s]["epochs"], candidate) for s in seeds}
        first = {s: pick([row for row in group[s]["epochs"] if row["round"] == 1], candidate) for s in seeds}
        against_first = {s: (picked[s]["held_out_rooms"], first[s]["held_out_rooms"]) for s in seeds}
        cells = [", ".join(str(picked[s]["round"]) for s in seeds)]
        for pairs in (against_first, against_one_round["held_out"], against_one_round["adapted"]):
            cells += [signed(pooled(pairs)), " / ".join(map(points, seed_means(pairs)))]
        lines.append(f"| {capture} | {', '.join(map(str, seeds))} | {' | '.join(cells)} |")
    return lines


def methods_table(runs: list[dict], candidate: str) -> list[str]:
    """Per seed: each method's held-out gain at the pick of ``candidate``, 360-MLC's lead over SSLayout360-ST,
    and the share of the supervised bound's gain (at its oracle epoch) that 360-MLC recovers."""
    lines = [
        (
            f"| seed | pre-trained, held-out (%) | {' | '.join(f'{m}: `{candidate}` pick (gain)' for m in METHODS)} |"
            " 360-MLC minus SSLayout360-ST (points) | share of the supervised oracle's gain recovered by 360-MLC |"
        ),
        "|---:|---:|" + "---|" * len(METHODS) + "---:|---:|",
    ]
    for seed in sorted({r["seed"] for r in runs}):
        by_method = {r["method"]: r["epochs"] for r in runs if r["seed"] == seed}
        if set(by_method) != set(METHODS):
            continue
        before = by_method["360-MLC"][0]["held_out_iou_2d"]
        picked = {m: pick(rows, candidate)["held_out_iou_2d"] for m, rows in by_method.items()}
        bound = max(row["held_out_iou_2d"] for row in by_method["supervised"])
        lines.append(
            f"| {seed} | {percent(before)} |"
            f" {' | '.join(f'{percent(picked[m])} ({100 * (picked[m] - before):+.1f})' for m in METHODS)} |"
            f" {100 * (picked['360-MLC'] - picked['SSLayout360-ST']):+.1f} |"
            f" {(picked['360-MLC'] - before) / (bound - before):.0%} |"
        )
    return lines


def what_ran(capture: Capture) -> str:
    """A capture's run in words: the method and its recipe, the data and the budget."""
    if capture.method == "360-MLC":
        weighted = f" (votes weighted d^-{capture.distance_power:g})" if capture.distance_power else ""
        anchored = (
            f", weights pulled back to the pre-trained ones (anchor_decay {capture.anchor_decay:g})"
            if capture.anchor_decay
            else ""
        )
        method = f"360-MLC with {capture.aggregate} pseudo-labels{weighted} and {capture.loss.upper()}{anchored}"
    elif capture.method == "supervised":
        method = "fine-tuning on the labels with L1 (the supervised bound)"
    else:
        method = "SSLayout360-ST (mean teacher, no source data)"
    rounds = f" x {capture.rounds} rounds picked by `{capture.selection}`" if capture.rounds > 1 else ""
    rates = ", ".join(f"{lr:g}" for lr in capture.learning_rates)
    captured = "" if capture.conditions == REFERENCE else f" captured {capture.conditions}"
    captured += " turned upright by `mlc align`" if capture.upright else ""
    held_out = f", held out on {capture.held_out_domain} rooms" if capture.held_out_domain else ""
    held_back = (
        f", {capture.held_back:.0%} of the rooms held back from training and scored alone (their pick: a fine-tuned"
        " epoch)"
        if capture.held_back
        else ""
    )
    frames = (
        f", pseudo-labels from and training on {capture.frame_fraction:.0%} of each room's frames (all scored)"
        if capture.frame_fraction < 1
        else ""
    )
    return (
        f"{method}, {capture.rooms} rooms x {capture.views} views{captured}, {capture.epochs} epochs{rounds}, lr"
        f" {rates}{held_out}{held_back}{frames}"
    )


def expected_runs(part: str) -> int:
    captures, seeds = PARTS[part]
    return len(seeds) * sum(len(c.learning_rates) for c in captures)


def render(part: str, runs: list[dict], seconds: float | None) -> str:
    """The part's section of BENCHMARKS.md; ``seconds`` is how long this invocation took, None where its tables are
    rendered again from stored runs."""
    captures, seeds = PARTS[part]
    invocation = "rendered again from the stored runs" if seconds is None else f"this invocation {seconds / 60:.0f} min"
    partial = (
        f" (PARTIAL: {len(runs)} of {expected_runs(part)} runs, seeds"
        f" {', '.join(str(s) for s in sorted({r['seed'] for r in runs}))})"
        if len(runs) < expected_runs(part)
        else ""
    )
    described = "; ".join(f"{c.name}: {what_ran(c)}" for c in captures)
    per_room = all("held_out_rooms" in row for r in runs for row in r["epochs"])
    return "\n".join(
        [
            f"## Selection scores and capture size: part `{part}`{partial}",
            "",
            (
                "From the shipped checkpoint on"
                f" {' and '.join(sorted({c.domain for c in captures}))}-domain rooms of {HEIGHT}x{2 * HEIGHT}:"
                f" {described};"
                f" seeds {', '.join(map(str, seeds))}. Held-out rooms:"
                f" {', '.join(sorted({str(c.held_out_rooms) for c in captures}))} rooms x {HELD_OUT_VIEWS} views"
                " of seed 3000"
                " + seed, of the same domain unless said. Every checkpoint is scored by every candidate on the"
                " adapted rooms (those held back, where said; labels never read for that). Spearman: rank"
                " correlation of the score with GT 2D IoU across one run's checkpoints (negative is right)."
                " Fine-tuning time summed over the runs"
                f" {sum(r['training_s'] for r in runs) / 60:.0f} min (scoring every checkpoint comes on top;"
                f" {invocation}). Command: `.venv/bin/python -m benchmarks.selection --part {part} --write`."
            ),
            "",
            "Selection candidates over all runs of the part:",
            "",
            *candidate_summary(runs),
            "",
            "Per capture and seed (each capture at its first learning rate):",
            "",
            *candidate_table(runs),
            "",
            (
                f"What a user gets with the default score (`{DEFAULT_SELECTION}`), picking over the epochs and learning"
                " rates of each seed:"
            ),
            "",
            *gain_table(runs, DEFAULT_SELECTION),
            *(
                [
                    "",
                    (
                        "The same picks with their intervals (paired differences room by room, pooled over seeds;"
                        " bootstrap over seeds, then rooms; the oracle is the best checkpoint by held-out mean, so"
                        " its gap is optimistic):"
                    ),
                    "",
                    *interval_table(runs, DEFAULT_SELECTION),
                ]
                if per_room
                else []
            ),
            *(
                [
                    "",
                    f"The same runs cut at {EPOCH_BUDGET} epochs (their picks among the first {EPOCH_BUDGET}):",
                    "",
                    *interval_table(within_epochs(runs, EPOCH_BUDGET), DEFAULT_SELECTION),
                    "",
                    *budget_table(runs, DEFAULT_SELECTION, EPOCH_BUDGET),
                ]
                if part in ("default_adapt", "test_default_adapt")
                else []
            ),
            *(
                ["", "Issue 25's targets (on the test seeds):", "", *targets_table(runs, DEFAULT_SELECTION)]
                if part == "test_default_adapt"
                else []
            ),
            *(
                [
                    "",
                    "Issue 26's targets (on the test seeds):",
                    "",
                    *capture_targets_table(
                        runs, DEFAULT_SELECTION, CAPTURED["real-capture"].name, CAPTURED["exact"].name
                    ),
                ]
                if part == "test_real_capture"
                else []
            ),
            *(
                [
                    "",
                    "Issue 42's targets (on the test seeds):",
                    "",
                    *upright_targets_table(runs, DEFAULT_SELECTION, UPRIGHT_PRESET.name, CAPTURED["real-capture"].name),
                ]
                if part == "test_real_capture_upright"
                else []
            ),
            *(
                [
                    "",
                    (
                        "Self-training rounds (each round re-labels with the last round's pick by the run's score"
                        " and stops when that score stops improving; first value: the pre-trained model):"
                    ),
                    "",
                    *rounds_table(runs),
                    *(
                        ["", "The rounds' pick against round 1's and against one round (room by room):", ""]
                        + rounds_gain_table(runs, DEFAULT_SELECTION)
                        if per_room
                        else []
                    ),
                ]
                if any(c.rounds > 1 for c in captures)
                else []
            ),
            *(
                [
                    "",
                    (
                        "Methods at the same budget (held-out rooms; each method's checkpoint picked by"
                        f" `{DEFAULT_SELECTION}`, the supervised bound also at its oracle epoch):"
                    ),
                    "",
                    *methods_table(runs, DEFAULT_SELECTION),
                ]
                if set(METHODS) <= {c.method for c in captures}
                else []
            ),
            *(
                [
                    "",
                    "Other recipes and methods against mlc adapt's at the same budget (each at its own pick):",
                    "",
                    *recipe_table(runs, DEFAULT_SELECTION),
                ]
                if per_room
                and len(
                    {
                        (c.method, c.aggregate, c.distance_power, c.loss, c.anchor_decay)
                        for c in captures
                        if c.method != "supervised"
                    }
                )
                > 1
                else []
            ),
            *(
                [
                    "",
                    "Rooms held back or frames left out against the same capture trained on all of it (each at its"
                    " pick):",
                    "",
                    *variant_table(
                        runs, DEFAULT_SELECTION, [c.name for c in captures if c.held_back or c.frame_fraction < 1]
                    ),
                ]
                if per_room and any(c.held_back or c.frame_fraction < 1 for c in captures)
                else []
            ),
            *(
                [
                    "",
                    "The supervised bound (issue 25's target: the share of its gain that 360-MLC recovers):",
                    "",
                    *bound_table(runs, DEFAULT_SELECTION),
                ]
                if per_room and {"360-MLC", "supervised"} <= {c.method for c in captures}
                else []
            ),
        ]
    )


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
        write_section(f"selection_{args.part}", body)
        store_runs(args.part, args.work)


if __name__ == "__main__":
    main()
