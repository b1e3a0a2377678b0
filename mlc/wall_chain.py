"""A room as a closed chain of walls, and its simplification against the evidence (architecture section 10).

:func:`mlc.walls.fit_walls` fits one wall per straight run of a room's outline; noise leaves more walls
than the room has. :func:`simplest_walls` drops walls one step at a time, the cheapest first, while
each dropped wall costs less than a penalty in the area where the room and its evidence disagree.
A step changes a few neighbouring corners only, so its cost is a line integral over the edges it
changes (:class:`mlc.evidence_raster.EvidenceRaster`), and a step whose walls did not change since it
was last priced keeps its price: a room of 50 walls costs a few hundred prices, not tens of thousands.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import shapely

from mlc.evidence_raster import EvidenceRaster

# Removing a wall between two walls closer than this to parallel makes them one wall, not a far corner.
PARALLEL_DEGREES = 20.0
# Consecutive walls turn by at least this much (their corner is where they cross).
MIN_TURN_DEGREES = 2.0


@dataclass(frozen=True)
class Walls:
    """A closed chain of walls as lines: ``normals`` ``(K, 2)`` (unit, to the left of each wall's direction, into a
    counter-clockwise room), ``offsets`` ``(K,)`` (``point @ normal`` on the wall) and ``ids`` ``(K,)`` (which
    wall is which across simplifications); wall ``i`` runs from corner ``i``, where it meets wall ``i - 1``, to
    corner ``i + 1``."""

    normals: np.ndarray
    offsets: np.ndarray
    ids: tuple[int, ...]

    @classmethod
    def of(cls, normals: np.ndarray, offsets: np.ndarray) -> Walls:
        return cls(
            np.asarray(normals, dtype=np.float64), np.asarray(offsets, dtype=np.float64), tuple(range(len(offsets)))
        )

    @property
    def directions(self) -> np.ndarray:
        return np.stack([self.normals[:, 1], -self.normals[:, 0]], axis=1)

    def corners(self) -> np.ndarray | None:
        """Corner ``i`` ``(K, 2)`` of each wall, or None where two consecutive walls turn by less than
        ``MIN_TURN_DEGREES``."""
        before = np.roll(self.normals, 1, axis=0)
        if np.any(np.abs(np.sum(before * self.normals, axis=1)) > math.cos(math.radians(MIN_TURN_DEGREES))):
            return None
        matrices = np.stack([before, self.normals], axis=1)  # (K, 2, 2)
        rights = np.stack([np.roll(self.offsets, 1), self.offsets], axis=1)
        return np.linalg.solve(matrices, rights[..., None])[..., 0]

    def replaced(self, first: int, count: int, wall: tuple[np.ndarray, float, int] | None) -> Walls:
        """These walls with ``count`` walls from ``first`` on (round the chain) taken out and ``wall`` (normal,
        offset, id) put in their place."""
        size = len(self.offsets)
        order = [(first + count + k) % size for k in range(size - count)]  # the kept walls, from the one after
        normals, offsets, ids = list(self.normals[order]), list(self.offsets[order]), [self.ids[k] for k in order]
        if wall is not None:
            normals.append(wall[0])
            offsets.append(wall[1])
            ids.append(wall[2])
        return Walls(np.array(normals), np.array(offsets), tuple(ids))


def wall_polygon(walls: Walls) -> shapely.Polygon | None:
    """The room the walls enclose, or None when they do not make a simple polygon with every wall running
    forwards (a wall that runs backwards between its corners is a spur)."""
    corners = walls.corners() if len(walls.offsets) >= 3 else None
    if corners is None or not np.isfinite(corners).all():
        return None
    forwards = np.all(np.sum((np.roll(corners, -1, axis=0) - corners) * walls.directions, axis=1) > 0)
    polygon = shapely.Polygon(corners)
    return polygon if forwards and polygon.is_valid and polygon.area > 0 else None


@dataclass(frozen=True)
class Step:
    """One simplification: ``count`` walls from ``first`` on taken out, and ``wall`` (a normal and an offset) put in
    their place or none; it drops ``count - 1`` walls with a replacement, ``count`` without."""

    first: int
    count: int
    wall: tuple[np.ndarray, float] | None

    @property
    def dropped(self) -> int:
        return self.count - (self.wall is not None)


def steps(walls: Walls, corners: np.ndarray) -> Iterator[tuple[tuple, Step]]:
    """Every simplification of ``walls`` (with their ``corners``), each with the key of what its price depends on
    (the walls it touches and their neighbours): a wall, or two (a spike), taken out where the walls either side
    meet at an angle; a wall and its two nearly parallel neighbours (a bump or a small step) made one wall along
    the first, through the first's middle, the last's, or the length-weighted mean of the three's middles."""
    size, directions = len(walls.offsets), walls.directions
    parallel = math.cos(math.radians(PARALLEL_DEGREES))
    ends = np.roll(corners, -1, axis=0)
    middles, lengths = (corners + ends) / 2, np.linalg.norm(ends - corners, axis=1)

    def key(first: int, count: int, *variant: object) -> tuple:
        return (*(walls.ids[(first + k) % size] for k in range(-2, count + 2)), *variant)

    for i in range(size):
        before, after = (i - 1) % size, (i + 1) % size
        if abs(float(directions[before] @ directions[after])) < parallel:
            yield key(i, 1), Step(i, 1, None)
        if size > 4 and abs(float(directions[before] @ directions[(i + 2) % size])) < parallel:
            yield key(i, 2), Step(i, 2, None)
        if size > 4 and float(directions[before] @ directions[after]) > parallel:
            three = [before, i, after]
            offsets = middles[three] @ walls.normals[before]
            mean = float(np.average(offsets, weights=lengths[three] + 1e-12))
            for variant, offset in enumerate((offsets[0], offsets[2], mean)):
                yield key(before, 3, variant), Step(before, 3, (walls.normals[before], float(offset)))


