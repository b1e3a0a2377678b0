"""Upright panoramas: the tilt a capture leaves in a panorama, found from its vertical lines and taken out.

HorizonNet-style models expect the camera's y axis along gravity; a real capture's gravity alignment is off by a
degree or two (architecture section 10). Walls meet in vertical lines, and door frames and furniture add more,
whatever the angle between the walls: each straight segment of the image spans a plane through the camera
centre, and the planes of vertical lines all contain the up direction. So the segments are found in
perspective views of the panorama's sides (:func:`side_views`, where 3D lines stay straight; OpenCV's line
segment detector), the nearly vertical ones kept, and the direction common to their planes solved for by
iteratively reweighted least squares (:func:`vertical_direction`). The panorama is then turned so that
direction is its y axis again (:func:`rotate_panorama`), as the pitch and roll of :func:`tilt_rotation`, which
leaves the yaw, and with it the poses, as they were.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mlc.geometry import column_longitudes, latitude_rows, longitude_columns, row_latitudes, yaw_rotation

# The sides seen: four views of SIDE_FOV_DEG degrees around the horizon, each SIDE_SIZE_SHARE of the panorama's
# height on a side (above 90 degrees they overlap, so a corner at a view's edge is whole in the next).
SIDE_FOV_DEG = 100.0
SIDE_SIZE_SHARE = 0.75
# Segments count from this share of a side's size, and only within this angle of the image's vertical (a tilt of
# a few degrees leans vertical lines by about as much).
MIN_SEGMENT_SHARE = 0.06
MAX_LEAN_DEG = 15.0
# Iteratively reweighted least squares: the Cauchy scale of a segment's plane missing the direction (radians)
# and the rounds.
CAUCHY_RAD = math.radians(0.5)
ROUNDS = 8
# Fewer vertical segments than this and the tilt is not estimated (the panorama is left as it is).
MIN_SEGMENTS = 4
# Nor when the direction they give is this uncertain (its standard error across the weakest axis, degrees): the
# segments of one wall, or of two walls facing each other, leave the up direction free to turn about their
# common normal. Measured on rendered rooms (dev seed 7): such frames of plain source rooms, 5 or 6 segments on
# one side, came out at 2.5-3.8 degrees and were turned by 10-90 degrees; every other frame at 0.9 or less.
MAX_UNCERTAINTY_DEG = 1.0


@dataclass(frozen=True)
class Tilt:
    """A panorama's tilt: ``pitch`` and ``roll`` in degrees (:func:`tilt_rotation`), and the number of vertical
    ``segments`` they rest on (0: not estimated, both 0)."""

    pitch: float
    roll: float
    segments: int

    @property
    def rotation(self) -> np.ndarray:
        return tilt_rotation(math.radians(self.pitch), math.radians(self.roll))


def tilt_rotation(pitch_rad: float, roll_rad: float) -> np.ndarray:
    """The camera-frame rotation of a tilt: ``pitch`` about the camera's x axis, then ``roll`` about its z axis (the
    forward, yaw-0 direction)."""
    cp, sp, cr, sr = np.cos(pitch_rad), np.sin(pitch_rad), np.cos(roll_rad), np.sin(roll_rad)
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return roll @ pitch


def rotate_panorama(image: np.ndarray, rotation: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """The equirectangular ``image`` (H, 2H, C) as seen by a camera turned by ``rotation`` (camera frame): each
    output pixel's bearing ``b`` samples ``image`` at ``rotation @ b`` (an OpenCV ``interpolation``, wrapping at
    the seam). A panorama tilted by ``R`` (:func:`tilt_rotation`) is upright again under ``R.T``."""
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
    return cv2.remap(padded, columns + 1.0, rows, interpolation, borderMode=cv2.BORDER_REPLICATE)


def side_view_rays(size: int, yaw: float, fov_deg: float) -> np.ndarray:
    """The camera-frame bearings ``(size, size, 3)`` (unit) of a perspective view of ``fov_deg`` degrees looking
    horizontally at longitude ``yaw``, pixel centres, image y down as the camera's."""
    focal = (size / 2) / math.tan(math.radians(fov_deg) / 2)
    pixels = np.arange(size) + 0.5 - size / 2
    u, v = np.meshgrid(pixels, pixels)
    rays = np.stack([u / focal, v / focal, np.ones_like(u)], axis=-1)
    rays = rays @ yaw_rotation(yaw).T
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def side_views(gray: np.ndarray) -> list[tuple[np.ndarray, float, float]]:
    """Four perspective views of a grey panorama ``(H, 2H)`` around its horizon: each view's image, its yaw and its
    focal length in pixels."""
    height, width = gray.shape
    size = max(16, int(round(SIDE_SIZE_SHARE * height)))
    focal = (size / 2) / math.tan(math.radians(SIDE_FOV_DEG) / 2)
    padded = np.concatenate([gray[:, -1:], gray, gray[:, :1]], axis=1)  # bilinear sampling wraps at the seam
    views = []
    for yaw in np.arange(4) * (math.pi / 2):
        rays = side_view_rays(size, float(yaw), SIDE_FOV_DEG)
        theta = np.arctan2(rays[..., 0], rays[..., 2])
        phi = np.arcsin(np.clip(rays[..., 1], -1.0, 1.0))
        columns = longitude_columns(theta, width).astype(np.float32) + 1.0
        rows = latitude_rows(phi, height).astype(np.float32)
        views.append((cv2.remap(padded, columns, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), yaw, focal))
    return views


