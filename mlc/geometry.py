"""Equirectangular conventions, SE(3) helpers, lifting of layout boundaries and re-projection.

Every convention of architecture section 3 lives here and nowhere else:

* Column ``u`` of a ``W``-wide panorama has longitude ``theta = ((u + 0.5) / W - 0.5) * 2 pi``;
  row ``v`` of an ``H``-high one has latitude ``phi = ((v + 0.5) / H - 0.5) * pi``;
  ``phi > 0`` is below the horizon.
* Camera frame: x right, y down, z forward; the bearing of ``(theta, phi)`` is
  ``(cos phi sin theta, sin phi, cos phi cos theta)``.
* A pose is the 4x4 camera-to-world matrix, ``X_world = R @ X_cam + t``; quaternions are
  Hamilton ``[qx, qy, qz, qw]``. The world is gravity-aligned with y down, so the floor of a
  frame is the plane ``y_cam = +cam_h``.
* A layout boundary ``phi_coords`` is ``(2, W)`` radians: row 0 ceiling (negative), row 1 floor.

Points that cannot be lifted (a floor boundary at or above the horizon, a ceiling boundary at
or below it, NaN input) become NaN points; re-projecting a NaN point gives column -1 and NaN phi.
"""

from __future__ import annotations

import numpy as np

CEILING, FLOOR = 0, 1
QUATERNION_NORM_TOLERANCE = 1e-3


def column_longitudes(width: int) -> np.ndarray:
    """Longitude ``theta`` (radians) of each of the ``width`` columns' centres, shape ``(W,)``."""
    return ((np.arange(width, dtype=np.float64) + 0.5) / width - 0.5) * 2.0 * np.pi


def resample_columns(values: np.ndarray, width: int) -> np.ndarray:
    """Resample per-column values ``(..., W0)`` to ``width`` columns (float32), periodic in longitude."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape[-1] == width:
        return values.astype(np.float32)
    source, target = column_longitudes(values.shape[-1]), column_longitudes(width)
    flat = values.reshape(-1, values.shape[-1])
    out = np.stack([np.interp(target, source, row, period=2 * np.pi) for row in flat])
    return out.reshape(values.shape[:-1] + (width,)).astype(np.float32)


def row_latitudes(height: int) -> np.ndarray:
    """Latitude ``phi`` (radians, positive below the horizon) of each row's centre, ``(H,)``."""
    return ((np.arange(height, dtype=np.float64) + 0.5) / height - 0.5) * np.pi


def latitude_rows(phi: np.ndarray, height: int) -> np.ndarray:
    """Fractional image rows of latitudes ``phi`` in a panorama of ``height`` rows (the inverse of
    :func:`row_latitudes`)."""
    return (np.asarray(phi, dtype=np.float64) / np.pi + 0.5) * height - 0.5


def longitude_columns(theta: np.ndarray, width: int) -> np.ndarray:
    """Fractional image columns of longitudes ``theta`` in ``[-0.5, width - 0.5)``, wrapping at the seam (the inverse of
    :func:`column_longitudes`)."""
    return np.mod((np.asarray(theta, dtype=np.float64) / (2 * np.pi) + 0.5) * width, width) - 0.5


def longitude_to_column(theta: np.ndarray, width: int) -> np.ndarray:
    """Nearest column of longitudes ``theta`` (radians, any shape), wrapping at the seam."""
    return np.floor((np.asarray(theta) / (2.0 * np.pi) + 0.5) * width).astype(np.int64) % width


