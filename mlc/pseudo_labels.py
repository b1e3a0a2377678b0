"""Multi-view pseudo-labels: the consensus of a room's frames on each frame's boundaries.

Every frame's boundaries are lifted to 3D with its pose and camera height and re-projected into
every frame of the room, its own included (architecture section 3). Each re-projected point is one
*vote* in its nearest column of the target frame. Per target column the pseudo-label is the
median of the votes (or their mean, or the mode of their histogram at the image's row
resolution, H = W / 2, as the official implementation does), ``std`` is their population
standard deviation and ``support`` their count. A column with no vote keeps the frame's own
estimate, with ``std = NaN`` and ``support = 0``.

With ``distance_power`` k > 0 each vote weighs ``d^-k``, ``d`` the horizontal distance of the
voting point from the camera that saw it: a boundary's angular error grows into a depth error
about ``d^2 / cam_h`` times larger, so near views are the better witnesses, and the floor seen
far away through a doorway counts little. The median and mode become the weighted median (ties
of the cumulative weight at half average the two values, as the plain median does) and the
heaviest row, the mean and ``std`` the weighted ones; the weights' scale cancels, so poses known
up to scale give the same labels. k = 0 is the paper's vote, every vote alike.

Points that cannot be lifted (a floor boundary at or above the horizon, a ceiling boundary at
or below it, NaN values) cast no vote: a frame whose boundaries are all NaN still receives
pseudo-labels from the others but contributes nothing.

A room costs ``2 N^2 W`` votes. They are counted in a compiled kernel (numba) that handles one
target frame at a time, in parallel over targets: votes are bucketed by column with a counting
sort and each column's few votes sorted on their own, so memory stays ``O(N W)`` per thread
(a room of 400 frames at W = 1024 needs tens of MB) and no global sort is ever done.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numba
import numpy as np

from mlc.geometry import centred_world_to_camera, check_boundaries, check_poses, lift_boundaries, points_to_world
from mlc.ray_casting import RayCastingConfig, ray_cast_boundaries
from mlc.threads import start_numba_threads

Aggregate = Literal["median", "mean", "mode", "ray_casting"]
AGGREGATES: tuple[str, ...] = get_args(Aggregate)
# Working memory per vote and target while projecting (camera coordinates, angles, columns).
_BYTES_PER_VOTE = 40
DEFAULT_MEMORY_BUDGET = 32 * 2**20  # small enough to stay in the allocator's reused heap


@dataclass(frozen=True)
class PseudoLabels:
    """Pseudo-labels of a room's frames.

    ``phi``: (N, 2, W) float32 radians; ``std``: (N, 2, W) float32 raw population standard
    deviation of the votes in radians, weighted when they are (NaN where no vote; no floor: the
    loss applies one);
    ``support``: (N, 2, W) int32 number of votes per column.
    """

    phi: np.ndarray
    std: np.ndarray
    support: np.ndarray


def check_votes(aggregate: str, distance_power: float) -> None:
    """Raise ``ValueError`` for an unknown ``aggregate``, a negative or non-finite ``distance_power``, or
    a non-zero one with ray casting (which keeps the closest surface instead of weighing votes)."""
    if aggregate not in AGGREGATES:
        raise ValueError(f"aggregate must be one of {AGGREGATES}, got {aggregate!r}")
    if not (np.isfinite(distance_power) and distance_power >= 0):
        raise ValueError(f"distance_power must be finite and at least 0, got {distance_power}")
    if aggregate == "ray_casting" and distance_power:
        raise ValueError("distance_power weighs the votes of median, mean and mode; ray casting does not vote")


def multiview_pseudo_labels(
    phi_coords: np.ndarray,
    poses: np.ndarray,
    cam_h: np.ndarray,
    aggregate: Aggregate = "median",
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET,
    ray_casting: RayCastingConfig = RayCastingConfig(),
    distance_power: float = 0.0,
) -> PseudoLabels:
    """Pseudo-labels for every frame of one room.

    ``phi_coords``: (N, 2, W) boundaries in radians (ceiling row 0, floor row 1), NaN allowed;
    ``poses``: (N, 4, 4) camera-to-world; ``cam_h``: (N,) camera heights in pose units.
    ``aggregate="ray_casting"``: the closest-surface consensus of :mod:`mlc.ray_casting`
    (with ``ray_casting``) instead of a per-column statistic of the votes.
    ``distance_power``: each vote weighs ``d^-distance_power`` (module docstring); 0, every
    vote alike. Raises ``ValueError`` for fewer than 2 frames, mismatched shapes, non-rigid
    poses, non-positive camera heights, or a negative or non-finite ``distance_power``
    (or a non-zero one with ray casting, which keeps the closest surface instead of weighing).
    """
    check_votes(aggregate, distance_power)
    if aggregate == "ray_casting":
        start = (
            phi_coords
            if ray_casting.start == "predictions"
            else multiview_pseudo_labels(phi_coords, poses, cam_h, "median", memory_budget_bytes).phi
        )
        return PseudoLabels(*ray_cast_boundaries(start, poses, cam_h, ray_casting, spread_from=phi_coords))
    phi_coords, cam_h = check_boundaries(phi_coords, cam_h)
    n_frames, _, width = phi_coords.shape
    if n_frames < 2:
        raise ValueError(f"multi-view pseudo-labels need at least 2 frames of a room, got {n_frames}")
    poses = check_poses(poses, n_frames)
    start_numba_threads()

    points = lift_boundaries(phi_coords, cam_h)  # (N, 2, W, 3), each frame's camera frame
    world = points_to_world(points, poses)
    weights = _vote_weights(points, cam_h, distance_power)  # (N, 2, W); empty when every vote is alike
    # Votes are projected in float32 (SIMD trigonometry, about 1e-7 rad) relative to the
    # cameras' centroid, so that large world coordinates cost no precision.
    centre, rotations, translations = centred_world_to_camera(poses)
    code = AGGREGATES.index(aggregate)

    phi_out = phi_coords.astype(np.float32)
    std_out = np.full(phi_coords.shape, np.nan, dtype=np.float32)
    support_out = np.zeros(phi_coords.shape, dtype=np.int32)
    for boundary in range(2):
        sources = world[:, boundary].reshape(-1, 3)
        liftable = np.isfinite(sources).all(axis=1)
        sources = sources[liftable] - centre
        sources_t = np.ascontiguousarray(sources.T, dtype=np.float32)  # (3, P)
        source_weights = weights[:, boundary].reshape(-1)[liftable] if weights.size else weights.reshape(0)
        chunk = max(1, memory_budget_bytes // (max(len(sources), 1) * _BYTES_PER_VOTE))
        for start in range(0, n_frames, chunk):
            targets = slice(start, min(start + chunk, n_frames))
            column_coords, phi = _project_votes(rotations[targets], translations[targets], sources_t, width)
            value, std, support = _aggregate_columns(column_coords, phi, source_weights, width, code)
            voted = support > 0
            phi_out[targets, boundary] = np.where(voted, value, phi_out[targets, boundary])
            std_out[targets, boundary] = np.where(voted, std, np.nan)
            support_out[targets, boundary] = support
    return PseudoLabels(phi=phi_out, std=std_out, support=support_out)


def _vote_weights(points: np.ndarray, cam_h: np.ndarray, distance_power: float) -> np.ndarray:
    """Each lifted boundary point's vote weight ``d^-distance_power`` (float64, (N, 2, W); NaN where it
    could not be lifted), ``d`` its horizontal distance from its own camera (camera frame, y down: x
    and z are horizontal); an empty array for power 0."""
    if distance_power == 0:
        return np.empty((0, 2, 0))
    # At least cam_h / 1000: a point straight below the camera must not weigh infinitely.
    distance = np.maximum(np.hypot(points[..., 0], points[..., 2]), 1e-3 * cam_h[:, None, None])
    return distance**-distance_power


def _project_votes(
    rotations: np.ndarray, translations: np.ndarray, sources_t: np.ndarray, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """Column coordinate and latitude (both float32, (T, P)) of every source point in every target.

    ``rotations``: (T, 3, 3) and ``translations``: (T, 3) world-to-camera about the centroid;
    ``sources_t``: (3, P) centred world points. The column coordinate ``u`` lies in
    ``[0, width]``: its integer part is the nearest column (``width`` wraps to 0).
    """
    cam = np.matmul(rotations, sources_t)
    cam += translations[:, :, None]
    x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
    u = np.arctan2(x, z)
    u *= np.float32(width / (2 * np.pi))
    u += np.float32(width / 2)
    np.multiply(x, x, out=x)
    np.multiply(z, z, out=z)
    x += z
    np.sqrt(x, out=x)
    return u, np.arctan2(y, x)


@numba.njit(parallel=True, cache=True)
def _aggregate_columns(
    column_coords: np.ndarray, phi: np.ndarray, weights: np.ndarray, width: int, aggregate_code: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Per target and column: aggregated latitude, population std and count of the votes.

    ``column_coords``, ``phi``: (T, P) votes (see ``_project_votes``); ``weights``: (P,) each
    source point's vote weight, or empty for every vote alike; ``aggregate_code``: index into
    ``AGGREGATES``. Columns without a vote have count 0 and value and std 0.
    """
    n_targets, n_votes = column_coords.shape
    weighted = weights.size > 0
    height = width // 2
    value = np.zeros((n_targets, width))
    std = np.zeros((n_targets, width))
    support = np.zeros((n_targets, width), dtype=np.int32)
    for target in numba.prange(n_targets):
        cols = np.empty(n_votes, dtype=np.int32)
        starts = np.zeros(width + 1, dtype=np.int64)
        for p in range(n_votes):
            col = int(column_coords[target, p])
            col = col - width if col >= width else col  # theta = pi is column 0
            cols[p] = col
            starts[col + 1] += 1
        for c in range(width):
            starts[c + 1] += starts[c]
        # Counting sort by column: each column's votes (and weights) become one contiguous segment.
        fill = starts[:width].copy()
        bucketed = np.empty(n_votes)
        bucketed_weights = np.empty(n_votes if weighted else 0)
        for p in range(n_votes):
            c = cols[p]
            bucketed[fill[c]] = phi[target, p]
            if weighted:
                bucketed_weights[fill[c]] = weights[p]
            fill[c] += 1
        for c in range(width):
            lo, hi = starts[c], starts[c + 1]
            support[target, c] = hi - lo
            if hi == lo:
                continue
            if weighted:
                value[target, c], std[target, c] = _weighted_statistics(
                    bucketed[lo:hi], bucketed_weights[lo:hi], height, aggregate_code
                )
            else:
                value[target, c], std[target, c] = _statistics(bucketed[lo:hi], height, aggregate_code)
    return value, std, support


