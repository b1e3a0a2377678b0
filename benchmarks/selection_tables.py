"""The tables of :mod:`benchmarks.selection`'s parts from their runs: the selection candidates, the gains of a pick,
intervals over seeds and rooms, recipes, budgets, rounds and methods side by side."""

from __future__ import annotations

import numpy as np

from benchmarks.common import points, spearman
from benchmarks.protocol import Interval, paired_interval, seed_interval
from benchmarks.selection_captures import CANDIDATES, METHODS
from mlc.pseudo_labels import AGGREGATES
from mlc.selection import lowest_score


def labels_name(aggregate: str, distance_power: float) -> str:
    """The pseudo-labels' name in a stored run's ``pseudo_label_quality``: the aggregate, and ``d^-k`` where the votes
    are weighted."""
    return f"{aggregate} d^-{distance_power:g}" if distance_power else aggregate


def trained_labels(run: dict) -> str:
    """The name in a stored run's ``pseudo_label_quality`` of the pseudo-labels it trained on."""
    return labels_name(run.get("aggregate", "median"), run.get("distance_power", 0.0))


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


def over_seeds(values: list[float]) -> str:
    """Points per seed as their mean with its 95% t interval over the seeds (the seed as the unit)."""
    return signed(seed_interval(values))


def seed_checkpoints(runs: list[dict], capture: str) -> dict[int, list[dict]]:
    """Per seed of ``capture``, in order, every checkpoint of its runs (each learning rate's and round's epochs, the
    first run's epoch 0 first): what a pick over the seed's epochs and learning rates chooses from."""
    seeds = sorted({r["seed"] for r in runs if r["capture"] == capture})
    return {
        seed: [row for r in runs if r["capture"] == capture and r["seed"] == seed for row in r["epochs"]]
        for seed in seeds
    }


def paired_rooms(runs: list[dict], capture: str, candidate: str) -> dict[str, dict[int, tuple[list, list]]]:
    """Per seed of ``capture``, room by room: ``held_out`` and ``adapted`` (the pick of ``candidate`` over the seed's
    epochs and learning rates, and the pre-trained model), ``below`` (the oracle checkpoint and the pick) and ``blind``
    (the pick and the mean over the fine-tuned checkpoints: what a choice without any score gets on average; the
    oracle is the maximum of a series that swings by points between epochs)."""
    pairs: dict[str, dict[int, tuple[list, list]]] = {"held_out": {}, "adapted": {}, "below": {}, "blind": {}}
    for seed, checkpoints in seed_checkpoints(runs, capture).items():
        chosen = pick(checkpoints, candidate)
        oracle = max(checkpoints, key=lambda row: row["held_out_iou_2d"])
        first = checkpoints[0]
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
    interval (:mod:`benchmarks.protocol`); and the gains with their t intervals over the seeds, the seed as the unit
    (with three to five seeds the bootstrap over seeds and rooms is the narrower)."""
    lines = [
        (
            f"| capture | seeds | held-out gain of the `{candidate}` pick, points [95% interval] | per seed |"
            " adapted-room gain [95% interval] | per seed | pick below the oracle [95% interval] | held-out: pick"
            " minus the fine-tuned checkpoints' mean [95% interval] | per seed | standard error of one seed's"
            " held-out gain | held-out gain, 95% t interval over seeds | adapted-room gain, over seeds |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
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
            f" {100 * np.median(errors):.1f} (median) | {over_seeds(seed_means(pairs['held_out']))} |"
            f" {over_seeds(seed_means(pairs['adapted']))} |"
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


def ceiling_table(runs: list[dict], candidate: str) -> list[str]:
    """Per capture: how far the pick by ``candidate`` falls below the best checkpoint held out, and how far the
    checkpoint best on the adapted rooms themselves falls (chosen with their labels: the most any score computed on the
    adapted rooms can aim for), per seed and in the median seed, beside the rank correlation of adapted-room and
    held-out 2D IoU over the fine-tuned checkpoints. Where that correlation is near zero or below, the next building's
    best checkpoint is not one the adapted rooms can point to."""
    lines = [
        (
            f"| capture | seeds | `{candidate}` pick below the best checkpoint held out, points per seed (median) |"
            " best checkpoint on the adapted rooms below it, per seed (median) | Spearman of adapted-room with"
            " held-out 2D IoU over the fine-tuned checkpoints, per seed |"
        ),
        "|---|---|---|---|---|",
    ]
    for capture in dict.fromkeys(r["capture"] for r in runs):
        by_seed = seed_checkpoints(runs, capture)
        below_pick, below_adapted, ranks = [], [], []
        for checkpoints in by_seed.values():
            best = max(row["held_out_iou_2d"] for row in checkpoints)
            below_pick.append(best - pick(checkpoints, candidate)["held_out_iou_2d"])
            below_adapted.append(best - max(checkpoints, key=lambda row: row["adapted_iou_2d"])["held_out_iou_2d"])
            tuned = [row for row in checkpoints if row["epoch"] > 0]
            ranks.append(spearman([row["adapted_iou_2d"] for row in tuned], [row["held_out_iou_2d"] for row in tuned]))

        def gaps(values: list[float]) -> str:
            return f"{' / '.join(percent(v) for v in values)} ({percent(float(np.median(values)))})"

        lines.append(
            f"| {capture} | {', '.join(map(str, by_seed))} | {gaps(below_pick)} | {gaps(below_adapted)} |"
            f" {' / '.join(f'{r:+.2f}' for r in ranks)} |"
        )
    return lines