def bearings(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit bearings ``(..., 3)`` in the camera frame for broadcastable ``theta`` and ``phi``."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, np.float64), np.asarray(phi, np.float64))
    cos_phi = np.cos(phi)
    return np.stack([cos_phi * np.sin(theta), np.sin(phi), cos_phi * np.cos(theta)], axis=-1)


def spherical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitude and latitude ``(theta, phi)`` of camera-frame points ``(..., 3)``."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return np.arctan2(x, z), np.arctan2(y, np.hypot(x, z))


def quaternion_to_rotation(quaternion: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of a Hamilton quaternion ``[qx, qy, qz, qw]``.

    Raises ``ValueError`` unless the quaternion is finite and of unit norm within 1e-3: a
    silently normalised quaternion would hide a corrupt pose file.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion must have 4 values [qx, qy, qz, qw], got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion has non-finite values: {q.tolist()}")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"quaternion must have unit norm (within {QUATERNION_NORM_TOLERANCE}), got norm {norm:.6g}")
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Hamilton quaternion ``[qx, qy, qz, qw]`` (with ``qw >= 0``) of a rotation matrix ``(3, 3)``."""
    r = np.asarray(rotation, dtype=np.float64)
    # Shepperd's method: branch on the largest diagonal term to stay well conditioned.
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.empty(4)
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Camera-to-world 4x4 pose from a rotation ``(3, 3)`` and a translation ``(3,)``."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def pose_from_quaternion(quaternion: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Camera-to-world 4x4 pose from ``[qx, qy, qz, qw]`` and a translation ``(3,)``."""
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"translation must be 3 finite numbers, got {np.asarray(translation).tolist()}")
    return pose_matrix(quaternion_to_rotation(quaternion), t)


def yaw_rotation(yaw_rad: float) -> np.ndarray:
    """Rotation about the (downward) world y axis; yaw 0 looks along +z, yaw pi/2 along +x."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of rigid poses ``(..., 4, 4)`` (world-to-camera from camera-to-world)."""
    pose = np.asarray(pose, dtype=np.float64)
    rotation_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    inverse = np.zeros_like(pose)
    inverse[..., :3, :3] = rotation_t
    inverse[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, pose[..., :3, 3])
    inverse[..., 3, 3] = 1.0
    return inverse


def centred_world_to_camera(poses: np.ndarray, dtype: type = np.float32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-to-camera transforms about the cameras' centroid, for projecting many points in float32
    (numpy's SIMD kernels) or, with ``dtype=np.float64``, in a compiled kernel.

    Returns ``(centre (3,), rotations (N, 3, 3), translations (N, 3))``, the last two in ``dtype``:
    a world point ``p`` is ``rotations @ (p - centre) + translations`` in each camera, so large
    world coordinates cost no precision."""
    centre = poses[:, :3, 3].mean(axis=0)
    world_to_cam = invert_pose(poses)
    rotations = world_to_cam[:, :3, :3]
    return centre, rotations.astype(dtype), (rotations @ centre + world_to_cam[:, :3, 3]).astype(dtype)


def transform_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to points ``(..., 3)``: ``R @ p + t``."""
    pose = np.asarray(pose, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]


def check_boundaries(phi_coords: np.ndarray, cam_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert a stack of boundaries ``(N, 2, W)`` and camera heights ``(N,)``.

    NaN boundaries are allowed (they are masked downstream); camera heights must be positive.
    """
    phi_coords = np.asarray(phi_coords, dtype=np.float64)
    cam_h = np.asarray(cam_h, dtype=np.float64)
    if phi_coords.ndim != 3 or phi_coords.shape[1] != 2 or phi_coords.shape[2] < 1:
        raise ValueError(f"phi_coords must have shape (N, 2, W), got {phi_coords.shape}")
    if cam_h.shape != (phi_coords.shape[0],):
        raise ValueError(f"cam_h must have shape ({phi_coords.shape[0]},) to match phi_coords, got {cam_h.shape}")
    if not np.all(np.isfinite(cam_h) & (cam_h > 0)):
        raise ValueError(f"cam_h must be finite and positive, got {cam_h.tolist()}")
    return phi_coords, cam_h


def check_poses(poses: np.ndarray, n_frames: int) -> np.ndarray:
    """Validate a stack of rigid camera-to-world poses ``(N, 4, 4)``."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (n_frames, 4, 4):
        raise ValueError(f"poses must have shape ({n_frames}, 4, 4) to match phi_coords, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses contain non-finite values")
    rotations = poses[:, :3, :3]
    error = np.abs(rotations @ np.swapaxes(rotations, 1, 2) - np.eye(3)).max(axis=(1, 2))
    if np.any(error > 1e-3):
        raise ValueError(f"poses must be rigid: frame {int(np.argmax(error))} has a non-orthonormal rotation")
    return poses


def floor_distances(phi_floor: np.ndarray, cam_h: np.ndarray | float) -> np.ndarray:
    """Horizontal distances ``(..., W)`` from the camera to the floor points of boundaries ``phi_floor``
    ``(..., W)`` (``cam_h / tan(phi)``, one ``cam_h`` per leading index or one for all); NaN where the boundary
    is at or above the horizon and cannot be lifted."""
    phi_floor = np.asarray(phi_floor, dtype=np.float64)
    cam_h = np.asarray(cam_h, dtype=np.float64)[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(phi_floor > 0, cam_h / np.tan(phi_floor), np.nan)


def column_ceiling_heights(phi_coords: np.ndarray, cam_h: np.ndarray) -> np.ndarray:
    """Per frame and column ``(N, W)``: the distance from the camera up to the ceiling that the column's two
    boundaries ``(N, 2, W)`` imply, ``cam_h * tan(-phi_ceiling) / tan(phi_floor)`` (the ceiling point above the
    lifted floor point); NaN where a boundary is on the wrong side of the horizon."""
    phi_c, phi_f = phi_coords[:, CEILING], phi_coords[:, FLOOR]
    with np.errstate(invalid="ignore", divide="ignore"):
        heights = np.asarray(cam_h, dtype=np.float64)[:, None] * np.tan(-phi_c) / np.tan(phi_f)
    return np.where((phi_c < 0) & (phi_f > 0), heights, np.nan)


def ceiling_heights(phi_coords: np.ndarray, cam_h: np.ndarray) -> np.ndarray:
    """Per-frame distance from camera to ceiling, ``(N,)``, in the units of ``cam_h``: the mean over the frame's
    columns of :func:`column_ceiling_heights` (the 360-MLC supplementary's ``h_c``); NaN for a frame with no
    column where both boundaries are valid.
    """
    phi_coords, cam_h = check_boundaries(phi_coords, cam_h)
    heights = column_ceiling_heights(phi_coords, cam_h)
    count = np.isfinite(heights).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.nansum(heights, axis=1) / count, np.nan)


def lift_boundaries(phi_coords: np.ndarray, cam_h: np.ndarray) -> np.ndarray:
    """Lift boundaries ``(N, 2, W)`` to 3D points ``(N, 2, W, 3)`` in each camera's frame.

    Floor point = bearing * (cam_h / bearing_y); ceiling point = bearing * (-h_c / bearing_y)
    with the frame's ceiling height of :func:`ceiling_heights`. A floor boundary at or above
    the horizon, a ceiling boundary at or below it, or NaN input gives a NaN point.
    """
    phi_coords, cam_h = check_boundaries(phi_coords, cam_h)
    theta = column_longitudes(phi_coords.shape[2])
    rays = bearings(theta, phi_coords)  # (N, 2, W, 3)
    plane_y = np.stack([-ceiling_heights(phi_coords, cam_h), cam_h], axis=1)  # (N, 2)
    liftable = np.stack([phi_coords[:, CEILING] < 0, phi_coords[:, FLOOR] > 0], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(liftable, plane_y[:, :, None] / rays[..., 1], np.nan)
    return rays * scale[..., None]


def boundaries_to_world(phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray) -> np.ndarray:
    """Lift boundaries ``(N, 2, W)`` and move them to world coordinates: ``(N, 2, W, 3)``."""
    return points_to_world(lift_boundaries(phi_coords, cam_h), poses)


def points_to_world(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Move lifted boundary points ``(N, 2, W, 3)``, each frame's in its camera frame, to world coordinates."""
    poses = check_poses(poses, points.shape[0])
    n, _, width, _ = points.shape
    world = points.reshape(n, 2 * width, 3) @ np.swapaxes(poses[:, :3, :3], 1, 2) + poses[:, None, :3, 3]
    return world.reshape(n, 2, width, 3)


def reproject(points_world: np.ndarray, pose: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Re-project world points ``(..., 3)`` into a frame with camera-to-world ``pose``.

    Returns the nearest column (int64, wrapping at the seam; -1 for NaN points) and the
    latitude ``phi`` (radians; NaN for NaN points), both of shape ``(...)``.
    """
    points_cam = transform_points(points_world, invert_pose(pose))
    theta, phi = spherical(points_cam)
    valid = np.isfinite(phi) & np.isfinite(theta)
    cols = np.where(valid, longitude_to_column(np.where(valid, theta, 0.0), width), -1)
    return cols, np.where(valid, phi, np.nan)


def wall_distances(origin: np.ndarray, directions: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """How far each ray from ``origin`` ``(2,)`` along unit ``directions`` ``(R, 2)`` runs before it meets a wall
    of the polygon ``ring`` ``(K, 2)``; NaN for a ray that meets none."""
    starts, ends = ring, np.roll(ring, -1, axis=0)
    edges = ends - starts  # (K, 2)
    to_start = starts - origin  # (K, 2)

    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    denominator = cross(directions[:, None, :], edges[None])  # (R, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        along = cross(to_start[None], edges[None]) / denominator
        on_edge = cross(to_start[None], directions[:, None, :]) / denominator
    hit = (along > 1e-9) & (on_edge >= 0) & (on_edge <= 1)
    nearest = np.where(hit, along, np.inf).min(axis=1)
    return np.where(np.isfinite(nearest), nearest, np.nan)


def longitude_wall_distances(pose: np.ndarray, theta: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Per longitude ``theta`` ``(R,)`` of the camera at ``pose``, the horizontal distance along its ray to the walls
    ``ring`` ``(K, 2)`` (world ``(x, z)``); NaN where the ray meets none."""
    return wall_distances(pose[[0, 2], 3], horizontal_directions(pose, theta), ring)


def horizontal_directions(pose: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The world ``(x, z)`` unit directions ``(R, 2)`` of the horizontal rays at longitudes ``theta`` ``(R,)`` of the
    camera at ``pose``."""
    bearings = np.stack([np.sin(theta), np.zeros(len(theta)), np.cos(theta)], axis=1)  # camera frame, horizontal
    directions = (bearings @ pose[:3, :3].T)[:, [0, 2]]
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)