def step_paths(walls: Walls, corners: np.ndarray, step: Step) -> tuple[np.ndarray, np.ndarray] | None:
    """The corners that ``step`` changes, as two paths between the same unchanged corners: after the step and
    before it; None when a wall it touches would run backwards or two walls would be nearly parallel."""
    size = len(walls.offsets)
    left, right = (step.first - 1) % size, (step.first + step.count) % size
    lines = [(walls.normals[left], walls.offsets[left])]
    if step.wall is not None:
        lines.append(step.wall)
    lines.append((walls.normals[right], walls.offsets[right]))
    new = []
    for (first_normal, first_offset), (second_normal, second_offset) in itertools.pairwise(lines):
        determinant = first_normal[0] * second_normal[1] - first_normal[1] * second_normal[0]
        if abs(determinant) < math.sin(math.radians(MIN_TURN_DEGREES)):
            return None
        new.append(
            [
                (first_offset * second_normal[1] - second_offset * first_normal[1]) / determinant,
                (second_offset * first_normal[0] - first_offset * second_normal[0]) / determinant,
            ]
        )
    start, end = corners[left], corners[(right + 1) % size]
    after = np.vstack([start, new, end])
    runs = np.diff(after, axis=0)
    directions = np.array([[normal[1], -normal[0]] for normal, _ in lines])
    if np.any(np.sum(runs * directions, axis=1) <= 0):
        return None
    before = np.vstack([start, corners[[(step.first + k) % size for k in range(step.count + 1)]], end])
    return after, before


def simplest_walls(walls: Walls, evidence: EvidenceRaster, penalty: float) -> Walls:
    """``walls`` simplified while each step costs less than ``penalty`` (an area) per dropped wall in the area
    where the room and its ``evidence`` disagree; the cheapest step that leaves a simple room first.

    A chain that is not yet a simple room (noisy runs snapped to their families can cross) may pay up
    to twice the penalty for a step that makes it one, or else takes the cheapest such step anyway."""
    prices: dict[tuple, float] = {}
    new_ids = itertools.count(max(walls.ids) + 1)
    tangled = wall_polygon(walls) is None
    while len(walls.offsets) > 3 and (corners := walls.corners()) is not None:
        options = list(steps(walls, corners))
        unpriced = {key: step for key, step in options if key not in prices}
        paths = {key: step_paths(walls, corners, step) for key, step in unpriced.items()}
        drawn = [key for key, pair in paths.items() if pair is not None]
        integrals = (
            evidence.path_integrals([path for key in drawn for path in paths[key]]).reshape(-1, 2)
            if drawn
            else np.zeros((0, 2))
        )
        prices |= {key: math.inf for key, pair in paths.items() if pair is None}
        for key, (after, before) in zip(drawn, integrals):
            change = (after - before) / unpriced[key].dropped
            prices[key] = change if np.isfinite(change) else math.inf  # off the grid
        priced = [(prices[key], step) for key, step in options]
        priced.sort(key=lambda pair: pair[0])
        affordable = [step for price, step in priced if price < (2 * penalty if tangled else penalty)]
        candidates = (
            walls.replaced(step.first, step.count, None if step.wall is None else (*step.wall, next(new_ids)))
            for step in affordable
        )
        chosen = next((candidate for candidate in candidates if wall_polygon(candidate) is not None), None)
        if chosen is None and tangled and affordable:
            step = affordable[0]
            chosen = walls.replaced(step.first, step.count, None if step.wall is None else (*step.wall, next(new_ids)))
        if chosen is None:
            break
        walls, tangled = chosen, tangled and wall_polygon(chosen) is None
    return walls
