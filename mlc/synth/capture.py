"""What a real capture does to a room's frames after they are taken: a residual tilt in the images,
and pose and camera-height errors in what the capture pipeline writes.

The images and labels of :mod:`mlc.synth.generate` are exact; a user's are not. A gravity
alignment that is off by a degree or two leaves each panorama slightly tilted (the pose says it is
upright, the label is the upright room's: :func:`mlc.upright.rotate_panorama`). SLAM drifts: each step's
measured displacement turns with the heading error accumulated so far and has its own error, so
the written trajectory wanders away from the true one with the distance walked
(:func:`drifted_trajectory`). A camera height fitted to the floor plane is off by a few percent.
"""

from __future__ import annotations

import numpy as np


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
