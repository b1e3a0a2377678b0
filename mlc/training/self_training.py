"""360-MLC self-training: fine-tune on multi-view pseudo-labels, select the epoch without labels.

1. The pre-trained model predicts every frame of every (unlabelled) training room.
2. Per room, :func:`mlc.pseudo_labels.multiview_pseudo_labels` turns the predictions into
   pseudo-labels and their std.
3. The model is fine-tuned on them with the configured loss: the paper's weighted boundary
   consistency loss (``wbc``) or, the default recipe's (:data:`ADAPT_RECIPE`), plain L1 (``l1``);
   official defaults otherwise: Adam, lr 5e-5 (the recipe's 3e-4), decay 0.9 per epoch, batch 5,
   gradient clipping 3.0 in inf-norm, flip / rotation / gamma augmentation applied to image,
   pseudo-label and std together.
4. After every epoch the checkpoint is saved and scored over the training rooms, from that
   checkpoint's own predictions, with the configured label-free selection score
   (:mod:`mlc.selection`) and with the official H_MLC beside it; the selected epoch is the one
   with the lowest selection score.

No ground truth is read anywhere here: samples carry pseudo-labels only, and scoring uses
poses and predictions. Our std is in radians with no blur, so columns where every view agrees
would get a weight near ``1 / min_std^2``; ``std_floor`` bounds the weights (the official
blur acts as a floor of about 0.03 rad).
"""

from __future__ import annotations

import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Literal, get_args

import numpy as np
import torch
from torch.utils.data import DataLoader

from mlc import recipe
from mlc.atomic import write_bytes_atomic
from mlc.inference import room_predictions
from mlc.losses import DEFAULT_MIN_STD, l1_loss, wbc_loss
from mlc.models.checkpoints import CheckpointError, read_checkpoint, save_checkpoint
from mlc.models.horizonnet import HorizonNet
from mlc.pseudo_labels import Aggregate, check_votes, multiview_pseudo_labels
from mlc.scenes.dataset import Augmentation, LayoutDataset, LayoutSample
from mlc.scenes.mvl import Room
from mlc.selection import (
    DEFAULT_SELECTION,
    SELECTION_SCORES,
    check_selection,
    lowest_score,
    mean_score,
    selection_scores,
)
from mlc.training import Optimiser, plain_data

Loss = Literal["wbc", "l1"]
LOSSES: tuple[str, ...] = get_args(Loss)


@dataclass(frozen=True)
class SelfTrainingConfig:
    """Fine-tuning settings; the defaults are the official 360-MLC ones but for the selection score
    (``DEFAULT_SELECTION``, the one the benchmarks chose; the official H_MLC is ``"official"``)."""

    epochs: int = 10
    batch_size: int = 5
    lr: float = 5e-5
    lr_decay: float = 0.9
    grad_clip_inf_norm: float = 3.0
    min_std: float = DEFAULT_MIN_STD
    std_floor: float = 0.03  # radians; weights are at most 1 / (std_floor + min_std)^2
    aggregate: Aggregate = "median"
    # The pseudo-labels' votes weigh d^-distance_power (mlc.pseudo_labels); 0, every vote alike, is the paper's.
    distance_power: float = 0.0
    loss: Loss = "wbc"
    # Decoupled decay towards the starting weights (L2-SP in AdamW's form): after every step each weight moves
    # lr * anchor_decay of its way back to where the fine-tune started; 0 leaves it free (the paper's).
    anchor_decay: float = 0.0
    selection: str = DEFAULT_SELECTION  # the label-free score that selects the epoch (mlc.selection)
    seed: int = 0
    augmentation: Augmentation = field(default_factory=Augmentation)

    def __post_init__(self) -> None:
        check_selection(self.selection)
        check_votes(self.aggregate, self.distance_power)
        if not (np.isfinite(self.anchor_decay) and 0 <= self.anchor_decay * self.lr < 1):
            raise ValueError(
                f"anchor_decay must be at least 0 and below 1 / lr ({1 / self.lr:g}), got {self.anchor_decay}"
            )

    @property
    def optimiser(self) -> Optimiser:
        # Clipped as the official code does: the WBC weights reach 1 / (std_floor + min_std)^2.
        return Optimiser(self.lr, self.lr_decay, self.grad_clip_inf_norm)


