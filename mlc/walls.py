"""Straight walls from an outline: a room's polygon made of walls, not of raster steps or wobbles.

An outline (a fused room's raster region, or one frame's lifted floor boundary) is evidence: many
points along walls, with noise, steps and rounded corners. :func:`fit_walls` turns it into a
polygon of walls (architecture section 10):

1. the outline, resampled evenly, is split into straight runs (Douglas-Peucker);
2. neighbouring runs whose points lie on one line merge, and runs too short to be a wall go to the
   neighbour they fit best;
3. the runs' directions are grouped into families (the room's dominant directions, any angle: a
   sheared room has two that are not orthogonal); a family within a few degrees of orthogonal to a
   heavier one is made exactly orthogonal, and every wall takes its family's direction and the
   median offset of its points; two consecutive nearly parallel walls get a step between them;
4. the chain of walls is simplified while each wall it drops costs little in the area where the
   room and its evidence disagree (:func:`mlc.wall_chain.simplest_walls`); the corners are where
   consecutive walls cross.

A result that is not a simple polygon, or that covers the outline badly, falls back to the outline
simplified to its corners, so that a fit can never make a room worse than its evidence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry.polygon import orient

from mlc.evidence_raster import EvidenceRaster
from mlc.wall_chain import MIN_TURN_DEGREES, PARALLEL_DEGREES, Walls, simplest_walls, wall_polygon


@dataclass(frozen=True)
class WallFit:
    """The tolerances of :func:`fit_walls`, lengths as fractions of the outline's unit (the camera height).

    ``split``: the Douglas-Peucker tolerance that cuts the outline into runs; ``min_wall``: runs
    shorter than this are no wall; ``merge``: neighbouring runs whose points together lie this close
    to one line (root mean square) are one wall; ``family_degrees``: walls closer than this in
    direction share one; ``square_degrees``: families this close to orthogonal are made orthogonal;
    ``penalty`` (an area, in units squared): what one wall more must save in the area where the room
    and its evidence disagree; ``min_iou``: the fit's least IoU with the outline before it falls
    back. Chosen on the dev seeds (docs/experiments/floor-plans.md)."""

    split: float = 0.06
    min_wall: float = 0.12
    merge: float = 0.03
    family_degrees: float = 6.0
    square_degrees: float = 6.0
    penalty: float = 0.2
    min_iou: float = 0.75


WALL_FIT = WallFit()


def fit_walls(outline: np.ndarray, unit: float, fit: WallFit = WALL_FIT) -> np.ndarray:
    """The corners ``(K, 2)`` (counter-clockwise, not closed) of the walls fitted to ``outline`` ``(M, 2)``
    (a ring, closed or not, in any orientation), its lengths in units of ``unit``; empty for an outline
    that is no polygon."""
    ring = np.asarray(outline, dtype=np.float64)
    evidence = largest_part(shapely.Polygon(ring)) if len(ring) >= 3 else None
    if evidence is None:
        return np.zeros((0, 2))
    points = resample_ring(np.asarray(orient(evidence, 1.0).exterior.coords)[:-1], fit.split * unit / 3)
    runs = merged_runs(points, split_ring(points, fit.split * unit), fit, unit)
    if len(runs) >= 3:
        raster = EvidenceRaster.of(evidence, fit.split * unit / 4, unit)
        walls = simplest_walls(initial_walls(points, runs, fit, unit), raster, fit.penalty * unit**2)
        room = wall_polygon(walls)
        if room is not None and overlap(room, evidence) >= fit.min_iou:
            return np.asarray(orient(room, 1.0).exterior.coords)[:-1]
    simple = orient(evidence.simplify(fit.split * unit, preserve_topology=True), 1.0)
    return np.asarray(simple.exterior.coords)[:-1]


def largest_part(polygon: shapely.Polygon) -> shapely.Polygon | None:
    """``polygon`` itself when valid, else the largest polygon of its repair (a self-touching outline); None if it has
    no area."""
    repaired = polygon if polygon.is_valid else polygon.buffer(0)
    parts = [part for part in getattr(repaired, "geoms", [repaired]) if isinstance(part, shapely.Polygon)]
    best = max(parts, key=lambda part: part.area, default=None)
    return None if best is None or best.area <= 0 else shapely.Polygon(best.exterior)


def overlap(first: shapely.Polygon, second: shapely.Polygon) -> float:
    """The IoU of two polygons; 0 when both are empty."""
    union = first.union(second).area
    return first.intersection(second).area / union if union > 0 else 0.0


def resample_ring(ring: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` along the closed ring ``(M, 2)`` (its own vertices kept), so that every stretch of wall
    weighs by its length."""
    closed = np.vstack([ring, ring[:1]])
    pieces = []
    for start, end in zip(closed[:-1], closed[1:]):
        count = max(1, math.ceil(np.linalg.norm(end - start) / step))
        pieces.append(start + (end - start) * (np.arange(count) / count)[:, None])
    return np.vstack(pieces)


