"""The stages of the flow ``adapt`` (DESIGN section 7) as Prefect tasks, and their declaration.

Every stage but register is cached on the content hash of what it reads (``content_key``, the
functions of :mod:`flows.keys`) plus the task's source, never the run id, so a new flow run hits
the cache of the last one; transient errors (I/O, a tracking server that does not answer) retry
with backoff, while a room that breaks a rule of the format (:class:`InvalidInput`) or a full
disk fails at once (:mod:`flows.tasking`). A per-room stage's task takes a chunk of rooms and
keeps per-room semantics inside it (:func:`flows.tasking.each_room`). The tasks are thin: the work is in
:mod:`mlc`, MLflow in :mod:`flows.tracking`.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
from prefect import get_run_logger, task
from prefect.concurrency.sync import concurrency

from flows import keys, tracking
from flows.keys import digest
from flows.tasking import CONTENT, RETRIES, RoomJob, RoomOutcome, each_room, reuse_partition
from mlc.evaluation import evaluate_rooms, score_predictions
from mlc.inference import best_device, predict_boundaries, room_predictions
from mlc.models.checkpoints import file_sha256, load_horizonnet
from mlc.pictures import room_pictures
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.scale import recover_scale
from mlc.scenes.files import InvalidInput
from mlc.scenes.mvl import Room, load_room
from mlc.tables import boundaries_table, boundary_columns, frames_table, frames_with_scale, ground_truth_by_epoch, partition_notes, partition_provenance, predictions_of, pseudo_label_kind, pseudo_labels_table, read_partition, scores_table, write_partition
from mlc.selection import DEFAULT_SELECTION, champion_score
from mlc.training.self_training import EpochScore, RoomPseudoLabels, SelfTrainingConfig, dataset_score, self_train

SCALE_STAGE = "scale"
PICTURED_ROOMS = 3  # rooms drawn per run: the first names in sorted order
FINE_TUNE_LIMIT = "mlc-fine-tune"  # Prefect global concurrency limits
REGISTRY_LIMIT = "mlc-registry"


class ProcessTurns:
    """A lock for the threads of one process that pickles as a new lock, so that the task runners
    (Dask) can ship this module's functions to other processes, which then keep their own turns."""

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def __enter__(self) -> "ProcessTurns":
        self._lock.acquire()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._lock.release()

    def __reduce__(self) -> tuple:
        return (ProcessTurns, ())


# Dropout draws from torch's one process-wide random generator, so two fine-tunes on threads of
# one process would interleave their random streams and neither would be reproducible (two
# identical runs gave different models): in one process, fine-tunes take turns.
IN_PROCESS_FINE_TUNE = ProcessTurns()


class RoomRejected(InvalidInput):
    """A room with fewer than two valid frames."""


class RoomUnscalable(InvalidInput):
    """A room with up-to-scale poses whose scale could not be recovered."""


@dataclass(frozen=True)
class IngestedRoom:
    """What ingest hands on: the valid frames (by name) and the keys of what later stages read."""

    room: str
    frames: tuple[str, ...]
    files_key: str
    images_key: str
    poses_key: str
    has_gt: bool
    up_to_scale: bool = False  # declared so, or its frames give no cam_h


def reload_room(data_dir: str, split: str, room: str, frames: tuple[str, ...], scale: float = 1.0) -> Room:
    """The validated room again from its frame names (headers only: ingest decoded the images),
    its translations multiplied by the room's recovered ``scale``."""
    loaded, rejected = load_room(Path(data_dir), split, room, list(frames), {name: room for name in frames}, decode_images=False)
    if loaded is None or rejected:
        raise InvalidInput(f"room {room} changed on disk since ingest: {[asdict(r) for r in rejected]}")
    return loaded if scale == 1.0 else loaded.rescaled(scale)


