"""Every named part of :mod:`benchmarks.selection` as (captures, seeds), in the order the experiments were run: the
history of what was measured, each with the question it asked."""

from __future__ import annotations

from dataclasses import replace

from benchmarks.protocol import benchmark_seeds
from benchmarks.selection_captures import (
    ANCHOR_DECAYS,
    ANCHORED_UPRIGHT_PRESET,
    BOUND,
    CAPTURED,
    DEFAULT_ADAPT,
    DEV,
    EXACT_ANCHOR_DECAY,
    HELD_BACK_CAPTURES,
    MEAN_TEACHER,
    MEAN_TEACHER_RATES,
    METHODS,
    OTHER_RECIPES,
    PAPER_RECIPE,
    REGIMES,
    UPRIGHT_PRESET,
    Capture,
    adapt_recipe,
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
    # Issue 42, item 3: why the pick is far from the best checkpoint held out under the preset was found on dev (parts
    # real_capture and conditions_adapt: the checkpoint best on the adapted rooms themselves, picked with their labels,
    # is as far; BENCHMARKS.md "Why the pick misses"), and the anchor was the one change that brought the pick near it
    # there (part anchored, strength 30): the same on the test seeds, beside the upright preset free.
    "test_anchored": ((UPRIGHT_PRESET, ANCHORED_UPRIGHT_PRESET), benchmark_seeds("test", 5)),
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


def expected_runs(part: str) -> int:
    captures, seeds = PARTS[part]
    return len(seeds) * sum(len(c.learning_rates) for c in captures)
