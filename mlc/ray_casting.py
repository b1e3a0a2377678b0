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
   (docs/experiments/models.md, "Ray-cast pseudo-labels: member depth"). Each ray with members casts one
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

import numpy as np

from mlc.geometry import (
    CEILING,
    FLOOR,
    centred_world_to_camera,
    check_boundaries,
    check_poses,
    column_ceiling_heights,
    column_longitudes,
    floor_distances,
)
from mlc.ray_kernels import CLOSEST, MEDIAN, floor_points, ray_members
from mlc.threads import start_numba_threads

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
    # point in front of the wall would otherwise pull the label inwards (measured: docs/experiments/models.md).
    surface_members: int = 3
    # What the consensus starts from: the per-column median pseudo-labels (better on the shipped
    # model's predictions in docs/experiments/models.md, "Ray-cast pseudo-labels: quality") or the predictions.
    start: Literal["median", "predictions"] = "median"
    # A member's depth: where its own wall crosses the ray, or its projection on the ray (the
    # published depth; docs/experiments/models.md, "Ray-cast pseudo-labels: member depth").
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

    points = caster.floor_points(floor_distances(phi_coords[:, FLOOR], cam_h), cam_h)
    for _ in range(config.cycles):
        depth, _, count = caster.cast(*points, MEDIAN)
        points = caster.floor_points(np.where(count > 0, depth, np.nan), cam_h)
    depth, _, support = caster.cast(*points, CLOSEST)
    raw_points = caster.floor_points(floor_distances(spread_from[:, FLOOR], cam_h), cam_h)
    _, raw_spread, raw_count = caster.cast(*raw_points, MEDIAN)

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


def _room_height(phi_coords: np.ndarray, cam_h: np.ndarray, near: float) -> float:
    """One ceiling height above the floor for the room, from the frames' own boundaries: per column the camera
    height plus :func:`mlc.geometry.column_ceiling_heights`, averaged over the columns whose floor point is within
    ``near`` camera heights (``tan(phi_floor) > 1 / near``); over every valid column when there is none that
    close; NaN when no column has both boundaries."""
    heights = cam_h[:, None] + column_ceiling_heights(phi_coords, cam_h)
    valid = np.isfinite(heights)
    close = valid & (np.tan(np.where(valid, phi_coords[:, FLOOR], 0.0)) > 1.0 / near)
    chosen = close if close.any() else valid
    return float(heights[chosen].mean()) if chosen.any() else float("nan")


class _RayCaster:
    """Casts every camera's column rays into a top-view point set (distances scaled by ``unit``)."""

    def __init__(self, poses: np.ndarray, width: int, config: RayCastingConfig, unit: float) -> None:
        # Points are kept about the cameras' centroid (see mlc.ray_kernels.floor_points): large world
        # coordinates cost no precision.
        _, self.rotations, self.translations = centred_world_to_camera(poses, np.float64)
        self.width = width
        longitudes = column_longitudes(width)
        self.rays = np.stack([np.sin(longitudes), np.cos(longitudes)], axis=1)  # (W, 2): x, z of each column's ray
        # Who is a member of a ray (see mlc.ray_kernels.ray_members) ...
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
        ``points`` about the cameras' centroid, ``directions``: the wall direction through each (NaN:
        unknown), both from :meth:`floor_points`; see :func:`mlc.ray_kernels.ray_members`."""
        if len(points) == 0:
            n = len(self.rotations)
            return np.zeros((n, self.width)), np.zeros((n, self.width)), np.zeros((n, self.width), dtype=np.int32)
        targets = (self.rotations, self.translations)
        return ray_members(points, directions, targets, self.rays, self.limits, self.surface, reduce)

    def floor_points(self, depth: np.ndarray, cam_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points (P, 3) of each frame's floor at ``depth`` (N, W) along its column rays (NaN:
        none), about the cameras' centroid, and the direction of the wall through each (see
        :func:`mlc.ray_kernels.floor_points`)."""
        targets = (self.rotations, self.translations)
        points, directions = floor_points(np.ascontiguousarray(depth, dtype=np.float64), cam_h, targets, self.rays)
        finite = np.isfinite(points[:, 0])
        return points[finite], directions[finite]
