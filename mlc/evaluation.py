"""Evaluation of a layout model on a split: GT metrics where labels exist, H_MLC over rooms."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mlc.entropy import h_mlc
from mlc.inference import room_predictions
from mlc.metrics import GT_METRICS, layout_scores
from mlc.models.horizonnet import HorizonNet
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.ray_casting import RayCastingConfig
from mlc.scenes.files import read_label
from mlc.scenes.mvl import Room


@dataclass
class Evaluation:
    """Mean GT metrics over labelled frames (IoUs, delta_1 in [0, 1], RMSE in metres), mean H_MLC over rooms."""

    iou_2d: float
    iou_3d: float
    rmse: float
    delta_1: float
    h_mlc: float
    frames: int  # labelled frames scored
    rooms: int
    invalid_predictions: int
    per_room: dict[str, dict] = field(default_factory=dict)

    def summary(self) -> dict:
        keys = (*GT_METRICS, "h_mlc", "frames", "rooms", "invalid_predictions")
        return {key: getattr(self, key) for key in keys}

    def labelled_metrics(self) -> dict[str, float]:
        """The GT metrics; none when no frame had a label."""
        return {key: getattr(self, key) for key in GT_METRICS} if self.frames else {}


def score_predictions(rooms: dict[str, Room], predictions: dict[str, np.ndarray]) -> Evaluation:
    """Score given predictions (per room, (N, 2, W)) against the rooms' labels."""
    metrics: list[dict] = []
    per_room: dict[str, dict] = {}
    invalid = 0
    for name, room in rooms.items():
        phi = predictions[name]
        room_metrics = []
        for frame, pred in zip(room.frames, phi):
            if frame.label_path is None:
                continue
            scores = layout_scores(pred, read_label(frame.label_path, frame.width), frame.cam_h)
            invalid += scores.invalid
            room_metrics.append(scores.as_dict())
        per_room[name] = {"h_mlc": h_mlc(phi, room.poses, room.cam_h), **_mean(room_metrics)}
        metrics.extend(room_metrics)
    return Evaluation(
        **_mean(metrics),
        h_mlc=float(np.mean([r["h_mlc"] for r in per_room.values()])) if per_room else float("nan"),
        frames=len(metrics),
        rooms=len(rooms),
        invalid_predictions=invalid,
        per_room=per_room,
    )


def score_pseudo_labels(
    rooms: dict[str, Room],
    predictions: dict[str, np.ndarray],
    aggregate: str,
    ray_casting: RayCastingConfig = RayCastingConfig(),
    distance_power: float = 0.0,
) -> Evaluation:
    """Score the multi-view pseudo-labels (``aggregate``; ``ray_casting`` its settings, ``distance_power`` its
    votes' weighting) that ``predictions`` give, fused with each room's written poses and camera heights, against
    the rooms' labels."""
    labels = {
        name: multiview_pseudo_labels(
            predictions[name], room.poses, room.cam_h, aggregate, ray_casting=ray_casting, distance_power=distance_power
        ).phi
        for name, room in rooms.items()
    }
    return score_predictions(rooms, labels)


def _mean(metrics: list[dict]) -> dict[str, float]:
    return {key: float(np.mean([m[key] for m in metrics])) if metrics else float("nan") for key in GT_METRICS}


def evaluate_rooms(
    model: HorizonNet, rooms: dict[str, Room], batch_size: int = 8, progress: Callable[[int], None] | None = None
) -> Evaluation:
    """Predict every frame of ``rooms`` with ``model`` and score the predictions (``progress(n)``: n more frames
    predicted)."""
    return score_predictions(rooms, room_predictions(model, rooms, batch_size, progress))