def ingest_room(data_dir: str, split: str, declared_up_to_scale: bool, tables: str, job: RoomJob) -> IngestedRoom:
    """Validate one room (``job.inputs``: its frame names and the room listing each first) and write
    its ``frames`` rows (rejected frames with their reasons), with what ingest hands on."""
    names, owner = job.inputs
    room = job.room
    loaded, rejected = load_room(Path(data_dir), split, room, names, owner)
    frames = list(loaded.frames) if loaded else []
    up_to_scale = loaded is not None and loaded.needs_scale(declared_up_to_scale)
    image_sha = {f.name: file_sha256(f.image_path) for f in frames}
    ingested = None if loaded is None else IngestedRoom(
        room=room,
        frames=tuple(f.name for f in frames),
        files_key=job.key,
        images_key=keys.images_key((f.name, image_sha[f.name]) for f in frames),
        poses_key=keys.poses_key((f.name, f.geometry.to_json()) for f in frames),
        has_gt=any(f.label_path is not None for f in frames),
        up_to_scale=up_to_scale,
    )
    outcome = {"ingested": asdict(ingested)} if ingested else {"rejected": rejected[-1].reason}
    rows = frames_table(room, frames, [r for r in rejected if r.kind == "frame"], image_sha, scale=None if up_to_scale else 1.0)
    write_partition(Path(tables), "frames", room, rows, provenance=[job.key], notes={INGEST_NOTE: json.dumps(outcome)})
    for rejection in rejected:
        get_run_logger().warning("rejected %s %s (%s): %s", rejection.kind, rejection.name, rejection.path, rejection.reason)
    if ingested is None:
        raise RoomRejected(outcome["rejected"])
    return ingested


INGEST_NOTE = "mlc.ingest"  # the frames file's note of what ingest handed on, so a reused room needs no validation


def reuse_ingest(tables: str, job: RoomJob) -> RoomOutcome:
    outcome = json.loads(partition_notes(Path(tables), "frames", job.room)[INGEST_NOTE])
    if "rejected" in outcome:
        return RoomOutcome(error=outcome["rejected"], reused=True)
    return RoomOutcome(result=IngestedRoom(**{**outcome["ingested"], "frames": tuple(outcome["ingested"]["frames"])}), reused=True)


@task(task_run_name="ingest-{label}", cache_policy=CONTENT, **RETRIES)
def ingest_rooms(data_dir: str, split: str, declared_up_to_scale: bool, tables: str, jobs: list[RoomJob], label: str, content_key: str) -> dict[str, RoomOutcome]:
    """Ingest a chunk of rooms (:func:`ingest_room`)."""
    return each_room(jobs, tables, "frames", lambda job: ingest_room(data_dir, split, declared_up_to_scale, tables, job), lambda job: reuse_ingest(tables, job))


@task(task_run_name="infer-{label}", cache_policy=CONTENT, **RETRIES)
def infer_rooms(data_dir: str, split: str, checkpoint: str, checkpoint_sha: str, tables: str, jobs: list[RoomJob], label: str, content_key: str) -> dict[str, RoomOutcome]:
    """Predict the boundaries of a chunk of rooms (``job.inputs``: the frames) with one checkpoint,
    loaded once for the chunk; write each room's ``boundaries`` rows."""
    model = functools.cache(lambda: load_horizonnet(Path(checkpoint)).to(best_device()))

    def infer(job: RoomJob) -> str:
        (frames,) = job.inputs
        phi = np.stack(predict_boundaries(model(), reload_room(data_dir, split, job.room, frames).frames))
        return str(write_partition(Path(tables), "boundaries", job.room, boundaries_table(job.room, list(frames), phi, checkpoint_sha), provenance=[job.key]))

    return each_room(jobs, tables, "boundaries", infer, reuse_partition(tables, "boundaries"))


def read_boundaries(tables: str, room: str) -> np.ndarray:
    return boundary_columns(read_partition(Path(tables), "boundaries", room), "phi")


def scale_room(data_dir: str, split: str, tables: str, job: RoomJob) -> float:
    """Recover an up-to-scale room's scale (``job.inputs``: its frames) from its boundaries; record it in the room's ``frames`` rows."""
    (frames,) = job.inputs
    loaded = reload_room(data_dir, split, job.room, frames)
    estimate = recover_scale(read_boundaries(tables, job.room), loaded.poses, loaded.cam_h)
    if estimate.scale is None:
        raise RoomUnscalable(f"unscalable: {estimate.reason}")
    previous = read_partition(Path(tables), "frames", job.room)
    write_partition(Path(tables), "frames", job.room, frames_with_scale(previous, estimate.scale), provenance=[*partition_provenance(Path(tables), "frames", job.room), job.key])
    get_run_logger().info("room %s: scale %.4g", job.room, estimate.scale)
    return estimate.scale


def reuse_scale(tables: str, job: RoomJob) -> RoomOutcome:
    scales = {s for s in read_partition(Path(tables), "frames", job.room).column("scale").to_pylist() if s is not None}
    return RoomOutcome(result=scales.pop(), reused=True)


