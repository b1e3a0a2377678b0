"""The compiled kernels of :mod:`mlc.ray_casting` (numba): each frame's floor points with the
direction of the wall through each, and the members of every camera's column rays, reduced per
ray. Both run in parallel, over frames and over target cameras.
"""

from __future__ import annotations

import numba
import numpy as np

MEDIAN, CLOSEST = 0, 1  # how a ray's member depths are reduced: their median, or the closest surface's
_CORNER_COS = 0.995  # one-sided wall directions further apart than about 6 degrees: a corner
_LONGITUDE_ERROR = 1e-4  # radians: a bound on _longitude's error (1.2e-5) with room for rounding


@numba.njit(parallel=True, cache=True)
def floor_points(
    depth: np.ndarray, cam_h: np.ndarray, targets: tuple[np.ndarray, np.ndarray], rays: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Per frame and column (``(N * W, 3)``, NaN where ``depth`` is not positive): the floor point at
    ``depth`` along the column's ray, about the cameras' centroid (``targets``: world-to-camera
    about it), and the unit direction of the wall through it, from its neighbours in the same frame
    (the panorama wraps around). The direction is NaN where a neighbour is missing or where the two
    one-sided directions differ by more than ``acos(_CORNER_COS)``: a corner, where no one wall passes."""
    rotations, translations = targets
    n_frames, width = depth.shape
    points = np.full((n_frames * width, 3), np.nan)
    directions = np.full((n_frames * width, 3), np.nan)
    for frame in numba.prange(n_frames):
        rotation, translation = rotations[frame], translations[frame]
        for k in range(width):
            d, before, after = depth[frame, k], depth[frame, (k - 1) % width], depth[frame, (k + 1) % width]
            if not d > 0:
                continue
            x, z = d * rays[k, 0], d * rays[k, 1]  # the floor is y = cam_h in the camera (mlc.geometry)
            p = frame * width + k
            for axis in range(3):  # the inverse rotation of (camera point - translation)
                points[p, axis] = (
                    rotation[0, axis] * (x - translation[0])
                    + rotation[1, axis] * (cam_h[frame] - translation[1])
                    + rotation[2, axis] * (z - translation[2])
                )
            if not (before > 0 and after > 0):
                continue
            ahead_x, ahead_z = after * rays[(k + 1) % width, 0] - x, after * rays[(k + 1) % width, 1] - z
            behind_x, behind_z = x - before * rays[(k - 1) % width, 0], z - before * rays[(k - 1) % width, 1]
            ahead, behind = np.hypot(ahead_x, ahead_z), np.hypot(behind_x, behind_z)
            if not (ahead_x * behind_x + ahead_z * behind_z) > _CORNER_COS * ahead * behind:
                continue
            wall_x, wall_z = ahead_x / ahead + behind_x / behind, ahead_z / ahead + behind_z / behind
            norm = np.hypot(wall_x, wall_z)
            for axis in range(3):
                directions[p, axis] = (rotation[0, axis] * wall_x + rotation[2, axis] * wall_z) / norm
    return points, directions


@numba.njit(parallel=True, cache=True)
def ray_members(
    points: np.ndarray,
    directions: np.ndarray,
    targets: tuple[np.ndarray, np.ndarray],
    rays: np.ndarray,
    limits: tuple[float, float, float, float],
    surface: tuple[float, int],
    reduce: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Per target and column ray: reduced member depth (median, or the closest surface), population std and count.

    ``points``: (P, 3) world points about the cameras' centroid, ``directions``: (P, 3) their
    walls' directions; ``targets``: (T, 3, 3) rotations and (T, 3) translations, world-to-camera
    about the centroid; ``rays``: (W, 2) each column's ray direction (x, z). In parallel over
    targets (see :func:`_one_camera`).
    """
    rotations, translations = targets
    n_targets, width = rotations.shape[0], rays.shape[0]
    value = np.zeros((n_targets, width))
    std = np.zeros((n_targets, width))
    count = np.zeros((n_targets, width), dtype=np.int32)
    for target in numba.prange(n_targets):
        seen = _in_camera(points, directions, rotations[target], translations[target], width, limits)
        _one_camera(seen, rays, limits, surface, reduce, value[target], std[target], count[target])
    return value, std, count


@numba.njit(cache=True)
def _in_camera(
    points: np.ndarray,
    directions: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    width: int,
    limits: tuple[float, float, float, float],
) -> np.ndarray:  # pragma: no cover - compiled
    """Every point seen from one camera, ``(P, 6)``: its x and z, its wall's direction (x, z), and the
    first and last (unwrapped) column whose ray can have it as a member: those within
    ``asin(half_width / distance)`` of its longitude; none (first > last) for points no nearer than
    ``min_depth`` (no depth along a ray exceeds the distance) or NaN."""
    half_width, min_depth = limits[0], limits[1]
    step = 2.0 * np.pi / width
    seen = np.empty((len(points), 6))
    for p in range(len(points)):
        x = _row_dot(rotation, 0, points[p]) + translation[0]
        z = _row_dot(rotation, 2, points[p]) + translation[2]
        seen[p, 0], seen[p, 1] = x, z
        seen[p, 2], seen[p, 3] = _row_dot(rotation, 0, directions[p]), _row_dot(rotation, 2, directions[p])
        distance = np.sqrt(x * x + z * z)
        if not distance > min_depth:
            seen[p, 4], seen[p, 5] = 1.0, 0.0
            continue
        # The window is widened by the longitude's error: its members are tested exactly, so an
        # approximate longitude costs nothing but a rare extra column.
        half = (np.arcsin(min(half_width / distance, 1.0)) + _LONGITUDE_ERROR) / step
        centre = _longitude(x, z) / step + width / 2.0 - 0.5  # the column convention of mlc.geometry
        seen[p, 4], seen[p, 5] = np.ceil(centre - half), np.floor(centre + half)
    return seen


@numba.njit(cache=True, inline="always")
def _longitude(x: float, z: float) -> float:  # pragma: no cover - compiled
    """``arctan2(x, z)`` within ``_LONGITUDE_ERROR``, several times faster: the arctangent of the
    smaller over the larger coordinate, in [0, 1], is the polynomial of Abramowitz and Stegun 4.4.49
    (within 1.2e-5 rad, tested), then placed in its octant."""
    ax, az = abs(x), abs(z)
    ratio = min(ax, az) / max(ax, az) if max(ax, az) > 0 else 0.0
    squared = ratio * ratio
    angle = ratio * (
        0.9998660 + squared * (-0.3302995 + squared * (0.1801410 + squared * (-0.0851330 + squared * 0.0208351)))
    )
    if ax > az:
        angle = np.pi / 2 - angle
    if z < 0:
        angle = np.pi - angle
    return angle if x >= 0 else -angle


@numba.njit(cache=True, inline="always")
def _row_dot(matrix: np.ndarray, row: int, vector: np.ndarray) -> float:  # pragma: no cover - compiled
    return matrix[row, 0] * vector[0] + matrix[row, 1] * vector[1] + matrix[row, 2] * vector[2]


@numba.njit(cache=True)
def _one_camera(
    seen: np.ndarray,
    rays: np.ndarray,
    limits: tuple[float, float, float, float],
    surface: tuple[float, int],
    reduce: int,
    value: np.ndarray,
    std: np.ndarray,
    count: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """One camera's rays, written into ``value``, ``std`` and ``count`` (each ``(W,)``).

    ``seen``: the points in this camera (see :func:`_in_camera`). Ray ``k`` leaves along
    ``rays[k]``; with ``limits = (half_width, min_depth, max_depth, min_crossing)``, a point is on
    it when its distance from the ray is under ``half_width`` and its projection on the ray is in
    ``(min_depth, max_depth)``. A member's depth is where its own wall crosses the ray, so points
    beside the ray on an oblique wall all give the depth where the ray meets that wall; its
    projection on the ray where the wall is unknown or meets the ray at an angle whose sine is
    under ``min_crossing`` (infinite: always the projection). Two passes (count, then fill) make
    each ray's member depths one contiguous segment.
    """
    width = rays.shape[0]
    starts = np.zeros(width + 1, dtype=np.int64)
    _visit_members(seen, rays, limits, starts, np.zeros(0, dtype=np.int64), np.zeros(0))
    for k in range(width):
        starts[k + 1] += starts[k]
    depths = np.empty(starts[width])
    _visit_members(seen, rays, limits, starts, starts[:width].copy(), depths)
    for k in range(width):
        lo, hi = starts[k], starts[k + 1]
        count[k] = hi - lo
        if hi == lo:
            continue
        segment = depths[lo:hi]
        mean = segment.mean()
        std[k] = np.sqrt(((segment - mean) ** 2).mean())
        value[k] = _closest_surface(segment, *surface) if reduce == CLOSEST else np.median(segment)


@numba.njit(cache=True)
def _closest_surface(depths: np.ndarray, gap: float, members: int) -> float:  # pragma: no cover - compiled
    """The median depth of the nearest surface: the first run of sorted depths (consecutive gaps
    under ``gap``) with at least ``members`` of them; the median of all when no run has that many.
    Sorts ``depths`` in place."""
    depths.sort()
    start = 0
    while start < len(depths):
        end = start + 1
        while end < len(depths) and depths[end] - depths[end - 1] < gap:
            end += 1
        if end - start >= members:
            return np.median(depths[start:end])
        start = end
    return np.median(depths)


@numba.njit(cache=True)
def _visit_members(
    seen: np.ndarray,
    rays: np.ndarray,
    limits: tuple[float, float, float, float],
    starts: np.ndarray,
    fill: np.ndarray,
    depths: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Every (point, ray) membership: counted into ``starts[k + 1]`` when ``fill`` is empty, else
    its depth written at ``depths[fill[k]]`` (``fill``: each ray's next free slot).
    ``limits``: see :func:`_one_camera`."""
    half_width, min_depth, max_depth, min_crossing = limits
    counting = len(fill) == 0
    width = rays.shape[0]
    for p in range(len(seen)):
        x, z, wall_x, wall_z = seen[p, 0], seen[p, 1], seen[p, 2], seen[p, 3]
        for k in range(int(seen[p, 4]), int(seen[p, 5]) + 1):
            column = k % width
            ray_x, ray_z = rays[column, 0], rays[column, 1]
            along = x * ray_x + z * ray_z
            if abs(x * ray_z - z * ray_x) >= half_width or not min_depth < along < max_depth:
                continue
            if counting:
                starts[column + 1] += 1
                continue
            crossing = ray_x * wall_z - ray_z * wall_x  # sin of the ray-wall angle; NaN: unknown wall
            if abs(crossing) > min_crossing:
                along = (x * wall_z - z * wall_x) / crossing
            depths[fill[column]] = along
            fill[column] += 1
