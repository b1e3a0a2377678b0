"""What a real capture does to a room's frames after they are taken: a residual tilt in the images,
and pose and camera-height errors in what the capture pipeline writes.

The images and labels of :mod:`mlc.synth.generate` are exact; a user's are not. A gravity
alignment that is off by a degree or two leaves each panorama slightly tilted (the pose says it is
upright, the label is the upright room's: :func:`tilt_panorama`). SLAM drifts: each step's
measured displacement turns with the heading error accumulated so far and has its own error, so
the written trajectory wanders away from the true one with the distance walked
(:func:`drifted_trajectory`). A camera height fitted to the floor plane is off by a few percent.
"""

from __future__ import annotations

import cv2
import numpy as np

from mlc.geometry import column_longitudes, latitude_rows, longitude_columns, row_latitudes


def tilt_rotation(pitch_rad: float, roll_rad: float) -> np.ndarray:
    """The camera-frame rotation of a residual tilt: ``pitch`` about the camera's x axis, then ``roll`` about its z
    axis (the forward, yaw-0 direction)."""
    cp, sp, cr, sr = np.cos(pitch_rad), np.sin(pitch_rad), np.cos(roll_rad), np.sin(roll_rad)
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return roll @ pitch


def tilt_panorama(image: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The equirectangular ``image`` (H, 2H, C) as a camera tilted by ``rotation`` (camera frame, from
    :func:`tilt_rotation`) would have taken it: each output pixel's bearing, rotated into the upright
    camera, is sampled from ``image`` (bilinear, wrapping at the seam)."""
    height, width = image.shape[:2]
    theta, phi = column_longitudes(width), row_latitudes(height)[:, None]
    # The rotated bearing of pixel (phi, theta) is cos(phi) times the rotated horizontal direction
    # of its column plus sin(phi) times the rotated y axis: outer products, no (H, W, 3) arrays.
    rotation = np.asarray(rotation, dtype=np.float64)
    horizontal = rotation[:, [0, 2]] @ np.stack([np.sin(theta), np.cos(theta)])  # (3, W)
    x, y, z = (np.cos(phi) * horizontal[i] + np.sin(phi) * rotation[i, 1] for i in range(3))
    columns = longitude_columns(np.arctan2(x, z), width).astype(np.float32)
    rows = latitude_rows(np.arcsin(np.clip(y, -1.0, 1.0)), height).astype(np.float32)
    # One column of the other edge on each side, so that bilinear sampling wraps at the seam.
    padded = np.concatenate([image[:, -1:], image, image[:, :1]], axis=1)
    return cv2.remap(padded, columns + 1.0, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def drifted_trajectory(
    positions_xz: np.ndarray, drift: float, drift_deg_per_m: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The positions ``(N, 2)`` and yaw errors ``(N,)`` (radians) a drifting odometry writes for a
    trajectory through ``positions_xz`` (in frame order; the first frame is exact).

    Each step's heading error grows by a normal draw of ``drift_deg_per_m`` degrees times the step's
    length, and the step is measured turned by the error so far, with a normal error of ``drift``
    times its length along each axis: the error of the written trajectory grows as it goes."""
    positions_xz = np.asarray(positions_xz, dtype=np.float64)
    written = positions_xz.copy()
    yaw_error = np.zeros(len(positions_xz))
    for t in range(1, len(positions_xz)):
        step = positions_xz[t] - positions_xz[t - 1]
        length = float(np.linalg.norm(step))
        yaw_error[t] = yaw_error[t - 1] + rng.normal(0.0, np.radians(drift_deg_per_m) * length)
        # A yaw turns (x, z) by the rotation of mlc.geometry.yaw_rotation seen from above.
        c, s = np.cos(yaw_error[t]), np.sin(yaw_error[t])
        turned = np.array([c * step[0] + s * step[1], -s * step[0] + c * step[1]])
        written[t] = written[t - 1] + turned + rng.normal(0.0, drift * length, 2)
    return written, yaw_error