@task(task_run_name="scale-{label}", cache_policy=CONTENT, **RETRIES)
def scale_rooms(data_dir: str, split: str, tables: str, jobs: list[RoomJob], label: str, content_key: str) -> dict[str, RoomOutcome]:
    """Recover the scale of a chunk of up-to-scale rooms (:func:`scale_room`)."""
    return each_room(jobs, tables, "frames", lambda job: scale_room(data_dir, split, tables, job), lambda job: reuse_scale(tables, job))


@task(task_run_name="pseudo-labels-{label}", cache_policy=CONTENT, **RETRIES)
def pseudo_label_rooms(data_dir: str, split: str, aggregate: str, tables: str, jobs: list[RoomJob], label: str, content_key: str) -> dict[str, RoomOutcome]:
    """Multi-view pseudo-labels of a chunk of rooms (``job.inputs``: frames and scale) from their boundaries; write each room's ``pseudo_labels`` rows."""

    def pseudo_label(job: RoomJob) -> str:
        frames, scale = job.inputs
        loaded = reload_room(data_dir, split, job.room, frames, scale)
        labels = multiview_pseudo_labels(read_boundaries(tables, job.room), loaded.poses, loaded.cam_h, aggregate)
        rows = pseudo_labels_table(job.room, list(frames), labels.phi, labels.std, labels.support, digest(aggregate))
        return str(write_partition(Path(tables), "pseudo_labels", job.room, rows, provenance=[job.key]))

    return each_room(jobs, tables, "pseudo_labels", pseudo_label, reuse_partition(tables, "pseudo_labels"))


def read_pseudo_labels(tables: str, room: Room) -> RoomPseudoLabels:
    rows = read_partition(Path(tables), "pseudo_labels", room.name)
    if rows.column("frame").to_pylist() != [f.name for f in room.frames]:
        raise InvalidInput(f"pseudo-labels of room {room.name} do not match its frames")
    return RoomPseudoLabels(room=room, phi=boundary_columns(rows, "phi"), std=boundary_columns(rows, "std"))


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

    @property
    def selected(self) -> dict:
        return next(e for e in self.epochs if e["epoch"] == self.selected_epoch)


@task(task_run_name="fine-tune-round{round_number}-lr{config.lr}", cache_policy=CONTENT, **RETRIES)
def fine_tune(
    data_dir: str, split: str, rooms: dict[str, tuple[str, ...]], scales: dict[str, float], checkpoint: str, config: SelfTrainingConfig, round_number: int,
    tables: str, out_dir: str, uri: str, experiment: str, content_key: str,
) -> FineTune:
    """360-MLC self-training of one configuration in one round (from ``checkpoint``, on the
    pseudo-labels in ``tables``), logged as an MLflow run (epoch by epoch).

    ``out_dir`` is named by the content key, so a fine-tune killed part-way resumes there after
    its last completed epoch (and continues its MLflow run) on the next flow run.
    """
    logger = get_run_logger()
    loaded = {name: reload_room(data_dir, split, name, frames, scales[name]) for name, frames in rooms.items()}
    pseudo = {name: read_pseudo_labels(tables, room) for name, room in loaded.items()}
    start_sha = file_sha256(Path(checkpoint))  # the round's boundaries are its predictions, epoch 0's: not predicted again
    known = {name: phi for name, frames in rooms.items() if (phi := predictions_of(Path(tables), name, frames, start_sha)) is not None}
    run_name = f"adapt-lr{config.lr:g}" if round_number == 1 else f"adapt-round{round_number}-lr{config.lr:g}"
    run_id = tracking.open_run(uri, experiment, content_key, run_name, {"data_dir": data_dir, "split": split})
    settings = {k: v for k, v in asdict(config).items() if k != "augmentation"}
    tracking.log_params(uri, run_id, {**settings, "checkpoint": checkpoint, "round": round_number, "rooms": len(rooms), "frames": sum(map(len, rooms.values()))})

    def report(entry: EpochScore) -> None:
        logger.info(
            "lr %g epoch %d/%d: loss %.4f, selection score (%s) %.4f, H_MLC %.4f bits (%.0f s)",
            config.lr, entry.epoch, config.epochs, entry.loss, config.selection, entry.selection_score, entry.h_mlc, entry.seconds,
        )

    log_epoch = tracking.EpochLog(uri, run_id, report)
    with tracking.finished_run(uri, run_id):
        model = load_horizonnet(Path(checkpoint)).to(best_device())
        # One fine-tune at a time per Prefect server when the limit exists (infra/stack.sh creates it); none otherwise.
        with IN_PROCESS_FINE_TUNE, concurrency(FINE_TUNE_LIMIT, occupy=1, strict=False):
            record = self_train(model, loaded, pseudo, Path(out_dir), config, metadata={"parent": checkpoint}, on_epoch=log_epoch, start_predictions=known)
        for entry in record.epochs:  # epochs an interrupted run completed but could not log
            log_epoch(entry)
        tracking.client(uri).set_tag(run_id, "selected_epoch", str(record.selected_epoch))
    epochs = [
        {"epoch": e.epoch, "loss": e.loss, "h_mlc": e.h_mlc, "selection_score": e.selection_score, "checkpoint": str(e.checkpoint), "room_h_mlc": e.room_h_mlc, "room_selection_score": e.room_selection_score}
        for e in record.epochs
    ]
    return FineTune(key=content_key, run_id=run_id, lr=config.lr, epochs=epochs, selected_epoch=record.selected_epoch, selection=config.selection, round_number=round_number)


