"""Exact layout boundaries of a room with a polygonal footprint, seen from a gravity-aligned camera.

A room is a footprint polygon in the world's top view (x, z), a floor plane and a ceiling
``room_height`` above it. Per image column the visible boundary is that of the nearest wall
along the horizontal ray of that column (as the public datasets label it), so walls hidden
behind a corner of an L-shaped room are correctly not seen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
import shapely.validation

from mlc.geometry import CEILING, FLOOR, column_longitudes, pose_matrix, yaw_rotation


def ray_edge_distances(origin_xz: np.ndarray, directions_xz: np.ndarray, polygon_xz: np.ndarray) -> np.ndarray:
    """Distance along each ray to each edge of a closed polygon, ``inf`` where it misses: (R, K).

    ``origin_xz``: (2,); ``directions_xz``: (R, 2) unit vectors; ``polygon_xz``: (K, 2)
    vertices in order (edge k joins vertex k to vertex k + 1, the last to the first).
    """
    starts = np.asarray(polygon_xz, dtype=np.float64)
    edges = np.roll(starts, -1, axis=0) - starts  # (K, 2)
    to_start = starts - np.asarray(origin_xz, dtype=np.float64)  # (K, 2)

    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    d = np.asarray(directions_xz, dtype=np.float64)[:, None, :]  # (R, 1, 2)
    denominator = cross(d, edges[None])  # (R, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(to_start[None], edges[None]) / denominator  # along the ray
        s = cross(to_start[None], d) / denominator  # along the edge
    hit = (np.abs(denominator) > 1e-12) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
    return np.where(hit, t, np.inf)


def ray_polygon_hits(
    origin_xz: np.ndarray, directions_xz: np.ndarray, polygon_xz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance along each ray to the nearest edge of a closed polygon, and that edge's index.

    Returns (R,) distances, ``inf`` where a ray hits no edge, and (R,) edge indices (-1 there).
    """
    t = ray_edge_distances(origin_xz, directions_xz, polygon_xz)
    nearest = t.argmin(axis=1)
    distance = t[np.arange(len(t)), nearest]
    return distance, np.where(np.isfinite(distance), nearest, -1)


def ray_polygon_distances(origin_xz: np.ndarray, directions_xz: np.ndarray, footprint_xz: np.ndarray) -> np.ndarray:
    """Distance along each ray to the nearest edge of a closed polygon (``inf`` if none)."""
    return ray_polygon_hits(origin_xz, directions_xz, footprint_xz)[0]


def footprint_boundaries(
    footprint_xz: np.ndarray, pose: np.ndarray, cam_h: float, room_height: float, width: int
) -> np.ndarray:
    """Exact ``phi_coords`` (2, W) float32 of a room seen from a camera.

    ``pose``: camera-to-world, gravity-aligned (a rotation about the world y axis only);
    ``cam_h``: camera height above the floor; ``room_height``: floor-to-ceiling height.
    """
    pose = np.asarray(pose, dtype=np.float64)
    rotation = pose[:3, :3]
    if abs(rotation[1, 1] - 1.0) > 1e-9:
        raise ValueError("footprint_boundaries needs a gravity-aligned pose (rotation about the y axis only)")
    if not 0 < cam_h < room_height:
        raise ValueError(f"cam_h must lie between the floor and the ceiling: 0 < {cam_h} < {room_height}")
    theta = column_longitudes(width)
    directions_cam = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1)
    directions_world = directions_cam @ rotation.T
    distance = ray_polygon_distances(pose[[0, 2], 3], directions_world[:, [0, 2]], footprint_xz)
    if not np.all(np.isfinite(distance)):
        raise ValueError("the camera is not inside the footprint")
    phi = np.empty((2, width), dtype=np.float64)
    phi[CEILING] = -np.arctan2(room_height - cam_h, distance)
    phi[FLOOR] = np.arctan2(cam_h, distance)
    return phi.astype(np.float32)


@dataclass(frozen=True)
class RoomViews:
    """Exact multi-view layout of one room: boundaries ``(N, 2, W)``, poses ``(N, 4, 4)``, ``cam_h`` ``(N,)``."""

    phi_coords: np.ndarray
    poses: np.ndarray
    cam_h: np.ndarray


class NoCameraPlace(ValueError):
    """No point of a footprint is far enough from its walls and furniture for a camera."""


def sample_camera_positions(
    footprint_xz: np.ndarray,
    n: int,
    rng: np.random.Generator,
    min_wall_distance: float = 0.5,
    obstacles: tuple[np.ndarray, ...] = (),
    min_obstacle_distance: float = 0.4,
) -> np.ndarray:
    """``n`` top-view positions ``(n, 2)`` uniformly inside the footprint.

    Each is at least ``min_wall_distance`` from every wall and ``min_obstacle_distance`` from
    every obstacle polygon (furniture footprints).
    """
    polygon = shapely.Polygon(footprint_xz)
    keep_out = shapely.union_all([shapely.Polygon(o) for o in obstacles]) if obstacles else None
    if not polygon.is_valid:
        raise ValueError(f"footprint is not a simple polygon: {shapely.validation.explain_validity(polygon)}")
    min_x, min_z, max_x, max_z = polygon.bounds
    positions = np.empty((0, 2))
    for _ in range(1000):
        candidates = rng.uniform((min_x, min_z), (max_x, max_z), size=(4 * n, 2))
        inside = shapely.contains_xy(polygon, candidates[:, 0], candidates[:, 1])
        points = shapely.points(candidates)
        far = shapely.distance(polygon.exterior, points) >= min_wall_distance
        if keep_out is not None:
            far &= shapely.distance(keep_out, points) >= min_obstacle_distance
        positions = np.concatenate([positions, candidates[inside & far]])
        if len(positions) >= n:
            return positions[:n]
    raise NoCameraPlace(f"no room for a camera {min_wall_distance} m from every wall in this footprint")