# What the flow (`mlc adapt`) fine-tunes with when not told otherwise: mlc.recipe's measured values, where this
# class's defaults stay the official 360-MLC ones.
ADAPT_RECIPE = SelfTrainingConfig(
    epochs=recipe.ADAPT_EPOCHS,
    batch_size=recipe.ADAPT_BATCH_SIZE,
    lr=recipe.ADAPT_LEARNING_RATE,
    aggregate=recipe.ADAPT_AGGREGATE,
    loss=recipe.ADAPT_LOSS,
    anchor_decay=recipe.ADAPT_ANCHOR_DECAY,
)
ADAPT_LEARNING_RATES: tuple[float, ...] = (ADAPT_RECIPE.lr,)  # one fine-tune; --lr repeated runs several


@dataclass
class RoomPseudoLabels:
    """One room's frames with their pseudo-labels and std, (N, 2, W) radians."""

    room: Room
    phi: np.ndarray
    std: np.ndarray


@dataclass
class EpochScore:
    """One epoch's checkpoint: its mean training loss, and its selection score and official H_MLC
    over the scored rooms (the mean, and per room)."""

    epoch: int
    loss: float
    h_mlc: float
    checkpoint: Path
    seconds: float
    room_h_mlc: dict[str, float] = field(default_factory=dict)
    selection_score: float = float("nan")
    room_selection_score: dict[str, float] = field(default_factory=dict)
    # The boundaries the scores came from, per room: in memory only (never saved), for callers
    # that score the checkpoint in other ways too; empty for an epoch resumed from its file.
    predictions: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)


@dataclass
class SelfTrainingRecord:
    epochs: list[EpochScore]
    selected_epoch: int
    config: dict

    @property
    def selected(self) -> EpochScore:
        return next(e for e in self.epochs if e.epoch == self.selected_epoch)

    @property
    def selection_score(self) -> float:
        """The selected epoch's selection score."""
        return self.selected.selection_score


def dataset_score(selection: str, rooms: dict[str, Room], predictions: dict[str, np.ndarray]) -> float:
    """A dataset's ``selection`` score (:func:`mlc.selection.mean_score`)."""
    return mean_score(SELECTION_SCORES[check_selection(selection)], rooms, predictions)


def predicted_pseudo_labels(
    model: HorizonNet, rooms: dict[str, Room], aggregate: Aggregate = "median", distance_power: float = 0.0
) -> dict[str, RoomPseudoLabels]:
    """Predict every frame and turn each room's predictions into multi-view pseudo-labels (their votes
    weighted by ``distance_power``, :func:`mlc.pseudo_labels.multiview_pseudo_labels`)."""
    labelled = {}
    for name, phi in room_predictions(model, rooms).items():
        room = rooms[name]
        labels = multiview_pseudo_labels(phi, room.poses, room.cam_h, aggregate, distance_power=distance_power)
        labelled[name] = RoomPseudoLabels(room=room, phi=labels.phi, std=labels.std)
    return labelled


def pseudo_label_samples(pseudo: dict[str, RoomPseudoLabels]) -> list[LayoutSample]:
    """Training samples: each frame's image with its pseudo-label and std (no ground truth)."""
    return [
        LayoutSample(image_path=frame.image_path, phi=labels.phi[i], std=labels.std[i])
        for labels in pseudo.values()
        for i, frame in enumerate(labels.room.frames)
    ]


