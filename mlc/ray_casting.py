"""Geometry-aware pseudo-labels: multi-cycle ray casting in the top view, closest surface per ray.

The re-implementation, in our conventions, of the consensus of *Self-training Room Layout
Estimation via Geometry-aware Ray-casting* (Solarte et al., ECCV 2024), the successor of
360-MLC. The per-column median of :mod:`mlc.pseudo_labels` mixes the wall a camera sees with
walls hidden behind it (a frame that sees around a corner votes for the far wall); ray casting
keeps the closest surface along each ray instead.

1. Every frame's floor boundary is lifted to the world (pose, ``cam_h``): a top-view point set X.
   :func:`mlc.pseudo_labels.multiview_pseudo_labels` starts from the per-column median labels
   (``RayCastingConfig.start``), which measured better than starting from the raw predictions.
2. Each cycle casts one ray per image column (the column centres of :mod:`mlc.geometry`) from
   every camera. A point is a *member* of a ray when its perpendicular distance to the ray is
   under ``ray_half_width`` and its depth along it is in ``(min_depth, max_depth)``. A member's
   depth is where the wall through it (the direction of its frame's boundary at that column)
   crosses the ray, not its projection on the ray (the published depth), which sits in front of
   or behind the wall wherever the ray meets it obliquely: on exact input the crossing is exact
   (BENCHMARKS.md "Ray-cast pseudo-labels: member depth"). Each ray with members casts one
   point, at the median member depth; the union over all cameras replaces X. Points along a wall
   seen by several cameras pull together; isolated ones die out.
3. Per frame, each column's ray is cast into the final X and the depth of the **closest
   surface** is the floor boundary: occluded walls behind it are ignored. (The published code
   takes the minimum member depth; we take the median of the nearest run of depths with a few
   points, see ``RayCastingConfig.surface_gap``.) A ray without a member keeps the frame's own boundary
   (``std`` NaN, ``support`` 0, as a column without a vote).
4. The ceiling comes from one room-wide ceiling height (the mean over the columns whose floor
   point is within 2 camera heights of its camera, where the predicted ceiling is sharpest) at
   the ray-cast floor depth.
5. ``std``: the population std of the depths of the raw predictions' points on the ray, carried to
   latitude (``|d phi| = h |d depth| / (depth^2 + h^2)``, ``h`` the height of the boundary above or below the
   camera). Rays with fewer than 2 raw members have no measured spread and get NaN, so the loss
   masks them instead of weighting them most (the published code gives them sigma = 0, a weight
   of 1e6).

Distances are in camera heights (the room's median ``cam_h``), so metric and up-to-scale rooms
behave alike: the published thresholds (0.01, 0.1 and 20 pose units, metric captures with
cameras about 1.5 m high) become 0.0067, 0.067 and 13.3 camera heights.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np

from mlc.geometry import (
    CEILING,
    FLOOR,
    boundaries_to_world,
    centred_world_to_camera,
    check_boundaries,
    check_poses,
    column_longitudes,
)
from mlc.threads import start_numba_threads

_MEDIAN, _CLOSEST = 0, 1
# Below this sine of the angle between a ray and a member's wall, the crossing is ill-conditioned
# (a member 1 cm beside the ray moves it by more than 1 cm / this): its projection is used instead.
_MIN_CROSSING = 0.2
CAMERA_HEIGHT_M = 1.5  # the camera height the published thresholds (in metres) are read at


@dataclass(frozen=True)
class RayCastingConfig:
    """Ray-casting consensus; distances in camera heights (the room's median ``cam_h``)."""

    cycles: int = 15
    ray_half_width: float = 0.01 / CAMERA_HEIGHT_M
    min_depth: float = 0.1 / CAMERA_HEIGHT_M
    max_depth: float = 20.0 / CAMERA_HEIGHT_M
    # The closest surface on a ray: its members up to the first gap in depth this wide. (The
    # published code takes the minimum member depth: with projected depths, in front of the wall
    # wherever the ray meets it obliquely.)
    surface_gap: float = 0.05
    # ... and a surface is at least this many points: with a model's scattered boundaries, a lone
    # point in front of the wall would otherwise pull the label inwards (measured in BENCHMARKS.md).
    surface_members: int = 3
    # What the consensus starts from: the per-column median pseudo-labels (better on the shipped
    # model's predictions in BENCHMARKS.md "Ray-cast pseudo-labels: quality") or the predictions.
    start: Literal["median", "predictions"] = "median"
    # A member's depth: where its own wall crosses the ray, or its projection on the ray (the
    # published depth; BENCHMARKS.md "Ray-cast pseudo-labels: member depth").
    member_depth: Literal["crossing", "projection"] = "crossing"
    ceiling_near: float = 2.0  # columns whose floor point is this close (camera heights) give the ceiling height

    def __post_init__(self) -> None:
        if self.cycles < 0:
            raise ValueError(f"cycles must be >= 0, got {self.cycles}")
        if not (self.ray_half_width > 0 and 0 <= self.min_depth < self.max_depth):
            raise ValueError("ray_half_width must be positive and min_depth < max_depth")
        if self.start not in ("median", "predictions"):
            raise ValueError(f"start must be 'median' or 'predictions', got {self.start!r}")
        if self.member_depth not in ("crossing", "projection"):
            raise ValueError(f"member_depth must be 'crossing' or 'projection', got {self.member_depth!r}")
        if self.surface_members < 1:
            raise ValueError(f"surface_members must be >= 1, got {self.surface_members}")


def ray_cast_boundaries(
    phi_coords: np.ndarray,
    poses: np.ndarray,
    cam_h: np.ndarray,
    config: RayCastingConfig = RayCastingConfig(),
    spread_from: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast pseudo-labels of one room: ``(phi, std, support)``, each ``(N, 2, W)``.

    ``phi_coords``: (N, 2, W) boundaries in radians (NaN allowed) the consensus starts from,
    ``poses``: (N, 4, 4) camera-to-world, ``cam_h``: (N,). ``spread_from``: the boundaries whose
    points measure ``std`` (default ``phi_coords``; the raw predictions when the start is their
    median labels, whose views agree by construction). ``phi`` float32 radians, ``std`` float32
    radians (NaN where unmeasured), ``support`` int32: members of each column's final ray (0: the
    input is kept).
    """
    phi_coords, cam_h = check_boundaries(phi_coords, cam_h)
    spread_from = phi_coords if spread_from is None else check_boundaries(spread_from, cam_h)[0]
    n_frames, _, width = phi_coords.shape
    if n_frames < 2:
        raise ValueError(f"multi-view pseudo-labels need at least 2 frames of a room, got {n_frames}")
    poses = check_poses(poses, n_frames)
    start_numba_threads()
    caster = _RayCaster(poses, width, config, float(np.median(cam_h)))

    points = _floor_points(phi_coords[:, FLOOR], poses, cam_h)
    for _ in range(config.cycles):
        depth, _, count = caster.cast(*points, _MEDIAN)
        points = _floor_points(_floor_latitudes(np.where(count > 0, depth, np.nan), cam_h), poses, cam_h)
    depth, _, support = caster.cast(*points, _CLOSEST)
    _, raw_spread, raw_count = caster.cast(*_floor_points(spread_from[:, FLOOR], poses, cam_h), _MEDIAN)

    cast = support > 0
    depth = np.where(cast, depth, np.nan)
    spread = np.where(cast & (raw_count >= 2), raw_spread, np.nan)
    below = cam_h[:, None]
    above = _room_height(phi_coords, cam_h, config.ceiling_near) - below  # ceiling above each camera
    phi = phi_coords.copy()
    std = np.full(phi.shape, np.nan)
    with np.errstate(invalid="ignore"):
        phi[:, FLOOR] = np.where(cast, np.arctan2(below, depth), phi[:, FLOOR])
        std[:, FLOOR] = below * spread / (depth**2 + below**2)
        if np.all(above > 0):
            phi[:, CEILING] = np.where(cast, -np.arctan2(above, depth), phi[:, CEILING])
            std[:, CEILING] = above * spread / (depth**2 + above**2)
    support = np.repeat(support[:, None], 2, axis=1)
    return phi.astype(np.float32), std.astype(np.float32), support.astype(np.int32)


def _floor_latitudes(depth: np.ndarray, cam_h: np.ndarray) -> np.ndarray:
    """Floor boundary latitudes ``(N, W)`` of floor points at horizontal distance ``depth``."""
    return np.arctan2(cam_h[:, None], depth)


def _floor_points(phi_floor: np.ndarray, poses: np.ndarray, cam_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The finite world points ``(P, 3)`` of floor boundaries ``(N, W)`` (on the floor plane) and the
    direction of the wall through each, ``(P, 3)`` unit vectors (NaN where unknown, see
    :func:`_wall_directions`)."""
    boundaries = np.stack([np.full_like(phi_floor, np.nan), phi_floor], axis=1)
    with np.errstate(invalid="ignore"):
        world = boundaries_to_world(boundaries, poses, cam_h)[:, FLOOR]
    directions = _wall_directions(world)
    finite = np.isfinite(world).all(axis=-1)
    return world[finite], directions[finite]


def _wall_directions(world: np.ndarray, corner_cos: float = 0.995) -> np.ndarray:
    """Per frame and column of world floor points ``(N, W, 3)``: the unit direction of the wall
    through the point, from its neighbours in the same frame (the panorama wraps around).

    NaN where a neighbour is missing or where the two one-sided directions differ by more than
    ``acos(corner_cos)`` (about 6 degrees): a corner, where no single wall passes through the point."""
    ahead = np.roll(world, -1, axis=1) - world
    behind = world - np.roll(world, 1, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ahead /= np.linalg.norm(ahead, axis=-1, keepdims=True)
        behind /= np.linalg.norm(behind, axis=-1, keepdims=True)
        straight = np.sum(ahead * behind, axis=-1) > corner_cos  # False where NaN
        direction = ahead + behind
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    return np.where(straight[..., None], direction, np.nan)


def _room_height(phi_coords: np.ndarray, cam_h: np.ndarray, near: float) -> float:
    """One ceiling height above the floor for the room, from the frames' own boundaries.

    Per column ``cam_h (1 + tan(-phi_ceiling) / tan(phi_floor))``, averaged over the columns whose
    floor point is within ``near`` camera heights (``tan(phi_floor) > 1 / near``); over every valid
    column when there is none that close; NaN when no column has both boundaries."""
    phi_c, phi_f = phi_coords[:, CEILING], phi_coords[:, FLOOR]
    valid = (phi_c < 0) & (phi_f > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        heights = cam_h[:, None] * (1.0 + np.tan(-phi_c) / np.tan(phi_f))
    close = valid & (np.tan(np.where(valid, phi_f, 0.0)) > 1.0 / near)
    chosen = close if close.any() else valid
    return float(heights[chosen].mean()) if chosen.any() else float("nan")


class _RayCaster:
    """Casts every camera's column rays into a top-view point set (distances scaled by ``unit``)."""

    def __init__(self, poses: np.ndarray, width: int, config: RayCastingConfig, unit: float) -> None:
        self.centre, self.rotations, self.translations = centred_world_to_camera(poses, np.float64)
        self.width = width
        longitudes = column_longitudes(width)
        self.rays = np.stack([np.sin(longitudes), np.cos(longitudes)], axis=1)  # (W, 2): x, z of each column's ray
        # Who is a member of a ray (see _one_camera) ...
        self.limits = (
            config.ray_half_width * unit,
            config.min_depth * unit,
            config.max_depth * unit,
            _MIN_CROSSING if config.member_depth == "crossing" else np.inf,
        )
        # ... and what its closest surface is (see _closest_surface).
        self.surface = (config.surface_gap * unit, config.surface_members)

    def cast(
        self, points: np.ndarray, directions: np.ndarray, reduce: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per camera and column: the median (or closest-surface) member depth, the members' population
        std of depth and their count, each ``(N, W)``; depth and std are 0 where no member.
        ``directions``: the wall direction through each point (NaN: unknown), see :func:`_one_camera`."""
        if len(points) == 0:
            n = len(self.rotations)
            return np.zeros((n, self.width)), np.zeros((n, self.width)), np.zeros((n, self.width), dtype=np.int32)
        centred = np.ascontiguousarray(points - self.centre)
        directions = np.ascontiguousarray(directions)
        targets = (self.rotations, self.translations)
        return _ray_members(centred, directions, targets, self.rays, self.limits, self.surface, reduce)


@numba.njit(parallel=True, cache=True)
def _ray_members(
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
        half = np.arcsin(min(half_width / distance, 1.0)) / step
        centre = np.arctan2(x, z) / step + width / 2.0 - 0.5  # the column convention of mlc.geometry
        seen[p, 4], seen[p, 5] = np.ceil(centre - half), np.floor(centre + half)
    return seen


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
        value[k] = _closest_surface(segment, *surface) if reduce == _CLOSEST else np.median(segment)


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
