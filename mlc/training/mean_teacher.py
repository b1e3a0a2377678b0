"""The SSLayout360 baseline: a mean teacher on unlabelled panoramas (optionally with source labels).

Student and teacher are the same HorizonNet; the teacher's weights are the exponential moving
average of the student's (``t <- decay * t + (1 - decay) * s`` after every step, decay 0.999).
On each unlabelled target image both see the same geometric augmentation (flip, rotation); the
student sees a photometric perturbation of it (gamma, sensor noise) and is pulled towards the
teacher's boundaries on the image as it is with an L1 consistency loss. SSLayout360-ST uses no labels;
SSLayout360 adds the supervised L1 loss on labelled source frames, one source batch per target
batch. Selection is the same as 360-MLC's: the epoch with the lowest H_MLC on the training rooms.

Batch norm keeps the pre-trained statistics in both networks (``freeze_batch_norm``), measured on
dev seed 0 (docs/experiments/selection-parts.md, part mean_teacher_rates): statistics re-estimated on the adapted rooms'
images alone, without a weight update, cost 0.9 (40 rooms x 6 views) and 2.9 (16 x 24) points of
held-out 2D IoU, and the consistency loss never won them back (360-MLC's fine-tune keeps its
re-estimated ones: frozen, its dense run averaged 2 points less). Perturbing both views and copying
the student's statistics, of noisy images, cost another 2.5.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import DataLoader

from mlc.models.horizonnet import HorizonNet
from mlc.scenes.dataset import Augmentation, LayoutDataset, LayoutSample
from mlc.scenes.mvl import Room
from mlc.selection import DEFAULT_SELECTION
from mlc.training import Optimiser, plain_data
from mlc.training.self_training import (
    EpochScore,
    SelfTrainingRecord,
    checkpoint_epoch,
    cycled_source_batches,
    select_epoch,
    source_loss,
)


@dataclass(frozen=True)
class MeanTeacherConfig:
    epochs: int = 10
    batch_size: int = 5
    lr: float = 5e-5
    lr_decay: float = 0.9
    grad_clip_inf_norm: float = 3.0
    ema_decay: float = 0.999
    consistency_weight: float = 1.0
    noise_std: float = 0.02  # sensor noise of the student's view, in [0, 1] image units
    gamma_range: tuple[float, float] = (0.8, 1.25)  # of the student's view
    selection: str = DEFAULT_SELECTION  # the label-free score that selects the epoch (mlc.selection)
    seed: int = 0
    augmentation: Augmentation = field(
        default_factory=lambda: Augmentation(gamma_range=(1.0, 1.0), luminance_range=(1.0, 1.0))
    )

    @property
    def optimiser(self) -> Optimiser:
        return Optimiser(self.lr, self.lr_decay, self.grad_clip_inf_norm)


@torch.no_grad()
def ema_update(teacher: torch.nn.Module, student: torch.nn.Module, decay: float) -> None:
    """``teacher <- decay * teacher + (1 - decay) * student`` for parameters; the teacher's buffers (batch-norm
    statistics) are left as they are."""
    for t, s in zip(teacher.parameters(), student.parameters()):
        t.mul_(decay).add_(s.detach(), alpha=1.0 - decay)


def freeze_batch_norm(model: torch.nn.Module) -> None:
    """Put every batch-norm layer of ``model`` in eval mode: it normalises with, and keeps, its running statistics."""
    for module in model.modules():
        if isinstance(module, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            module.eval()


def photometric(images: torch.Tensor, config: MeanTeacherConfig, generator: torch.Generator) -> torch.Tensor:
    """A random gamma per image and Gaussian noise: a perturbed view with the same geometry."""
    low, high = config.gamma_range
    gamma = low + (high - low) * torch.rand(images.shape[0], 1, 1, 1, generator=generator)
    noise = config.noise_std * torch.randn(images.shape, generator=generator)
    return (images.clamp(min=1e-6) ** gamma.to(images.device) + noise.to(images.device)).clamp(0.0, 1.0)


def mean_teacher_train(
    student: HorizonNet,
    rooms: dict[str, Room],
    out_dir: Path,
    config: MeanTeacherConfig,
    source_samples: list[LayoutSample] | None = None,
    metadata: dict | None = None,
    on_epoch: Callable[[EpochScore], None] | None = None,
) -> SelfTrainingRecord:
    """Train ``student`` (in place) with a mean teacher on the unlabelled frames of ``rooms``.

    ``source_samples``: labelled source frames for the SSLayout360 setting (None: SSLayout360-ST).
    The teacher is what gets checkpointed and scored, as in mean-teacher practice.

    Long because it is one training loop, resume and checkpoints included, read top to bottom."""
    out_dir = Path(out_dir)
    device = next(student.parameters()).device
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    teacher = copy.deepcopy(student)
    for parameter in teacher.parameters():
        parameter.requires_grad_(False)
    height = student.config.input_height
    target = LayoutDataset(
        [LayoutSample(f.image_path) for room in rooms.values() for f in room.frames],
        height,
        config.augmentation,
        seed=config.seed,
    )
    target_loader = DataLoader(
        target, batch_size=config.batch_size, shuffle=True, generator=torch.Generator().manual_seed(config.seed)
    )
    source_batches = (
        cycled_source_batches(source_samples, height, config.batch_size, config.seed + 1) if source_samples else None
    )
    optimizer, scheduler = config.optimiser.build(student.parameters())
    plain_config = plain_data(asdict(config))
    metadata = {**(metadata or {}), "mean_teacher": plain_config}

    epochs = [
        checkpoint_epoch(
            teacher, rooms, out_dir, 0, float("nan"), time.perf_counter(), metadata, on_epoch, config.selection
        )
    ]
    for epoch in range(1, config.epochs + 1):
        start = time.perf_counter()
        target.set_epoch(epoch)
        student.train()
        teacher.train()  # dropout as the student's
        freeze_batch_norm(student)
        freeze_batch_norm(teacher)
        losses = []
        for batch in target_loader:
            images = batch["image"].to(device)
            with torch.no_grad():
                teacher_bon, _ = teacher(images)
            student_bon, _ = student(photometric(images, config, generator))
            loss = config.consistency_weight * (student_bon - teacher_bon).abs().mean()
            if source_batches is not None:
                loss = loss + source_loss(student, source_batches, device)
            losses.append(config.optimiser.step(optimizer, loss, student.parameters()))
            ema_update(teacher, student, config.ema_decay)
        scheduler.step()
        teacher.eval()
        epochs.append(
            checkpoint_epoch(
                teacher, rooms, out_dir, epoch, float(np.mean(losses)), start, metadata, on_epoch, config.selection
            )
        )
    return SelfTrainingRecord(epochs=epochs, selected_epoch=select_epoch(epochs), config=plain_config)