def split_ring(points: np.ndarray, tolerance: float) -> list[np.ndarray]:
    """The closed ring ``points`` cut into runs (arrays of indices, in order around the ring) that each
    stay within ``tolerance`` of the chord between their ends (Douglas-Peucker)."""
    count = len(points)
    first = 0
    second = int(np.argmax(np.linalg.norm(points - points[first], axis=1)))
    cuts = sorted(
        {
            first,
            second,
            *douglas_peucker(points, first, second, tolerance),
            *douglas_peucker(points, second, count, tolerance),
        }
    )
    return [np.arange(start, end + 1) % count for start, end in zip(cuts, [*cuts[1:], cuts[0] + count])]


def douglas_peucker(points: np.ndarray, start: int, end: int, tolerance: float) -> list[int]:
    """The indices strictly between ``start`` and ``end`` (``end`` may wrap past the last point) that
    Douglas-Peucker keeps, with an explicit stack (long outlines would exhaust recursion)."""
    kept, stack = [], [(start, end)]
    while stack:
        low, high = stack.pop()
        if high - low < 2:
            continue
        inner = np.arange(low + 1, high)
        a, b = points[low % len(points)], points[high % len(points)]
        chord = b - a
        length = np.linalg.norm(chord)
        offsets = points[inner % len(points)] - a
        distance = (
            np.abs(chord[0] * offsets[:, 1] - chord[1] * offsets[:, 0]) / length
            if length > 0
            else np.linalg.norm(offsets, axis=1)
        )
        worst = int(np.argmax(distance))
        if distance[worst] > tolerance:
            middle = int(inner[worst])
            kept.append(middle % len(points))
            stack += [(low, middle), (middle, high)]
    return kept


def line_direction(points: np.ndarray) -> np.ndarray:
    """The unit direction of the least-squares line of ``points`` ``(M, 2)``, pointing from the first point to the
    last."""
    centred = points - points.mean(axis=0)
    direction = np.linalg.svd(centred, full_matrices=False)[2][0] if len(points) > 1 else np.array([1.0, 0.0])
    return direction if np.dot(points[-1] - points[0], direction) >= 0 else -direction


def line_residual(points: np.ndarray) -> float:
    """The root-mean-square distance of ``points`` ``(M, 2)`` from their least-squares line."""
    if len(points) < 3:
        return 0.0
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(singular[-1] / math.sqrt(len(points)))


def merged_runs(points: np.ndarray, runs: list[np.ndarray], fit: WallFit, unit: float) -> list[np.ndarray]:
    """``runs`` with neighbours merged while their points together still lie on one line (within
    ``merge`` of it, root mean square) and runs shorter than a wall given to the neighbour that fits
    them best; one merge at a time, the best fit first."""
    runs = list(runs)

    def joined_residual(i: int) -> float:  # of run i with the next one
        return line_residual(points[np.concatenate([runs[i], runs[(i + 1) % len(runs)]])])

    residuals = [joined_residual(i) for i in range(len(runs))]
    while len(runs) > 3:
        count = len(runs)
        candidates = [(residuals[i], i) for i in range(count) if residuals[i] < fit.merge * unit]
        for i, run in enumerate(runs):
            if float(np.linalg.norm(points[run[-1]] - points[run[0]])) < fit.min_wall * unit:
                before = (i - 1) % count
                candidates.append((-1.0, before if residuals[before] <= residuals[i] else i))
        if not candidates:
            break
        _, i = min(candidates)
        j = (i + 1) % count
        runs[i] = np.concatenate([runs[i], runs[j][1:]])
        del runs[j], residuals[j]
        i = i if j > i else i - 1  # where the joined run is now (the last run joined the first)
        for k in ((i - 1) % len(runs), i):  # only the pairs with the joined run changed
            residuals[k] = joined_residual(k)
    return runs