WALK_STEP_M = (0.2, 0.6)  # a hand-held or helmet 360 camera's video walk, sampled to frames
WALK_TURN_STD = 0.35  # radians per step: a heading that turns smoothly
WALK_TURNS = (np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi)  # tried in turn, either way, before a wall or furniture


def walk_camera_positions(
    footprint_xz: np.ndarray,
    n: int,
    rng: np.random.Generator,
    min_wall_distance: float = 0.5,
    obstacles: tuple[np.ndarray, ...] = (),
    min_obstacle_distance: float = 0.4,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` top-view positions ``(n, 2)`` along one continuous walk through the footprint, and the
    heading ``(n,)`` (radians, from +z towards +x) of the step that reached each.

    Steps are 0.2-0.6 m long and the heading turns by a small random angle per step; before a wall
    or furniture the walker turns by the smallest of 45, 90, 135 or 180 degrees that keeps the
    step in the free space (every position as far from walls and obstacles as
    :func:`sample_camera_positions` keeps them). Raises NoCameraPlace when there is no free space,
    or when no turn and no shorter step can go on."""
    polygon = shapely.Polygon(footprint_xz)
    free = polygon.buffer(-min_wall_distance)
    if obstacles:
        free = free.difference(shapely.union_all([shapely.Polygon(o) for o in obstacles]).buffer(min_obstacle_distance))
    start = sample_camera_positions(footprint_xz, 1, rng, min_wall_distance, obstacles, min_obstacle_distance)[0]
    positions, headings = [start], [float(rng.uniform(-np.pi, np.pi))]
    while len(positions) < n:
        heading = headings[-1] + rng.normal(0.0, WALK_TURN_STD)
        step = rng.uniform(*WALK_STEP_M)
        turns = [0.0, *(sign * turn for turn in WALK_TURNS for sign in rng.permutation([-1.0, 1.0]))]
        for length, turn in ((length, turn) for length in (step, WALK_STEP_M[0]) for turn in turns):
            direction = heading + turn
            candidate = positions[-1] + length * np.array([np.sin(direction), np.cos(direction)])
            if free.covers(shapely.LineString([positions[-1], candidate])):
                positions.append(candidate)
                headings.append(float(np.angle(np.exp(1j * direction))))
                break
        else:
            raise NoCameraPlace("a walk through this footprint met walls or furniture on every side")
    return np.array(positions), np.array(headings)


def occluded_floor_columns(
    footprint_xz: np.ndarray, boxes: tuple[tuple[np.ndarray, float], ...], pose: np.ndarray, cam_h: float, width: int
) -> np.ndarray:
    """Which of ``width`` columns ``(W,)`` bool have their floor boundary (the nearest wall's foot,
    the label) hidden behind one of ``boxes`` (``(footprint (K, 2), height)``, convex) from a
    gravity-aligned camera: the line of sight to the wall's foot passes through the box."""
    theta = column_longitudes(width)
    directions = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1) @ np.asarray(pose)[:3, :3].T
    origin, dir_xz = np.asarray(pose)[[0, 2], 3], directions[:, [0, 2]]
    wall = ray_polygon_distances(origin, dir_xz, footprint_xz)
    hidden = np.zeros(width, dtype=bool)
    for footprint, height in boxes:
        t = ray_edge_distances(origin, dir_xz, footprint)
        t_in = np.where(np.isfinite(t), t, np.inf).min(axis=1)
        t_out = np.where(np.isfinite(t), t, -np.inf).max(axis=1)
        # The sight line falls from cam_h to 0 at the wall; it is lowest inside the box where it leaves it.
        leaves = np.minimum(t_out, wall)
        hidden |= (t_in < wall) & (cam_h * (1.0 - leaves / wall) <= height)
    return hidden


def render_room_views(
    footprint_xz: np.ndarray,
    n_views: int,
    width: int,
    rng: np.random.Generator,
    room_height: float = 2.8,
    cam_h_range: tuple[float, float] = (1.2, 1.8),
) -> RoomViews:
    """Exact boundaries of ``n_views`` gravity-aligned cameras at random positions, heights and yaws.

    The floor is the world plane y = 0 (y points down), so a camera ``cam_h`` above it sits at
    y = -cam_h.
    """
    positions = sample_camera_positions(footprint_xz, n_views, rng)
    cam_h = rng.uniform(*cam_h_range, size=n_views)
    yaws = rng.uniform(-np.pi, np.pi, size=n_views)
    poses = np.stack([pose_matrix(yaw_rotation(yaw), (x, -h, z)) for (x, z), h, yaw in zip(positions, cam_h, yaws)])
    phi = np.stack([footprint_boundaries(footprint_xz, p, h, room_height, width) for p, h in zip(poses, cam_h)])
    return RoomViews(phi_coords=phi, poses=poses, cam_h=cam_h)
