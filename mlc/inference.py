"""Running a layout model over frames: boundaries per frame at the image's own width."""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader

from mlc.geometry import resample_columns
from mlc.models.horizonnet import HorizonNet
from mlc.scenes.dataset import LayoutDataset, LayoutSample, model_input
from mlc.scenes.mvl import Frame, Room


def best_device() -> torch.device:
    """A GPU when one exists, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def channels_last(images: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A batch ``(N, 3, H, W)`` on ``device`` in channels-last memory order, which the convolutions take 1.5 times
    faster on the CPU (docs/experiments/pipeline.md, layouts), to within 1e-6 of the same outputs."""
    return images.to(device).contiguous(memory_format=torch.channels_last)


@torch.no_grad()
def predict_boundaries(
    model: HorizonNet, frames: Sequence[Frame], batch_size: int = 8, progress: Callable[[int], None] | None = None
) -> list[np.ndarray]:
    """Predicted ``phi_coords`` (2, W_frame) float32 radians for every frame, in order.

    Images are resized to the model's input; boundaries are resampled back to each frame's width.
    ``progress(n)`` is called after each batch with the number of frames it predicted.
    """
    device = next(model.parameters()).device
    model.eval()
    dataset = LayoutDataset([LayoutSample(frame.image_path) for frame in frames], height=model.config.input_height)
    predictions: list[np.ndarray] = []
    for batch in DataLoader(dataset, batch_size=batch_size):
        bon, _ = model(channels_last(batch["image"], device))
        for phi in bon.float().cpu().numpy():
            frame = frames[len(predictions)]
            predictions.append(resample_columns(phi, frame.width))
        if progress is not None:
            progress(len(bon))
    return predictions


@torch.no_grad()
def predict_panoramas(model: HorizonNet, images: Sequence[np.ndarray], batch_size: int = 8) -> np.ndarray:
    """Predicted ``phi_coords`` (N, 2, W) float32 radians of RGB panoramas ``(H, W, 3)`` uint8 of one size,
    as :func:`predict_boundaries` predicts them from files (resized to the model's input, resampled back to W)."""
    device = next(model.parameters()).device
    model.eval()
    predictions = []
    for start in range(0, len(images), batch_size):
        batch = np.stack(
            [model_input(np.asarray(image), model.config.input_height) for image in images[start : start + batch_size]]
        )
        bon, _ = model(channels_last(torch.from_numpy(batch), device))
        predictions.extend(resample_columns(phi, np.asarray(images[0]).shape[1]) for phi in bon.float().cpu().numpy())
    return np.stack(predictions) if predictions else np.zeros((0, 2, 0), np.float32)


def room_predictions(
    model: HorizonNet, rooms: dict[str, Room], batch_size: int = 8, progress: Callable[[int], None] | None = None
) -> dict[str, np.ndarray]:
    """Predicted boundaries (N, 2, W) of every frame, per room (``progress`` as in :func:`predict_boundaries`)."""
    return {
        name: np.stack(predict_boundaries(model, room.frames, batch_size, progress)) for name, room in rooms.items()
    }