def direction_families(directions: np.ndarray, lengths: np.ndarray, fit: WallFit) -> np.ndarray:
    """Each wall's family direction ``(K, 2)``: walls whose directions (up to sign) lie within
    ``family_degrees`` share the length-weighted mean of theirs; a lighter family within ``square_degrees``
    of orthogonal to a heavier one is turned to be exactly orthogonal to it."""
    angles = np.mod(np.arctan2(directions[:, 1], directions[:, 0]), np.pi)
    family = np.full(len(angles), -1)
    means: list[float] = []
    for i in np.argsort(-lengths):
        for k, mean in enumerate(means):
            if line_angle(angles[i], mean) < math.radians(fit.family_degrees):
                family[i] = k
                break
        else:
            family[i] = len(means)
            means.append(float(angles[i]))
        members = family == family[i]
        means[family[i]] = weighted_line_angle(angles[members], lengths[members])
    weights = np.array([lengths[family == k].sum() for k in range(len(means))])
    for k in np.argsort(-weights):
        for heavier in np.argsort(-weights):
            if weights[heavier] <= weights[k] or heavier == k:
                continue
            if abs(line_angle(means[k], means[heavier]) - np.pi / 2) < math.radians(fit.square_degrees):
                means[k] = float(np.mod(means[heavier] + np.pi / 2, np.pi))
                break
    chosen = np.array(means)[family]
    unit = np.stack([np.cos(chosen), np.sin(chosen)], axis=1)
    return np.where((np.sum(unit * directions, axis=1) >= 0)[:, None], unit, -unit)


def line_angle(first: float, second: float) -> float:
    """The angle (0 to pi/2) between two undirected lines given by their angles."""
    difference = abs(first - second) % np.pi
    return min(difference, np.pi - difference)


def weighted_line_angle(angles: np.ndarray, weights: np.ndarray) -> float:
    """The weighted mean (mod pi) of undirected line angles: the mean of the doubled angles, halved."""
    mean = math.atan2(float(np.sum(weights * np.sin(2 * angles))), float(np.sum(weights * np.cos(2 * angles))))
    return float(np.mod(mean / 2, np.pi))


def meet_near(normals: np.ndarray, offsets: np.ndarray, junction: np.ndarray, reach: float) -> bool:
    """Whether two walls' lines (``normals`` ``(2, 2)``, ``offsets`` ``(2,)``) cross within ``reach`` of ``junction``
    and at more than ``MIN_TURN_DEGREES``."""
    if abs(float(np.dot(*normals))) > math.cos(math.radians(MIN_TURN_DEGREES)):
        return False
    return float(np.linalg.norm(np.linalg.solve(normals, offsets) - junction)) <= reach


def initial_walls(points: np.ndarray, runs: list[np.ndarray], fit: WallFit, unit: float) -> Walls:
    """The walls of ``runs``, each on its family's direction at the median offset of its points, with a wall at
    right angles put between two consecutive nearly parallel ones that do not cross near where their runs
    meet (a step, or the tip of a spike), through that point."""
    cores = [run[len(run) // 8 : len(run) - len(run) // 8] for run in runs]  # the ends may round the corners
    directions = np.stack([line_direction(points[core]) for core in cores])
    lengths = np.array([np.linalg.norm(points[run[-1]] - points[run[0]]) for run in runs])
    directions = direction_families(directions, lengths, fit)
    normals = np.stack([-directions[:, 1], directions[:, 0]], axis=1)
    offsets = np.array([np.median(points[core] @ normal) for core, normal in zip(cores, normals)])
    chain_normals, chain_offsets = [], []
    for i, run in enumerate(runs):
        j = (i + 1) % len(runs)
        chain_normals.append(normals[i])
        chain_offsets.append(offsets[i])
        parallel = abs(float(np.dot(normals[i], normals[j]))) > math.cos(math.radians(PARALLEL_DEGREES))
        if parallel and not meet_near(normals[[i, j]], offsets[[i, j]], points[run[-1]], fit.min_wall * unit):
            middle = points[cores[j][len(cores[j]) // 2]]  # the next wall lies on this side of wall i
            side = 1.0 if middle @ normals[i] > offsets[i] else -1.0
            step = -side * directions[i]  # the left normal of a wall running along side * normals[i]
            chain_normals.append(step)
            chain_offsets.append(float(points[run[-1]] @ step))
    return Walls.of(np.array(chain_normals), np.array(chain_offsets))
