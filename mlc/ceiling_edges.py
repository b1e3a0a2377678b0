"""Room heights from the panoramas themselves: the height at which the line where the ceiling meets the
room's walls falls on an edge of every image that sees it (architecture section 10).

The model's ceiling boundary carries the heights of the rooms it was trained on (the shipped model puts the
target domain's ceilings 0.6-1.0 m too high), and fine-tuning on floor consensus does not correct it. The
images do not share that bias: given the walls and a candidate height, the ceiling's line projects into each
panorama at known rows, and at the true height it runs along the edge between wall and ceiling in every
frame at once, whatever the frames' distances to the walls; a wrong height misses it in all but a frame's
one distance. Candidates are scored by the image gradient across the projected line, each column weighted
alike (its strongest candidate counts one), each frame alike, and the best is taken.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mlc.geometry import column_longitudes, latitude_rows, longitude_wall_distances

# Panoramas wider than this are reduced to it before their edges are taken: the edge is found to a
# fraction of a pixel of this width, well under a centimetre at room distances.
EDGE_WIDTH = 512
# Gaussian smoothing (pixels at EDGE_WIDTH) before the gradient: wide enough that fine texture on
# walls and ceilings does not outweigh the wall-ceiling edge, chosen on the dev seeds.
EDGE_BLUR = 1.0
# Every COLUMN_STEP-th column scores: the ceiling line is smooth along the image.
COLUMN_STEP = 4
# Room heights searched, in units of the median camera height: first on a coarse grid, then finely
# around its best.
HEIGHT_RANGE = (1.05, 3.5)
COARSE_STEP, FINE_STEP = 0.02, 0.002
# The best candidate must score this many times the mean candidate to be taken: the images of every dev room
# give 1.2-16 (seeds 0-1, one frame or six), noise 1.03-1.15; below it the edges do not say.
MIN_PROMINENCE = 1.2


@dataclass(frozen=True)
class EdgeMap:
    """A panorama's colour gradients in its upper half (where ceilings are): per pixel the sums over its channels
    of ``gx²``, ``gx·gy`` and ``gy²``, ``(rows / 2, width, 3)``; ``rows``: the whole image's."""

    tensor: np.ndarray
    rows: int

    @property
    def width(self) -> int:
        return self.tensor.shape[1]


def edge_map(rgb: np.ndarray) -> EdgeMap:
    """The :class:`EdgeMap` of an equirectangular RGB panorama ``(H, W, 3)``."""
    image = np.asarray(rgb)
    if image.shape[1] > EDGE_WIDTH:
        image = cv2.resize(image, (EDGE_WIDTH, EDGE_WIDTH // 2), interpolation=cv2.INTER_AREA)
    rows = image.shape[0]
    upper = cv2.GaussianBlur(np.ascontiguousarray(image[: rows // 2 + 2]), (0, 0), EDGE_BLUR)
    gx = cv2.Sobel(upper, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)[: rows // 2]
    gy = cv2.Sobel(upper, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)[: rows // 2]

    def channel_sum(product: np.ndarray) -> np.ndarray:
        return cv2.transform(product, np.ones((1, 3), np.float32))

    products = (cv2.multiply(gx, gx), cv2.multiply(gx, gy), cv2.multiply(gy, gy))
    return EdgeMap(tensor=np.stack([channel_sum(product) for product in products], axis=-1), rows=rows)


def edge_strength(edges: EdgeMap, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """The image gradient across the curves of fractional ``rows`` ``(C, K)`` at ``columns`` ``(K,)`` (each curve a
    candidate ceiling line), bilinear in rows; 0 outside the upper half or where ``rows`` is NaN."""
    valid = np.isfinite(rows) & (rows >= 0) & (rows <= edges.tensor.shape[0] - 2)
    rows = np.where(valid, rows, 0.0)
    top = np.floor(rows).astype(np.intp)
    weight = (rows - top)[..., None]
    xx, xy, yy = np.moveaxis(edges.tensor[top, columns] * (1 - weight) + edges.tensor[top + 1, columns] * weight, -1, 0)
    # The curve's slope in pixels per pixel: the gradient across it is the component along its normal.
    slope = np.gradient(rows, axis=1) / COLUMN_STEP if rows.shape[1] > 1 else np.zeros_like(rows)
    across = (yy - 2 * slope * xy + slope**2 * xx) / (1 + slope**2)
    return np.where(valid, np.sqrt(np.maximum(across, 0.0)), 0.0)


def sightlines(edges: EdgeMap, pose: np.ndarray, ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The columns of a frame that score (every ``COLUMN_STEP``-th whose ray meets a wall of ``ring``) and their
    horizontal distances to the wall."""
    columns = np.arange(0, edges.width, COLUMN_STEP)
    distance = longitude_wall_distances(pose, column_longitudes(edges.width)[columns], ring)
    seen = np.isfinite(distance)
    return columns[seen], distance[seen]


def height_scores(
    edges: Sequence[EdgeMap], cam_h: np.ndarray, lines: Sequence[tuple[np.ndarray, np.ndarray]], heights: np.ndarray
) -> np.ndarray:
    """How well each candidate floor-to-ceiling height ``(C,)`` puts the ceiling's line along the walls on the
    frames' image edges (``lines``: each frame's :func:`sightlines`): per frame the mean over its columns of the
    edge strength there over the column's strongest, over its mean across candidates; the mean over the frames
    whose columns meet a wall (zeros when none does)."""
    total, frames = np.zeros(len(heights)), 0
    for frame_edges, h, (columns, distance) in zip(edges, cam_h, lines):
        if not len(columns):
            continue
        above = heights[:, None] - h
        with np.errstate(invalid="ignore", divide="ignore"):
            latitude = np.where(above > 0, -np.arctan(above / distance[None]), np.nan)
        strength = edge_strength(frame_edges, latitude_rows(latitude, frame_edges.rows), columns)
        strongest = strength.max(axis=0, keepdims=True)
        per_column = np.divide(strength, strongest, out=np.zeros_like(strength), where=strongest > 0)
        profile = per_column.mean(axis=1)
        if profile.mean() > 0:
            total += profile / profile.mean()
            frames += 1
    return total / max(frames, 1)


def height_from_edges(edges: Sequence[EdgeMap], poses: np.ndarray, cam_h: np.ndarray, ring: np.ndarray) -> float:
    """The room's floor-to-ceiling height at which the ceiling's line along the walls ``ring`` ``(K, 2)`` best
    follows the edges of its frames' panoramas (``edges``, with their poses ``(N, 4, 4)`` and camera heights
    ``(N,)``), searched between 1.05 and 3.5 camera heights; NaN when no column meets a wall or no candidate
    stands out (:data:`MIN_PROMINENCE`)."""
    if len(ring) < 3 or not len(edges):
        return float("nan")
    lines = [sightlines(frame_edges, pose, ring) for frame_edges, pose in zip(edges, poses)]
    unit = float(np.median(cam_h))
    coarse = np.arange(HEIGHT_RANGE[0], HEIGHT_RANGE[1], COARSE_STEP) * unit
    scores = height_scores(edges, cam_h, lines, coarse)
    if scores.max() < MIN_PROMINENCE:
        return float("nan")
    best = coarse[np.argmax(scores)]
    fine = best + np.arange(-COARSE_STEP, COARSE_STEP + FINE_STEP / 2, FINE_STEP) * unit
    return float(fine[np.argmax(height_scores(edges, cam_h, lines, fine))])
