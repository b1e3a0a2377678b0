"""Hyper-parameter tuning without labels (360-MLC, Fig. 6): pick configuration, round and epoch by the selection score.

Every candidate fine-tunes a fresh copy of the pre-trained model with its own settings (for
example its learning rate, or the share of the training rooms it sees), in rounds
(:func:`mlc.training.rounds.self_training_rounds`, the driver the flow ``adapt`` runs too); every
epoch of every candidate is scored with the configured label-free selection score
(:mod:`mlc.selection`; the official H_MLC beside it) on the *same* rooms (all training rooms), so
the scores are comparable, and the lowest wins. Ground truth plays no part.

With ``held_back``, a share of the rooms is kept out of every candidate's training and only those
rooms are scored: the pick is then the checkpoint that agrees with itself best on rooms it never
trained on, whose score a fine-tune that fits its own rooms while it loses others fools less
(docs/experiments/adaptation.md: on the next building's own rooms, section ``held_back``, a walk's pick kept +7.0
points of held-out 2D IoU against +1.3; holding back 4 of the capture's 20 rooms, part
``held_back_adapt``, gained +2.1 [-1.1, +5.1] under a walk and nothing on exact captures, so it is
not the default).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from mlc.models.checkpoints import read_checkpoint
from mlc.models.horizonnet import HorizonNet
from mlc.scenes.mvl import Room
from mlc.selection import lowest_score
from mlc.training.rounds import self_training_rounds
from mlc.training.self_training import (
    EpochScore,
    SelfTrainingConfig,
    SelfTrainingRecord,
    predicted_pseudo_labels,
    select_epoch,
    self_train,
    subsample_frames,
)


@dataclass(frozen=True)
class Candidate:
    """One configuration to try: self-training settings and how much of the data it trains on."""

    name: str
    config: SelfTrainingConfig
    room_fraction: float = 1.0
    frame_fraction: float = 1.0


@dataclass
class TuningResult:
    """Every round that ran (each candidate's record, by name) and the pick: round (from 1), candidate, epoch."""

    rounds: list[dict[str, SelfTrainingRecord]]
    best_round: int
    best_name: str
    best_epoch: int
    held_back: list[str] = field(default_factory=list)  # the rooms scored and never trained on, if any

    @property
    def best(self) -> EpochScore:
        return next(e for e in self.rounds[self.best_round - 1][self.best_name].epochs if e.epoch == self.best_epoch)


def subsample_rooms(rooms: dict[str, Room], fraction: float, seed: int = 0) -> dict[str, Room]:
    """A random ``fraction`` of the rooms (at least one), in their original order."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    names = list(rooms)
    count = max(1, int(np.ceil(fraction * len(names))))
    chosen = set(np.random.default_rng(seed).choice(len(names), size=count, replace=False).tolist())
    return {name: rooms[name] for i, name in enumerate(names) if i in chosen}


def hold_back_rooms(rooms: dict[str, Room], share: float, seed: int = 0) -> tuple[dict[str, Room], dict[str, Room]]:
    """The rooms to train on and the rooms held back (a random ``share`` of them, at least one, and at
    least one left to train on), each in the rooms' order."""
    if not 0 < share < 1:
        raise ValueError(f"the share of rooms held back must be in (0, 1), got {share}")
    if len(rooms) < 2:
        raise ValueError(f"holding rooms back needs at least 2 rooms, got {len(rooms)}")
    count = min(len(rooms) - 1, max(1, round(share * len(rooms))))
    held = set(np.random.default_rng(seed).choice(list(rooms), size=count, replace=False).tolist())
    return (
        {name: room for name, room in rooms.items() if name not in held},
        {name: room for name, room in rooms.items() if name in held},
    )


def check_candidates(candidates: list[Candidate], held_back: float) -> None:
    """Raise ``ValueError`` unless the candidates can be compared: unique names, one selection score
    and, with rooms held back, at least one epoch each (the starting model is then no pick)."""
    if len({c.name for c in candidates}) != len(candidates):
        raise ValueError("candidate names must be unique")
    if len({c.config.selection for c in candidates}) > 1:
        raise ValueError("candidates must share one selection score, or their scores cannot be compared")
    if held_back and any(candidate.config.epochs < 1 for candidate in candidates):
        raise ValueError("with rooms held back every candidate needs at least one epoch: its starting model is no pick")


def tune_without_labels(
    load_model: Callable[[], HorizonNet],
    rooms: dict[str, Room],
    candidates: list[Candidate],
    out_dir: Path,
    rounds: int = 1,
    on_epoch: Callable[[str, EpochScore], None] | None = None,
    held_back: float = 0.0,
) -> TuningResult:
    """Run every candidate in up to ``rounds`` rounds (into ``out_dir / round<k> / <name>``) and
    choose the (round, candidate, epoch) of lowest selection score.

    ``load_model`` returns a fresh copy of the model to adapt on every call; round 1 starts every
    candidate from it, later rounds from the checkpoint the round before picked. ``on_epoch(name,
    entry)`` hears every epoch. ``held_back``: the share of the rooms (:func:`hold_back_rooms`)
    that no candidate trains on and that alone are scored; 0 trains on and scores them all. Held
    back, a round's starting model is not a candidate: on rooms nobody adapted to, ``free_space``
    ranked the pre-trained model first in 44-100% of the halvings measured (its boundaries too near,
    which contradicts no other frame) while it was never the best (docs/experiments/adaptation.md, ``held_back``).
    """
    check_candidates(candidates, held_back)
    trained, scored = hold_back_rooms(rooms, held_back) if held_back else (rooms, rooms)
    # Which rooms were held back is part of what a run computes: a resumed run must have held back the same.
    held_back_metadata = {"held_back": sorted(scored)} if held_back else {}
    selectable: Callable[[EpochScore], bool] = (lambda entry: entry.epoch > 0) if held_back else (lambda entry: True)

    def one_round(number: int, start: SelfTrainingRecord | None) -> list[SelfTrainingRecord]:
        records = []
        for candidate in candidates:
            model = load_model()
            if start is not None:
                model.load_state_dict(read_checkpoint(start.selected.checkpoint)["state_dict"])
            config = candidate.config
            train_rooms = subsample_frames(
                subsample_rooms(trained, candidate.room_fraction, config.seed), candidate.frame_fraction, config.seed
            )
            pseudo = predicted_pseudo_labels(model, train_rooms, config.aggregate, config.distance_power)
            report = (lambda entry, name=candidate.name: on_epoch(name, entry)) if on_epoch else None
            record = self_train(
                model,
                scored,
                pseudo,
                Path(out_dir) / f"round{number}" / candidate.name,
                config,
                metadata={"candidate": candidate.name, "round": number, **held_back_metadata},
                on_epoch=report,
            )
            if held_back:
                record = replace(record, selected_epoch=select_epoch(list(filter(selectable, record.epochs))))
            records.append(record)
        return records

    names = [candidate.name for candidate in candidates]
    finished = [dict(zip(names, records)) for records in self_training_rounds(rounds, one_round)]
    best_round, best_name, best = lowest_score(
        (
            (number, name, entry)
            for number, records in enumerate(finished, 1)
            for name, record in records.items()
            for entry in filter(selectable, record.epochs)
        ),
        lambda item: item[2].selection_score,
    )
    return TuningResult(
        rounds=finished,
        best_round=best_round,
        best_name=best_name,
        best_epoch=best.epoch,
        held_back=list(scored) if held_back else [],
    )