@task(task_run_name="score-{label}", cache_policy=CONTENT, **RETRIES)
def score_rooms(
    data_dir: str, split: str, fine_tunes: list[FineTune], pseudo_labels: list[tuple[str, str]], aggregate: str, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """The ``scores`` rows of a chunk of rooms (``job.inputs``: frames and whether labels exist):
    the selection score and H_MLC of every checkpoint, and GT metrics where labels exist, also
    of the pseudo-labels the fine-tunes learned from (``pseudo_labels``: per round, the
    checkpoint that predicted them and the tables holding them).

    The labels are read here only, after training and selection: nothing downstream of this
    table trains or selects.
    """

    def score(job: RoomJob) -> str:
        frames, has_gt = job.inputs
        room = job.room
        loaded = reload_room(data_dir, split, room, frames) if has_gt else None
        rows = []
        for run in fine_tunes:
            for entry in run.epochs:
                metrics: dict = {}
                if loaded is not None:
                    metrics = evaluate_rooms(load_horizonnet(Path(entry["checkpoint"])).to(best_device()), {room: loaded}).labelled_metrics()
                rows.append({
                    "run_id": run.run_id, "checkpoint": entry["checkpoint"], "epoch": entry["epoch"], "room": room, "h_mlc": entry["room_h_mlc"][room],
                    "selection": run.selection, "selection_score": entry["room_selection_score"][room], **metrics,
                })
        for parent, round_tables in pseudo_labels if loaded is not None else []:
            pseudo = read_pseudo_labels(round_tables, loaded)
            metrics = score_predictions({room: loaded}, {room: pseudo.phi}).labelled_metrics()
            if metrics:
                rows.append({"checkpoint": parent, "room": room, "kind": pseudo_label_kind(aggregate), **metrics})
        return str(write_partition(Path(tables), "scores", room, scores_table(rows), provenance=[job.key]))

    return each_room(jobs, tables, "scores", score, reuse_partition(tables, "scores"))


@task(task_run_name="register", **RETRIES)
def register(
    data_dir: str, split: str, rooms: dict[str, tuple[str, ...]], scales: dict[str, float], winner: FineTune, parent: str, parent_sha: str, data_key: str, tables: str, uri: str, workdir: str, model_name: str
) -> dict:
    """Log GT metrics where labels exist; register the winner; ``champion`` moves only for a lower
    selection score (of the same name) on the same rooms."""
    for run_id, by_epoch in ground_truth_by_epoch(Path(tables), rooms).items():
        tracking.log_ground_truth(uri, run_id, by_epoch)
    best = winner.selected
    tags = {
        "data_dir": data_dir, "split": split, "rooms": ",".join(sorted(rooms)), "data_key": data_key, "parent_checkpoint": parent, "parent_sha256": parent_sha,
        "round": str(winner.round_number), "epoch": str(best["epoch"]), "lr": f"{winner.lr:g}", "h_mlc": repr(float(best["h_mlc"])),
    }
    # Reading the champion, comparing and moving the alias is one step (compare-and-set): two
    # runs registering at once would otherwise both compare against the same old champion. The
    # file lock covers processes sharing the work directory, the Prefect limit (when it exists)
    # runs sharing a Prefect server.
    with concurrency(REGISTRY_LIMIT, occupy=1, strict=False), tracking.registry_lock(Path(workdir)):
        current = tracking.champion_version(uri, model_name)

        def rescore() -> float:
            path = tracking.download_model(uri, f"models:/{model_name}/{current}", Path(workdir) / "models" / model_name / current)
            loaded = {name: reload_room(data_dir, split, name, frames, scales[name]) for name, frames in rooms.items()}
            return dataset_score(winner.selection, loaded, room_predictions(load_horizonnet(path).to(best_device()), loaded))

        champion = None if current is None else champion_score(tracking.client(uri).get_model_version(model_name, current).tags, data_key, winner.selection, rescore)
        result = tracking.register_winner(uri, winner.run_id, Path(best["checkpoint"]), tags, winner.selection, best["selection_score"], champion, model_name)
    return asdict(result)


@task(task_run_name="pictures", cache_policy=CONTENT, **RETRIES)
def picture_rooms(
    data_dir: str, split: str, rooms: dict[str, tuple[str, ...]], scales: dict[str, float], winner: FineTune, aggregate: str, tables: str, out_dir: str, uri: str, content_key: str
) -> list[str]:
    """Pictures of a few rooms, logged to the winner's MLflow run under ``pictures/``: density maps
    before and after adaptation, the pseudo-labels on a panorama, floor plans, H_MLC per epoch."""
    mlflow = tracking.client(uri)
    model = load_horizonnet(Path(winner.selected["checkpoint"])).to(best_device())
    artifacts = []
    for name in sorted(rooms)[:PICTURED_ROOMS]:
        room = reload_room(data_dir, split, name, rooms[name], scales[name])
        before = read_boundaries(tables, name)
        epochs = None  # a room whose scoring failed gets no H_MLC curve
        with contextlib.suppress(FileNotFoundError):
            scores = read_partition(Path(tables), "scores", name).to_pandas()
            scores = scores[scores["run_id"] == winner.run_id].sort_values("epoch")
            epochs = [
                {"epoch": int(r.epoch), "h_mlc": float(r.h_mlc), "selection_score": float(r.selection_score), **({"iou_2d": float(r.iou_2d)} if np.isfinite(r.iou_2d) else {})}
                for r in scores.itertuples()
            ] or None
        pictures = room_pictures(
            room, before, np.stack(predict_boundaries(model, room.frames)), Path(out_dir),
            pseudo_from="before", aggregate=aggregate, epochs=epochs, selected_epoch=winner.selected_epoch, selection=winner.selection,
        )
        for path in pictures.values():
            mlflow.log_artifact(winner.run_id, str(path), "pictures")
            artifacts.append(f"pictures/{path.name}")
    return artifacts


@dataclass(frozen=True)
class Stage:
    """One stage of the flow (DESIGN section 7), in order.

    ``per_room``: tasks of chunks of rooms (a failure sets that room aside) or one per run.
    ``table``: the room table a per-room stage writes (its rows carry their keys: rows replaced or
    removed are written again). ``summary``: whether the JSON summary counts it always, only when
    it ran (scale: some room's poses are up to scale), or never (the pictures). ``cached``: its
    results and cache records live in the work directory. ``helpers``: the functions besides the
    task that do a per-room stage's work; their source and the task's make the stage's ``code``."""

    name: str
    task: Any
    per_room: bool
    table: str | None = None
    summary: Literal["always", "when run", "never"] = "always"
    cached: bool = True
    helpers: tuple[Callable, ...] = ()

    @functools.cached_property
    def code(self) -> str:
        return digest(*(inspect.getsource(function) for function in (self.task.fn, *self.helpers)))


STAGES = (
    Stage("ingest", ingest_rooms, per_room=True, table="frames", helpers=(ingest_room, reuse_ingest)),
    Stage("infer", infer_rooms, per_room=True, table="boundaries"),
    Stage(SCALE_STAGE, scale_rooms, per_room=True, table="frames", summary="when run", helpers=(scale_room, reuse_scale)),
    Stage("pseudo_labels", pseudo_label_rooms, per_room=True, table="pseudo_labels"),
    Stage("fine_tune", fine_tune, per_room=False),
    Stage("score", score_rooms, per_room=True, table="scores"),
    Stage("register", register, per_room=False, cached=False),  # compares with the registry as it is now
    Stage("pictures", picture_rooms, per_room=False, summary="never"),
)
STAGE = {stage.name: stage for stage in STAGES}