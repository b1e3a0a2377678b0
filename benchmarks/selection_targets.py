"""The issues' targets against a part's runs (:mod:`benchmarks.selection`): each target, what was measured, per seed,
and met or missed."""

from __future__ import annotations

import numpy as np

from benchmarks.common import points, verdict
from benchmarks.protocol import seed_interval
from benchmarks.selection_tables import over_seeds, paired_rooms, pooled, seed_means, signed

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
