"""The benchmarks' protocol (benchmarks.protocol): dev and test never share a building, and the
intervals behave as intervals."""

import numpy as np
import pytest

from benchmarks.protocol import (
    ROLE_OFFSETS,
    SEEDS,
    benchmark_seeds,
    data_seed,
    mean_interval,
    paired_interval,
    seed_interval,
)


def test_dev_and_test_share_no_seed_and_no_rooms():
    assert not set(SEEDS["dev"]) & set(SEEDS["test"])
    rooms = {split: {data_seed(role, s) for role in ROLE_OFFSETS for s in SEEDS[split]} for split in SEEDS}
    assert not rooms["dev"] & rooms["test"]
    # Within a split no two roles draw the same rooms either.
    for split in SEEDS:
        assert len(rooms[split]) == len(ROLE_OFFSETS) * len(SEEDS[split])
    assert benchmark_seeds("test", 5) == (10, 11, 12, 13, 14)
    with pytest.raises(ValueError, match="has 10 seeds"):
        benchmark_seeds("dev", 11)
    with pytest.raises(ValueError, match="0-999"):
        data_seed("held_out", 1000)


def test_the_interval_holds_the_mean_and_narrows_with_more_rooms():
    rng = np.random.default_rng(1)
    few = mean_interval([rng.normal(10, 5, 10) for _ in range(3)])
    many = mean_interval([rng.normal(10, 5, 40) for _ in range(5)])
    assert few.low < few.mean < few.high and many.low < many.mean < many.high
    assert many.high - many.low < few.high - few.low
    assert many.low < 10 < many.high
    # On one seed of many rooms it is close to the normal interval (ddof 1).
    rooms = rng.normal(0, 1, 400)
    one = mean_interval([rooms])
    half = 1.96 * rooms.std(ddof=1) / np.sqrt(len(rooms))
    assert one.high - one.low == pytest.approx(2 * half, rel=0.15)


def test_seeds_that_disagree_widen_the_interval_beyond_their_rooms():
    """Rooms of one building share its model: two buildings 10 points apart are not 200 independent rooms."""
    apart = [np.full(100, 0.0), np.full(100, 10.0)]
    interval = mean_interval(apart)
    assert interval.mean == 5.0 and interval.low <= 0.5 and interval.high >= 9.5


def test_paired_differences_pair_room_with_room():
    ours = [[1.0, 2.0, 3.0], [4.0, 5.0]]
    same = paired_interval(ours, ours)
    assert (same.mean, same.low, same.high) == (0.0, 0.0, 0.0)
    shifted = paired_interval([[v + 2 for v in rooms] for rooms in ours], ours)
    assert (shifted.mean, shifted.low, shifted.high) == pytest.approx((2.0, 2.0, 2.0))
    with pytest.raises(ValueError, match="same rooms"):
        paired_interval(ours, [[1.0, 2.0], [4.0, 5.0]])


def test_the_interval_over_seeds_is_students_t_with_the_seed_as_the_unit():
    five = seed_interval([1.0, 2.0, 3.0, 4.0, 5.0])  # standard error sqrt(2.5 / 5); t at 4 degrees of freedom 2.78
    assert five.mean == 3.0 and (five.low, five.high) == pytest.approx((3.0 - 2.78 * 0.5**0.5, 3.0 + 2.78 * 0.5**0.5))
    assert seed_interval([2.0]) == seed_interval([2.0, 2.0]) and seed_interval([2.0]).low == 2.0  # no spread: no width
    # Two seeds that disagree: far wider than the same values' bootstrap over rooms would say.
    assert seed_interval([0.0, 1.0]).high - seed_interval([0.0, 1.0]).low > 8