def subsample_frames(rooms: dict[str, Room], fraction: float, seed: int = 0) -> dict[str, Room]:
    """Keep a random ``fraction`` of each room's frames (at least 2, the minimum for consistency)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    rng = np.random.default_rng(seed)
    kept = {}
    for name, room in rooms.items():
        count = min(len(room.frames), max(2, int(np.ceil(fraction * len(room.frames)))))
        chosen = sorted(rng.choice(len(room.frames), size=count, replace=False))
        kept[name] = Room(name=name, frames=tuple(room.frames[i] for i in chosen))
    return kept


def cycled_source_batches(samples: list[LayoutSample], height: int, batch_size: int, seed: int) -> Iterator[dict]:
    """Endless shuffled batches of labelled source frames, for the settings that mix them in 1:1."""
    dataset = LayoutDataset(samples, height, Augmentation(), seed=seed)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(seed))
    epoch = 0
    while True:
        epoch += 1
        dataset.set_epoch(epoch)
        yield from loader


def source_loss(model: HorizonNet, source_batches: Iterator[dict], device: torch.device) -> torch.Tensor:
    """Supervised L1 on the next labelled source batch (the settings that mix source labels in)."""
    labelled = next(source_batches)
    bon, _ = model(labelled["image"].to(device))
    return l1_loss(bon, labelled["phi"].to(device))


def pull_towards(parameters: list[torch.nn.Parameter], anchor: list[torch.Tensor], share: float) -> None:
    """Move every parameter ``share`` of its way back to its ``anchor`` value (in place)."""
    with torch.no_grad():
        for parameter, start in zip(parameters, anchor):
            parameter.lerp_(start, share)


def checkpoint_epoch(
    model: HorizonNet,
    rooms: dict[str, Room],
    out_dir: Path,
    epoch: int,
    loss: float,
    start: float,
    metadata: dict,
    on_epoch: Callable[[EpochScore], None] | None = None,
    selection: str = DEFAULT_SELECTION,
    predictions: dict[str, np.ndarray] | None = None,
) -> EpochScore:
    """Save ``model`` as ``epoch_<k>.pth`` with its ``selection`` score and official H_MLC over
    ``rooms`` (from its own predictions, made here unless given); report it to ``on_epoch``."""
    path = epoch_path(out_dir, epoch)
    if predictions is None:
        with torch.random.fork_rng(
            devices=[]
        ):  # scoring draws loader seeds; training's random stream must not depend on it
            predictions = room_predictions(model, rooms)
    per_room = selection_scores("official", rooms, predictions)
    per_room_selection = per_room if selection == "official" else selection_scores(selection, rooms, predictions)
    scores = {
        "h_mlc": float(np.mean(list(per_room.values()))),
        "room_h_mlc": per_room,
        "selection_score": float(np.mean(list(per_room_selection.values()))),
        "room_selection_score": per_room_selection,
    }
    seconds = time.perf_counter() - start
    save_checkpoint(model, path, {**metadata, "epoch": epoch, "loss": loss, "seconds": seconds, **scores})
    entry = EpochScore(epoch=epoch, loss=loss, checkpoint=path, seconds=seconds, predictions=predictions, **scores)
    if on_epoch is not None:
        on_epoch(entry)
    return entry


def epoch_path(out_dir: Path, epoch: int) -> Path:
    return Path(out_dir) / f"epoch_{epoch:03d}.pth"


def state_path(out_dir: Path, epoch: int) -> Path:
    """Where the optimiser, schedule and random state after ``epoch`` are kept, to resume from there."""
    return Path(out_dir) / f"epoch_{epoch:03d}.state.pt"


def save_training_state(path: Path, optimizer: torch.optim.Optimizer, scheduler, shuffle: torch.Generator) -> None:
    buffer = io.BytesIO()
    torch.save(
        {
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "shuffle": shuffle.get_state(),
            "torch_rng": torch.get_rng_state(),
        },
        buffer,
    )
    write_bytes_atomic(path, buffer.getvalue())


def completed_epochs(out_dir: Path, metadata: dict, epochs: int) -> list[EpochScore]:
    """The epochs ``0..k`` of an earlier, interrupted run of the same settings in ``out_dir`` that can be resumed from.

    An epoch counts when its checkpoint was written (after its training state, both atomically)
    by a run with the same ``metadata``; the run resumes after the last one whose training
    state is there too. Anything else starts from scratch.
    """
    done: list[EpochScore] = []
    for epoch in range(epochs + 1):
        path = epoch_path(out_dir, epoch)
        try:
            saved = read_checkpoint(path)["mlc"]["metadata"]
        except (CheckpointError, KeyError):
            break
        if {k: v for k, v in saved.items() if k not in EPOCH_KEYS} != metadata:
            break
        done.append(EpochScore(checkpoint=path, **{key: saved[key] for key in EPOCH_KEYS}))
    while done and done[-1].epoch > 0 and not state_path(out_dir, done[-1].epoch).is_file():
        done.pop()
    return done


EPOCH_KEYS = ("epoch", "h_mlc", "loss", "room_h_mlc", "seconds", "selection_score", "room_selection_score")


def select_epoch(epochs: list[EpochScore]) -> int:
    """The label-free selection rule: the epoch whose checkpoint has the lowest selection score."""
    return lowest_score(epochs, lambda e: e.selection_score).epoch


def self_train(
    model: HorizonNet,
    rooms: dict[str, Room],
    pseudo: dict[str, RoomPseudoLabels],
    out_dir: Path,
    config: SelfTrainingConfig,
    source_samples: list[LayoutSample] | None = None,
    metadata: dict | None = None,
    on_epoch: Callable[[EpochScore], None] | None = None,
    start_predictions: dict[str, np.ndarray] | None = None,
) -> SelfTrainingRecord:
    """Fine-tune ``model`` in place on ``pseudo``; checkpoint and score every epoch.

    ``rooms`` are the rooms scored after every epoch (the training rooms), with
    ``config.selection`` and the official H_MLC. ``start_predictions``: ``model``'s own
    predictions of every room as given, when they are known (the pipeline's ``boundaries``
    table), so that epoch 0 is scored without predicting them again.
    ``source_samples``: labelled source frames mixed in one batch per pseudo-labelled batch
    with a plain L1 loss (the paper's Setting 1); None is Setting 2. Returns the per-epoch
    record; the selected epoch has the lowest selection score (epoch 0 is the model as given, so
    fine-tuning that only hurts selects the starting model).

    A run killed part-way resumes: when ``out_dir`` holds completed epochs of a run with the
    same settings and ``metadata``, training continues after the last of them with its
    weights, optimiser, schedule and random state, so the epochs and the selection are those
    of an uninterrupted run; ``on_epoch`` hears only the epochs trained now. With
    ``config.anchor_decay`` every step pulls the weights back towards ``model``'s as given (a
    resumed run's too, not those of the epoch it resumes from). (Setting 1 starts
    over: the stream of source batches is not kept.)

    Long because it is one training loop, resume and checkpoints included, read top to bottom."""
    out_dir = Path(out_dir)
    device = next(model.parameters()).device
    # The weights as given, before a resumed run loads its last epoch: what anchor_decay pulls towards.
    parameters = list(model.parameters())
    anchor = [parameter.detach().clone() for parameter in parameters] if config.anchor_decay else []
    torch.manual_seed(config.seed)
    dataset = LayoutDataset(
        pseudo_label_samples(pseudo), model.config.input_height, config.augmentation, seed=config.seed
    )
    shuffle = torch.Generator().manual_seed(config.seed)
    loader = DataLoader(dataset, batch_size=config.batch_size, shuffle=True, generator=shuffle)
    optimizer, scheduler = config.optimiser.build(parameters)
    plain_config = plain_data(asdict(config))
    metadata = plain_data({**(metadata or {}), "self_training": plain_config})

    source_batches = (
        cycled_source_batches(source_samples, model.config.input_height, config.batch_size, config.seed + 1)
        if source_samples
        else None
    )
    epochs = completed_epochs(out_dir, metadata, config.epochs) if source_batches is None else []
    if epochs and epochs[-1].epoch > 0:
        last = epochs[-1].epoch
        model.load_state_dict(read_checkpoint(epochs[-1].checkpoint)["state_dict"])
        state = torch.load(state_path(out_dir, last), map_location="cpu", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        shuffle.set_state(state["shuffle"])
        torch.set_rng_state(state["torch_rng"])
    if not epochs:
        known = start_predictions if start_predictions is not None and set(start_predictions) == set(rooms) else None
        epochs = [
            checkpoint_epoch(
                model, rooms, out_dir, 0, float("nan"), time.perf_counter(), metadata, on_epoch, config.selection, known
            )
        ]
    for epoch in range(epochs[-1].epoch + 1, config.epochs + 1):
        start = time.perf_counter()
        dataset.set_epoch(epoch)
        model.train()
        losses = []
        for batch in loader:
            bon, _ = model(batch["image"].to(device))
            target, std = batch["phi"].to(device), batch["std"].to(device)
            if config.loss == "wbc":
                loss = wbc_loss(bon, target, torch.clamp(std, min=config.std_floor), config.min_std)
            else:
                loss = l1_loss(bon, target, std)
            if source_batches is not None:
                loss = loss + source_loss(model, source_batches, device)
            losses.append(config.optimiser.step(optimizer, loss, parameters))
            if anchor:
                pull_towards(parameters, anchor, optimizer.param_groups[0]["lr"] * config.anchor_decay)
        scheduler.step()
        save_training_state(state_path(out_dir, epoch), optimizer, scheduler, shuffle)
        epochs.append(
            checkpoint_epoch(
                model, rooms, out_dir, epoch, float(np.mean(losses)), start, metadata, on_epoch, config.selection
            )
        )
    return SelfTrainingRecord(epochs=epochs, selected_epoch=select_epoch(epochs), config=plain_config)
