"""Layout metrics against ground truth: 2D and 3D IoU, depth RMSE and delta_1.

From dense boundaries ``(2, W)``: the floor boundary gives the floor polygon (each column's
floor point at horizontal distance ``cam_h / tan(phi_floor)``), the ceiling boundary the room
height (``cam_h`` plus the frame's ceiling height of :func:`mlc.geometry.ceiling_heights`).
Depth is rendered per pixel (H = W / 2 rows) from that 3D layout, as HorizonNet's general
evaluation does with a camera height of 1.6 m by default.

A predicted floor boundary that cannot make a polygon (a point at or above the horizon, NaN, or
a self-intersecting outline) scores IoU 0 and is flagged ``invalid``; its depth is computed with
the unusable columns' walls placed at ``MAX_DEPTH_FACTOR * cam_h``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from mlc.geometry import FLOOR, ceiling_heights, column_longitudes, floor_distances, row_latitudes

DELTA_1_THRESHOLD = 1.25
MAX_DEPTH_FACTOR = 50.0


@dataclass(frozen=True)
class LayoutScores:
    iou_2d: float
    iou_3d: float
    rmse: float
    delta_1: float
    invalid: bool  # the predicted floor boundary did not make a valid polygon

    def as_dict(self) -> dict[str, float]:
        return {"iou_2d": self.iou_2d, "iou_3d": self.iou_3d, "rmse": self.rmse, "delta_1": self.delta_1}


def floor_polygon(phi: np.ndarray, cam_h: float) -> shapely.Polygon | None:
    """The floor outline in the camera's top view (x, z), or None if it is not a valid polygon."""
    distance = floor_distances(np.asarray(phi)[FLOOR], cam_h)
    if not np.all(np.isfinite(distance)):
        return None
    theta = column_longitudes(len(distance))
    polygon = shapely.Polygon(np.stack([distance * np.sin(theta), distance * np.cos(theta)], axis=1))
    return polygon if polygon.is_valid and polygon.area > 0 else None


def room_height(phi: np.ndarray, cam_h: float) -> float:
    """Floor-to-ceiling height implied by a boundary pair (camera height + ceiling distance)."""
    return float(cam_h + ceiling_heights(np.asarray(phi, dtype=np.float64)[None], np.array([cam_h]))[0])


def layout_depth(phi: np.ndarray, cam_h: float) -> np.ndarray:
    """Per-pixel depth (W/2, W) of the 3D layout a boundary pair describes."""
    width = phi.shape[1]
    wall = floor_distances(np.asarray(phi)[FLOOR], cam_h)
    wall = np.where(np.isfinite(wall), np.minimum(wall, MAX_DEPTH_FACTOR * cam_h), MAX_DEPTH_FACTOR * cam_h)
    ceiling_above = room_height(phi, cam_h) - cam_h
    if not np.isfinite(ceiling_above) or ceiling_above <= 0:
        ceiling_above = MAX_DEPTH_FACTOR * cam_h
    latitude = row_latitudes(width // 2)[:, None]
    with np.errstate(divide="ignore"):
        plane = np.where(latitude > 0, cam_h / np.tan(latitude), ceiling_above / np.tan(-latitude))
    return np.minimum(wall[None, :], plane) / np.cos(latitude)


def layout_scores(pred: np.ndarray, gt: np.ndarray, cam_h: float = 1.6) -> LayoutScores:
    """All metrics of one predicted boundary pair ``(2, W)`` against the ground truth ``(2, W)``."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2 or pred.shape[0] != 2:
        raise ValueError(f"pred and gt must both have shape (2, W), got {pred.shape} and {gt.shape}")
    gt_polygon = floor_polygon(gt, cam_h)
    if gt_polygon is None:
        raise ValueError("the ground-truth floor boundary does not make a valid polygon")
    pred_polygon = floor_polygon(pred, cam_h)
    if pred_polygon is None:
        iou_2d = iou_3d = 0.0
    else:
        intersection = pred_polygon.intersection(gt_polygon).area
        iou_2d = intersection / (pred_polygon.area + gt_polygon.area - intersection)
        h_pred, h_gt = room_height(pred, cam_h), room_height(gt, cam_h)
        if not np.isfinite(h_pred):
            iou_3d = 0.0
        else:
            volume = intersection * min(h_pred, h_gt)
            iou_3d = volume / (pred_polygon.area * h_pred + gt_polygon.area * h_gt - volume)
    depth_pred, depth_gt = layout_depth(pred, cam_h), layout_depth(gt, cam_h)
    rmse = float(np.sqrt(np.mean((depth_pred - depth_gt) ** 2)))
    delta_1 = float(np.mean(np.maximum(depth_pred / depth_gt, depth_gt / depth_pred) < DELTA_1_THRESHOLD))
    return LayoutScores(
        iou_2d=float(iou_2d), iou_3d=float(iou_3d), rmse=rmse, delta_1=delta_1, invalid=pred_polygon is None
    )


# The ground-truth metrics of a layout, in this order everywhere (tables, summaries, reports).
GT_METRICS: tuple[str, ...] = ("iou_2d", "iou_3d", "rmse", "delta_1")


def layout_metrics(pred: np.ndarray, gt: np.ndarray, cam_h: float = 1.6) -> dict[str, float]:
    """``{"iou_2d", "iou_3d", "rmse", "delta_1"}`` of a prediction ``(2, W)`` against ground truth ``(2, W)``.

    IoUs and delta_1 are fractions in [0, 1]; RMSE is in the units of ``cam_h`` (metres).
    """
    return layout_scores(pred, gt, cam_h).as_dict()
