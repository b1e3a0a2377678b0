"""Floor-plan scores against known rooms: corners, angles, rooms, footprints and heights.

The rules of MonteFloor's evaluator (used by HEAT and RoomFormer), in metres instead of raster pixels:
predicted corners are matched one to one to the true corners (the assignment of least total
distance) and a pair counts when the two lie within ``threshold``; a matched corner's angle counts
when its interior angle (between its two walls) is within ``angle_degrees`` of the true one's.
Precision is over the predicted corners, recall over the true ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.optimize import linear_sum_assignment
from shapely.geometry.polygon import orient

from mlc.walls import overlap


@dataclass(frozen=True)
class Matches:
    """Counts of one room's matched corners (or angles): ``hits`` among ``predicted`` and ``true`` ones."""

    hits: int
    predicted: int
    true: int

    @property
    def precision(self) -> float:
        return self.hits / self.predicted if self.predicted else 0.0

    @property
    def recall(self) -> float:
        return self.hits / self.true if self.true else 0.0

    @property
    def f1(self) -> float:
        total = self.predicted + self.true
        return 2 * self.hits / total if total else 0.0


def counter_clockwise(corners: np.ndarray) -> np.ndarray:
    """``corners`` ``(K, 2)`` of a polygon (closed or not) counter-clockwise and not closed."""
    return np.asarray(orient(shapely.Polygon(corners), 1.0).exterior.coords)[:-1]


def interior_angles(corners: np.ndarray) -> np.ndarray:
    """The interior angle in degrees (0 to 360) at each corner of a counter-clockwise polygon ``(K, 2)``."""
    after, before = np.roll(corners, -1, axis=0) - corners, np.roll(corners, 1, axis=0) - corners
    cross = after[:, 0] * before[:, 1] - after[:, 1] * before[:, 0]
    return np.degrees(np.mod(np.arctan2(cross, np.sum(after * before, axis=1)), 2 * np.pi))


def matched_corners(predicted: np.ndarray, true: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """The pairs (predicted index, true index) of the one-to-one assignment of least total distance whose corners lie
    within ``threshold``."""
    if len(predicted) == 0 or len(true) == 0:
        return []
    distance = np.linalg.norm(predicted[:, None, :] - true[None, :, :], axis=2)
    rows, columns = linear_sum_assignment(np.where(distance <= threshold, distance, 1e6))
    return [(int(r), int(c)) for r, c in zip(rows, columns) if distance[r, c] <= threshold]


def corner_matches(predicted: np.ndarray, true: np.ndarray, threshold: float) -> Matches:
    """How many of ``predicted``'s corners ``(K, 2)`` match ``true``'s ``(T, 2)`` within ``threshold``."""
    return Matches(len(matched_corners(predicted, true, threshold)), len(predicted), len(true))


def angle_matches(predicted: np.ndarray, true: np.ndarray, threshold: float, angle_degrees: float = 5.0) -> Matches:
    """How many matched corners (within ``threshold``) also have their interior angle within ``angle_degrees``; none
    for a prediction that is no polygon."""
    if len(predicted) < 3:
        return Matches(0, len(predicted), len(true))
    predicted, true = counter_clockwise(predicted), counter_clockwise(true)
    ours, theirs = interior_angles(predicted), interior_angles(true)
    pairs = matched_corners(predicted, true, threshold)
    hits = sum(abs(ours[p] - theirs[t]) <= angle_degrees for p, t in pairs)
    return Matches(int(hits), len(predicted), len(true))


def footprint_iou(predicted: np.ndarray, true: np.ndarray) -> float:
    """The 2D IoU of two polygons ``(K, 2)``; 0 for a prediction that is no polygon."""
    if len(predicted) < 3:
        return 0.0
    return float(overlap(shapely.Polygon(predicted).buffer(0), shapely.Polygon(true)))
