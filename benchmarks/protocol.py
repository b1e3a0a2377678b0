"""The evaluation protocol of the quality benchmarks (issue 25): every choice is made on ``dev``
seeds, every reported number comes from ``test`` seeds, never the reverse.

A benchmark seed ``s`` names one building: the rooms adapted (``data_seed("adapted", s)``), the
labelled source rooms of Setting 1 (``"source"``) and the held-out rooms of the next building
(``"held_out"``); the fine-tune's own seed is ``s``. Intervals are 95% bootstrap intervals over
seeds and, within each drawn seed, over its rooms; methods are compared by paired differences
(the same seed and room under both)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

Split = Literal["dev", "test"]
SEEDS: dict[str, tuple[int, ...]] = {"dev": tuple(range(0, 10)), "test": tuple(range(10, 20))}
ROLE_OFFSETS = {"adapted": 1000, "source": 2000, "held_out": 3000}  # data seeds of a benchmark seed's rooms


def benchmark_seeds(split: Split, count: int) -> tuple[int, ...]:
    """The first ``count`` benchmark seeds of ``split``."""
    if split not in SEEDS:
        raise ValueError(f"split must be one of {', '.join(SEEDS)}, got {split!r}")
    if not 1 <= count <= len(SEEDS[split]):
        raise ValueError(f"{split} has {len(SEEDS[split])} seeds, asked for {count}")
    return SEEDS[split][:count]


def data_seed(role: str, seed: int) -> int:
    """The ``mlc synth`` seed of benchmark seed ``seed``'s rooms in ``role`` (adapted, source, held_out)."""
    if role not in ROLE_OFFSETS:
        raise ValueError(f"role must be one of {', '.join(ROLE_OFFSETS)}, got {role!r}")
    if not 0 <= seed < 1000:
        raise ValueError(f"benchmark seeds are 0-999, got {seed}")
    return ROLE_OFFSETS[role] + seed


@dataclass(frozen=True)
class Interval:
    """A mean and its 95% interval: over rooms pooled over seeds, bootstrapped (:func:`mean_interval`), or over
    seeds (:func:`seed_interval`)."""

    mean: float
    low: float
    high: float


def mean_interval(per_seed: Sequence[Sequence[float]], draws: int = 4000, level: float = 0.95) -> Interval:
    """The mean of every room of every seed, with a bootstrap interval that resamples the seeds,
    then the rooms of each drawn seed (rooms of one building are not independent of each other's
    model, so the seeds are resampled too). With one seed, only its rooms are resampled."""
    groups = [np.asarray(rooms, dtype=np.float64) for rooms in per_seed]
    if not groups or any(len(rooms) == 0 for rooms in groups):
        raise ValueError("every seed needs at least one room")
    rng = np.random.default_rng(0)  # a fixed stream: the same rows give the same interval
    means = np.empty(draws)
    for draw in range(draws):
        chosen = rng.integers(len(groups), size=len(groups)) if len(groups) > 1 else [0]
        means[draw] = np.mean(
            np.concatenate([groups[k][rng.integers(len(groups[k]), size=len(groups[k]))] for k in chosen])
        )
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return Interval(float(np.mean(np.concatenate(groups))), float(low), float(high))


def paired_interval(ours: Sequence[Sequence[float]], theirs: Sequence[Sequence[float]], draws: int = 4000) -> Interval:
    """``ours - theirs`` room by room (the same seeds and rooms, in the same order), with its interval."""
    if [len(rooms) for rooms in ours] != [len(rooms) for rooms in theirs]:
        raise ValueError("a paired difference needs the same rooms of the same seeds on both sides")
    return mean_interval([np.subtract(a, b) for a, b in zip(ours, theirs)], draws)


# The 97.5% quantile of Student's t by degrees of freedom: the 95% interval over a few seeds.
T_975 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26}


def seed_interval(per_seed: Sequence[float]) -> Interval:
    """The mean of one value per seed with its 95% t interval: with five seeds or fewer the seed is the unit (rooms of
    one seed share its model and its building). One seed: no interval (its ends are the mean)."""
    values = np.asarray(per_seed, dtype=np.float64)
    if len(values) == 0:
        raise ValueError("an interval over seeds needs at least one seed")
    half = T_975[len(values) - 1] * values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0.0
    return Interval(float(values.mean()), float(values.mean() - half), float(values.mean() + half))
