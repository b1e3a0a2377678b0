"""A part of :mod:`benchmarks.selection` as its section of docs/experiments/selection-parts.md."""

from __future__ import annotations

from benchmarks.capture_conditions import REFERENCE
from benchmarks.selection_captures import (
    ANCHORED_UPRIGHT_PRESET,
    CAPTURED,
    EPOCH_BUDGET,
    HEIGHT,
    HELD_OUT_VIEWS,
    METHODS,
    UPRIGHT_PRESET,
    Capture,
)
from benchmarks.selection_parts import PARTS, expected_runs
from benchmarks.selection_tables import (
    budget_table,
    candidate_summary,
    candidate_table,
    ceiling_table,
    gain_table,
    interval_table,
    methods_table,
    recipe_table,
    rounds_gain_table,
    rounds_table,
    variant_table,
    within_epochs,
)
from benchmarks.selection_targets import bound_table, capture_targets_table, targets_table, upright_targets_table
from mlc.selection import DEFAULT_SELECTION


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


def render(part: str, runs: list[dict], seconds: float | None) -> str:
    """The part's section of docs/experiments/selection-parts.md; ``seconds`` is how long this invocation took, None
    where its tables are rendered again from stored runs."""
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
                f" {invocation}). Runs recorded at commits {', '.join(sorted({r['commit'] for r in runs}))}."
                f" Command: `.venv/bin/python -m benchmarks.selection --part {part} --write`."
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
                    "Issue 42's targets with the anchor (on the test seeds):",
                    "",
                    *upright_targets_table(runs, DEFAULT_SELECTION, ANCHORED_UPRIGHT_PRESET.name, UPRIGHT_PRESET.name),
                ]
                if part == "test_anchored"
                else []
            ),
            *(
                [
                    "",
                    (
                        "Where the pick falls against what the adapted rooms can show (the checkpoint best on them,"
                        " chosen with their labels):"
                    ),
                    "",
                    *ceiling_table(runs, DEFAULT_SELECTION),
                ]
                if part in ("test_real_capture_upright", "test_anchored")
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
