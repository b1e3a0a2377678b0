"""The records the flow's stages hand one another (architecture section 7): a leaf module, so that
tasks, the flow and the pictures share them without importing one another."""

from __future__ import annotations

from dataclasses import dataclass, field

from mlc.selection import DEFAULT_SELECTION


@dataclass(frozen=True)
class FineTune:
    """A finished fine-tune: its MLflow run, per-epoch scores and the epoch of lowest selection score."""

    key: str
    run_id: str
    lr: float
    epochs: list[dict]
    selected_epoch: int
    selection: str = DEFAULT_SELECTION
    round_number: int = 1
    # The tables folder holding the selected checkpoint's predictions of every room it scored (``boundaries`` rows),
    # so that the winner's layouts need not predict them again; empty where they were not kept (an epoch resumed
    # from its file has none in memory).
    predictions: str = ""

    @property
    def selected(self) -> dict:
        return next(e for e in self.epochs if e["epoch"] == self.selected_epoch)

    @property
    def selection_score(self) -> float:
        """The selected epoch's selection score."""
        return self.selected["selection_score"]


@dataclass(frozen=True)
class RunRooms:
    """The rooms a run adapts, as fine-tune, register, layouts and the pictures read them: the capture folder they
    came from, each room's frames, the recovered scale of each room's translations (1 for metric poses), and the
    folder their frames are read from (the run's upright copy, or the capture folder itself)."""

    data_dir: str
    split: str
    frames: dict[str, tuple[str, ...]]
    scales: dict[str, float]
    frames_dir: str


@dataclass(frozen=True)
class StageInputs:
    """What every task of one per-room stage reads besides its rooms, by name: the folder its frames are read from,
    and the model and settings of the stages that need them (the others leave them empty)."""

    data_dir: str
    split: str
    checkpoint: str = ""
    checkpoint_sha: str = ""
    aggregate: str = ""
    refine_heights: bool = False  # pseudo-labels, layouts: camera heights re-estimated from the boundaries first
    declared_up_to_scale: bool = False  # ingest: the run says the poses are up to scale
    upright_dir: str = ""  # align: where the upright copy of the frames goes
    fine_tunes: tuple[FineTune, ...] = ()  # score: the checkpoints to score
    pseudo_labels: tuple[tuple[str, str], ...] = ()  # score: per round, (checkpoint, tables) of its pseudo-labels
    known_boundaries: str = ""  # layouts: a tables folder that may hold the model's predictions already


@dataclass(frozen=True)
class RoomInputs:
    """One room's inputs to a per-room stage: its frames, and what the stage needs of it."""

    frames: tuple[str, ...]
    scale: float = 1.0  # the recovered scale of its translations (1 for metric poses)
    has_gt: bool = False  # score: whether it has labels
    listed_by: dict[str, str] = field(default_factory=dict)  # ingest: the room whose listing each frame is in first
