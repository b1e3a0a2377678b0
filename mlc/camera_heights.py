"""Camera heights by multi-view consistency: each frame's height chosen so that its floor boundary lands on the
walls the other frames see (architecture section 10).

A written camera height (a floor-plane fit) is a few percent off, and a frame's lifted floor boundary scales with
it about its camera. With metric translations the frames stand at known places, so only the right heights make
their floors agree: a frame's floor points, re-projected into another frame, lie at the distance that frame's
own floor boundary gives in that direction. :func:`consistent_heights` chooses, frame after frame, the factor on
its height that minimises the squared log ratio of those distances (capped, so that a wall one frame sees and
another does not costs little), plus a pull toward the written height that keeps a room whose boundaries
disagree among themselves (a model that does not know the room) near what was written.
"""

from __future__ import annotations

import warnings

import numpy as np

from mlc.geometry import (
    FLOOR,
    column_longitudes,
    floor_distances,
    horizontal_directions,
    invert_pose,
    longitude_to_column,
)
from mlc.scenes.mvl import Room

# Factors on a written height searched (written heights are a few percent off): 2.5% apart, then 0.25% apart
# around the best.
COARSE_FACTORS = np.exp(np.linspace(np.log(0.8), np.log(1.25), 19))
FINE_FACTORS = np.exp(np.linspace(-0.025, 0.025, 21))
# Every COLUMN_STEP-th column of a frame is lifted: its floor boundary is smooth along the image.
COLUMN_STEP = 8
# A point farther than this log ratio from another frame's wall is a wall that frame does not see.
MISS_CAP = 0.1
# The weight of the squared log ratio to the written height, against the mean capped squared residual: chosen
# on the dev seeds (docs/experiments/capture.md, camera heights).
WRITTEN_PULL = 0.5
SWEEPS = 3


def floor_rays(phi: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of one frame's boundaries ``(2, W)``: the world ``(x, z)`` direction ``(W, 2)`` of its ray and the
    horizontal distance to its floor boundary per unit of camera height ``(W,)`` (NaN at or above the horizon)."""
    return horizontal_directions(pose, column_longitudes(phi.shape[-1])), floor_distances(phi[FLOOR], 1.0)


def floor_misses(points: np.ndarray, phi: np.ndarray, pose: np.ndarray, cam_h: float) -> np.ndarray:
    """For world ``(x, z)`` points ``(..., 2)``: the squared log ratio of their distance from the camera at ``pose``
    to the distance of its floor boundary ``phi`` ``(2, W)`` in their direction, capped at ``MISS_CAP`` squared; NaN
    where it has no floor boundary."""
    to_camera = invert_pose(pose)
    x = to_camera[0, 0] * points[..., 0] + to_camera[0, 2] * points[..., 1] + to_camera[0, 3]
    z = to_camera[2, 0] * points[..., 0] + to_camera[2, 2] * points[..., 1] + to_camera[2, 3]
    floor = phi[FLOOR][longitude_to_column(np.arctan2(x, z), phi.shape[-1])]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.log(np.hypot(x, z) * np.tan(floor) / cam_h)
    return np.where(floor > 0, np.minimum(ratio**2, MISS_CAP**2), np.nan)


def frame_cost(
    i: int, factors: np.ndarray, phi_coords: np.ndarray, poses: np.ndarray, heights: np.ndarray, written: float
) -> np.ndarray:
    """For frame ``i`` and each factor ``(F,)`` on its current height: the mean over the other frames of its lifted
    floor points' mean capped miss there (:func:`floor_misses`), plus the pull toward its ``written`` height;
    infinite where no other frame sees any of its points."""
    directions, per_height = (values[::COLUMN_STEP] for values in floor_rays(phi_coords[i], poses[i]))
    lengths = factors[:, None] * heights[i] * per_height[None]  # (F, C)
    points = poses[i][[0, 2], 3] + lengths[..., None] * directions[None]  # (F, C, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a frame that sees none of these points: NaN
        miss = np.nanmean(
            [
                np.nanmean(floor_misses(points, phi_coords[j], poses[j], heights[j]), axis=1)
                for j in range(len(heights))
                if j != i
            ],
            axis=0,
        )
    pull = WRITTEN_PULL * np.log(factors * heights[i] / written) ** 2
    return np.where(np.isfinite(miss), miss, np.inf) + pull


def consistent_heights(phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray) -> np.ndarray:
    """The camera heights ``(N,)`` at which the frames' floor boundaries ``(N, 2, W)`` agree best, starting from the
    written ``cam_h`` ``(N,)`` with metric ``poses`` ``(N, 4, 4)``: each frame in turn takes the factor (0.8 to
    1.25) that minimises :func:`frame_cost`, the others held, three times over. A room of one frame keeps its
    written height."""
    written = np.asarray(cam_h, dtype=np.float64)
    heights = written.copy()
    phi_coords = np.asarray(phi_coords, dtype=np.float64)
    if len(heights) < 2:
        return heights
    for _ in range(SWEEPS):
        for i in range(len(heights)):
            coarse = frame_cost(i, COARSE_FACTORS, phi_coords, poses, heights, written[i])
            if not np.isfinite(coarse).any():
                continue
            fine = COARSE_FACTORS[np.argmin(coarse)] * FINE_FACTORS
            heights[i] *= fine[np.argmin(frame_cost(i, fine, phi_coords, poses, heights, written[i]))]
    return heights


def with_consistent_heights(room: Room, phi_coords: np.ndarray) -> Room:
    """``room`` with the camera heights its files give re-estimated from its frames' boundaries ``(N, 2, W)``
    (:func:`consistent_heights`); as it is when they give none (up to scale: stand-ins that its scale follows)."""
    if not room.cam_h_given:
        return room
    return room.with_cam_h(consistent_heights(phi_coords, room.poses, room.cam_h))