def vertical_segment_planes(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unit normals ``(M, 3)`` (camera frame) of the planes through the camera centre and each nearly vertical
    straight segment of the panorama ``(H, 2H, 3)``, with the segments' lengths ``(M,)`` in view pixels."""
    gray = cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2GRAY)
    detector = cv2.createLineSegmentDetector()
    normals, lengths = [], []
    for view, yaw, focal in side_views(gray):
        found = detector.detect(view)[0]
        if found is None:
            continue
        ends = found.reshape(-1, 2, 2).astype(np.float64)  # (S, 2 ends, (x, y))
        delta = ends[:, 1] - ends[:, 0]
        length = np.hypot(delta[:, 0], delta[:, 1])
        lean = np.degrees(np.arctan2(np.abs(delta[:, 0]), np.abs(delta[:, 1])))
        keep = (length >= MIN_SEGMENT_SHARE * view.shape[0]) & (lean <= MAX_LEAN_DEG)
        if not keep.any():
            continue
        # Half a pixel of LSD's convention moves a vertical segment along itself or sideways: still vertical.
        centred = ends[keep] - view.shape[0] / 2
        rays = np.concatenate([centred / focal, np.ones(centred.shape[:2] + (1,))], axis=-1)
        rays = rays @ yaw_rotation(yaw).T
        normal = np.cross(rays[:, 0], rays[:, 1])
        normals.append(normal / np.linalg.norm(normal, axis=1, keepdims=True))
        lengths.append(length[keep])
    if not normals:
        return np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(normals), np.concatenate(lengths)


def vertical_direction(normals: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, float]:
    """The unit direction ``(3,)`` (its y positive, the camera's down) that the planes of ``normals`` ``(M, 3)``
    most nearly all contain, and its standard error in degrees across its weakest axis: weighted least squares of
    ``normal · direction``, reweighted with a Cauchy loss so that segments that are not vertical in the world (a
    leaning chair back) lose their say. The error is the residuals' variance (each segment's weighed by its
    weight, M - 2 degrees of freedom) over the scatter's second eigenvalue, which is small when the planes share
    one normal as well as the direction."""
    direction = np.array([0.0, 1.0, 0.0])
    for _ in range(ROUNDS):
        miss = normals @ direction
        robust = weights / (1.0 + (miss / CAUCHY_RAD) ** 2)
        values, vectors = np.linalg.eigh((normals * robust[:, None]).T @ normals)
        direction = vectors[:, 0] if vectors[1, 0] > 0 else -vectors[:, 0]
    variance = float(robust @ (normals @ direction) ** 2) / max(len(normals) - 2, 1)
    return direction, math.degrees(math.sqrt(variance / max(float(values[1]), 1e-300)))


def estimate_tilt(rgb: np.ndarray) -> Tilt:
    """The tilt of an equirectangular RGB panorama ``(H, 2H, 3)`` from its vertical lines (pitch and roll 0, with
    no segments, when it has fewer than ``MIN_SEGMENTS`` or they leave the direction more than
    ``MAX_UNCERTAINTY_DEG`` uncertain)."""
    normals, lengths = vertical_segment_planes(rgb)
    if len(normals) < MIN_SEGMENTS:
        return Tilt(0.0, 0.0, 0)
    down, uncertainty = vertical_direction(normals, lengths)
    if uncertainty > MAX_UNCERTAINTY_DEG:
        return Tilt(0.0, 0.0, 0)
    # A panorama tilted by R = roll @ pitch sees the world's down along R.T @ (0, 1, 0)
    # = (sin roll, cos pitch cos roll, -sin pitch cos roll).
    roll = math.asin(float(np.clip(down[0], -1.0, 1.0)))
    pitch = math.atan2(-float(down[2]), float(down[1]))
    return Tilt(math.degrees(pitch), math.degrees(roll), len(normals))


def upright_panorama(rgb: np.ndarray) -> tuple[np.ndarray, Tilt]:
    """The panorama ``(H, 2H, 3)`` turned upright, and the tilt taken out (the image itself when none was found).
    Bicubic: a second resampling blurs less (a tilt of 2 degrees undone with its true rotation keeps 26-39% of
    the tilted image's pixel error against the upright one, against 31-48% bilinear)."""
    tilt = estimate_tilt(rgb)
    if tilt.segments == 0:
        return np.asarray(rgb), tilt
    return rotate_panorama(np.asarray(rgb), tilt.rotation.T, cv2.INTER_CUBIC), tilt