@numba.njit(cache=True)
def _statistics(segment: np.ndarray, height: int, aggregate_code: int) -> tuple[float, float]:  # pragma: no cover
    """The aggregate and population std of one column's votes, every vote alike (reorders ``segment``)."""
    count = len(segment)
    total = 0.0
    for k in range(count):
        total += segment[k]
    mean = total / count
    squares = 0.0
    for k in range(count):
        squares += (segment[k] - mean) ** 2
    std = np.sqrt(squares / count)
    if aggregate_code == 1:
        return mean, std
    if aggregate_code == 0:
        return _median_in_place(segment), std
    segment.sort()
    return _heaviest_row(segment, np.empty(0), height), std


@numba.njit(cache=True)
def _weighted_statistics(
    segment: np.ndarray, weights: np.ndarray, height: int, aggregate_code: int
) -> tuple[float, float]:  # pragma: no cover - compiled
    """The weighted aggregate and std of one column's votes (weighted median: the first value whose
    cumulative weight reaches half the total, averaged with the next where it equals half)."""
    order = np.argsort(segment)
    values, w = segment[order], weights[order]
    total = np.sum(w)
    mean = np.sum(w * values) / total
    std = np.sqrt(np.sum(w * (values - mean) ** 2) / total)
    if aggregate_code == 1:
        return mean, std
    if aggregate_code != 0:
        return _heaviest_row(values, w, height), std
    half, cumulative = 0.5 * total, 0.0
    for k in range(len(values)):
        cumulative += w[k]
        if cumulative >= half * (1 - 1e-12):
            tied = abs(cumulative - half) <= 1e-12 * total and k + 1 < len(values)
            return (0.5 * (values[k] + values[k + 1]) if tied else values[k]), std
    return values[-1], std


