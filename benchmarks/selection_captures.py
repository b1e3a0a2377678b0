"""What a run of :mod:`benchmarks.selection` adapts to and how (:class:`Capture`), and the recipes and captures its
parts compare."""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

from benchmarks.capture_conditions import REFERENCE
from benchmarks.protocol import benchmark_seeds
from mlc.entropy import h_mlc_density
from mlc.selection import DEFAULT_SELECTION, SELECTION_SCORES

HEIGHT = 256


DEV = benchmark_seeds("dev", 3)  # every part chooses: the defaults came from these


# Held-out rooms per seed. Measured at 30 (parts default_adapt, test_default_adapt): one seed's held-out gain has a
# standard error of 2.4-2.6 points and the 95% interval over 5 seeds is about 6 points wide (1.5 per seed would take
# about 90 rooms); the interval table prints both.
HELD_OUT_ROOMS, HELD_OUT_VIEWS = 30, 4


EPOCH_BUDGET = 6  # the epochs every run before part default_adapt trained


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


# The upright preset with part anchored's anchor (dev's best strength under the preset): part test_anchored.
ANCHORED_UPRIGHT_PRESET = replace(
    UPRIGHT_PRESET,
    name=f"real-capture upright, mode+L1, anchor {EXACT_ANCHOR_DECAY:g}",
    anchor_decay=EXACT_ANCHOR_DECAY,
)


# The supervised bound at the same rate and budget: the labels with L1.
BOUND = tuple(
    replace(adapt_recipe(f"{regime}, supervised", rooms, views, epochs=10), method="supervised")
    for regime, rooms, views in REGIMES
)