@numba.njit(cache=True)
def _heaviest_row(values: np.ndarray, weights: np.ndarray, height: int) -> float:  # pragma: no cover - compiled
    """The latitude of the centre of the image row whose votes weigh most (``values`` sorted, so equal rows
    come in runs; ``weights`` empty: every vote weighs 1); ties: the lowest row."""
    best_row, best_weight, run, previous = -1, 0.0, 0.0, -1
    for k in range(len(values)):
        row = min(max(int(np.floor((values[k] / np.pi + 0.5) * height)), 0), height - 1)
        weight = weights[k] if weights.size else 1.0
        run = run + weight if row == previous else weight
        previous = row
        if run > best_weight:
            best_weight, best_row = run, row
    return ((best_row + 0.5) / height - 0.5) * np.pi


@numba.njit(cache=True)
def _median_in_place(values: np.ndarray) -> float:  # pragma: no cover - compiled
    """Median of a non-empty 1-D array by quickselect (reorders ``values``; average of the middle two)."""
    n = len(values)
    upper = _select_in_place(values, n // 2)
    if n % 2:
        return upper
    # After selecting the n // 2-th value, the values before it are the smaller half.
    lower = values[0]
    for k in range(1, n // 2):
        lower = max(lower, values[k])
    return 0.5 * (lower + upper)


@numba.njit(cache=True)
def _select_in_place(values: np.ndarray, k: int) -> float:  # pragma: no cover - compiled
    """The k-th smallest value (0-based); afterwards values[:k] <= values[k] <= values[k + 1:]."""
    lo, hi = 0, len(values) - 1
    while lo < hi:
        # Median-of-three pivot keeps sorted and reversed runs (common in votes) linear.
        mid = (lo + hi) // 2
        a, b, c = values[lo], values[mid], values[hi]
        pivot = max(min(a, b), min(max(a, b), c))
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return values[k]
