"""The Prefect flow ``adapt``: ingest -> infer -> pseudo-label -> fine-tune -> score -> register.

Every stage but register is a task per room (fine-tune: per configuration), fanned out with
``.submit`` and cached across flow runs on the content hash of what it reads (DESIGN 7, 10):
ingest on the room's file bytes, infer on the images and the checkpoint bytes, pseudo-label
on that and the poses, fine-tune on all of it and its settings, score on the checkpoints. A
re-run with nothing new computes nothing; a new room computes its own ingest, infer and
pseudo-label tasks (and the fine-tune, whose data changed). Transient errors (I/O, a tracking
server that does not answer) retry with backoff; a room that fails validation is reported and
set aside, never retried, and does not fail the run.

Selection (of the epoch, the learning rate and the round) uses one configured label-free score
(:mod:`mlc.selection`); the official H_MLC is computed and logged beside it. With ``rounds``
above 1, infer -> pseudo-label -> fine-tune repeat from the last round's selected checkpoint
(into ``<workdir>/rounds/<k>/tables``, cached on that checkpoint's bytes) while the selection
score improves; scoring and registration then cover every round.

Results and cache records live under the work directory, next to the Parquet tables, the
fine-tuning checkpoints and the embedded MLflow store.
"""

from __future__ import annotations

import contextlib
import errno
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import TASK_SOURCE, CachePolicy
from prefect.concurrency.sync import concurrency
from prefect.context import TaskRunContext
from prefect.futures import PrefectFuture, wait
from prefect.runtime import flow_run
from prefect.states import State
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.tasks import exponential_backoff

from flows import keys, tracking
from flows.keys import digest
from mlc.atomic import write_bytes_atomic
from mlc.evaluation import evaluate_rooms, score_predictions
from mlc.inference import best_device, predict_boundaries, room_predictions
from mlc.models.checkpoints import file_sha256, load_horizonnet, resolve_checkpoint
from mlc.pictures import room_pictures
from mlc.pseudo_labels import AGGREGATES, multiview_pseudo_labels
from mlc.scale import recover_scale
from mlc.scenes.mvl import POSE_KINDS, InvalidInput, Room, first_listing, listed_elsewhere, load_room, read_scene_list, read_scene_metadata, room_fingerprint
from mlc.tables import CHECKPOINT_ROWS, SCORE_METRICS, boundaries_table, boundary_columns, frames_table, frames_with_scale, pseudo_labels_table, partition_provenance, pseudo_label_kind, read_partition, scores_table, write_partition
from mlc.selection import DEFAULT_SELECTION, champion_score, check_selection
from mlc.training.self_training import ADAPT_LEARNING_RATES, EpochScore, RoomPseudoLabels, SelfTrainingConfig, another_round, dataset_score, self_train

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


def _content_key(context: TaskRunContext, inputs: dict[str, Any]) -> str:
    return inputs["content_key"]


# The cache key is what the task reads (passed in as ``content_key``) plus the task's source;
# never the run id, so a new flow run hits the cache of the last one.
CONTENT = CachePolicy.from_cache_key_fn(_content_key) + TASK_SOURCE


# A full disk, a file-size limit, a read-only or forbidden place: retrying cannot help.
LASTING_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM}


def is_transient(task, task_run, state: State) -> bool:
    """Retry I/O errors and a tracking server that does not answer; a validation failure or a
    full disk would fail again, so they are not retried."""
    error = state.result(raise_on_failure=False)
    if isinstance(error, InvalidInput) or (isinstance(error, OSError) and error.errno in LASTING_ERRNOS):
        return False
    return isinstance(error, (OSError, TimeoutError)) or tracking.is_unreachable(error)


RETRIES = dict(retries=3, retry_delay_seconds=exponential_backoff(backoff_factor=2), retry_jitter_factor=0.5, retry_condition_fn=is_transient)


class RoomRejected(InvalidInput):
    """A room with fewer than two valid frames."""


class RoomUnscalable(InvalidInput):
    """A room with up-to-scale poses whose scale could not be recovered."""


TASK_RUNNERS = ("thread", "dask")


def check_choice(name: str, value: str | None, allowed: tuple[str | None, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(a for a in allowed if a is not None)}, got {value!r}")


def check_arguments(data_dir: str, split: str, *, task_runner: str = "thread", poses: str | None = None, aggregate: str = SelfTrainingConfig.aggregate, selection: str = DEFAULT_SELECTION, rounds: int = 1) -> dict:
    """Every check on the flow's arguments, cheap enough to run before a server starts (the CLI does).

    Returns the split's scene list; raises ValueError, or DataDirError when ``data_dir`` has no
    readable scene list for ``split``."""
    check_choice("task runner", task_runner, TASK_RUNNERS)
    check_choice("poses", poses, (None, *POSE_KINDS))
    check_choice("aggregate", aggregate, AGGREGATES)
    check_selection(selection)
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    return read_scene_list(Path(data_dir), split)


class UnusableWorkdir(Exception):
    """The work directory cannot be created or written (read-only, full, or not a folder)."""


def writable_workdir(workdir: str) -> Path:
    """The work directory, created if needed and proven writable, before any stage relies on it."""
    work = Path(workdir).expanduser().resolve()
    try:
        work.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(work / ".write-probe", b"ok")
        (work / ".write-probe").unlink()
    except OSError as error:
        raise UnusableWorkdir(f"work directory {work} is not usable: {error.strerror or error}") from error
    return work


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


@task(task_run_name="ingest-{room}", cache_policy=CONTENT, **RETRIES)
def ingest_room(data_dir: str, split: str, room: str, names: list, owner: dict[str, str], declared_up_to_scale: bool, tables: str, content_key: str) -> IngestedRoom:
    """Validate one room and write its ``frames`` rows (rejected frames with their reasons)."""
    loaded, rejected = load_room(Path(data_dir), split, room, names, owner)
    frames = list(loaded.frames) if loaded else []
    up_to_scale = loaded is not None and loaded.needs_scale(declared_up_to_scale)
    image_sha = {f.name: file_sha256(f.image_path) for f in frames}
    rows = frames_table(room, frames, [r for r in rejected if r.kind == "frame"], image_sha, scale=None if up_to_scale else 1.0)
    write_partition(Path(tables), "frames", room, rows, provenance=[content_key])
    for rejection in rejected:
        get_run_logger().warning("rejected %s %s (%s): %s", rejection.kind, rejection.name, rejection.path, rejection.reason)
    if loaded is None:
        raise RoomRejected(rejected[-1].reason)
    return IngestedRoom(
        room=room,
        frames=tuple(f.name for f in frames),
        files_key=content_key,
        images_key=keys.images_key((f.name, image_sha[f.name]) for f in frames),
        poses_key=keys.poses_key((f.name, f.geometry.to_json()) for f in frames),
        has_gt=any(f.label_path is not None for f in frames),
        up_to_scale=up_to_scale,
    )


@task(task_run_name="infer-{room}", cache_policy=CONTENT, **RETRIES)
def infer_room(data_dir: str, split: str, room: str, frames: tuple[str, ...], checkpoint: str, checkpoint_sha: str, tables: str, content_key: str) -> str:
    """Predict the room's boundaries with one checkpoint; write its ``boundaries`` rows."""
    loaded = reload_room(data_dir, split, room, frames)
    model = load_horizonnet(Path(checkpoint)).to(best_device())
    phi = np.stack(predict_boundaries(model, loaded.frames))
    return str(write_partition(Path(tables), "boundaries", room, boundaries_table(room, list(frames), phi, checkpoint_sha), provenance=[content_key]))


def read_boundaries(tables: str, room: str) -> np.ndarray:
    return boundary_columns(read_partition(Path(tables), "boundaries", room), "phi")


@task(task_run_name="scale-{room}", cache_policy=CONTENT, **RETRIES)
def scale_room(data_dir: str, split: str, room: str, frames: tuple[str, ...], tables: str, content_key: str) -> float:
    """Recover an up-to-scale room's scale from its boundaries; record it in the room's ``frames`` rows."""
    loaded = reload_room(data_dir, split, room, frames)
    estimate = recover_scale(read_boundaries(tables, room), loaded.poses, loaded.cam_h)
    if estimate.scale is None:
        raise RoomUnscalable(f"unscalable: {estimate.reason}")
    rows = frames_with_scale(read_partition(Path(tables), "frames", room), estimate.scale)
    write_partition(Path(tables), "frames", room, rows, provenance=[*partition_provenance(Path(tables), "frames", room), content_key])
    get_run_logger().info("room %s: scale %.4g", room, estimate.scale)
    return estimate.scale


@task(task_run_name="pseudo-labels-{room}", cache_policy=CONTENT, **RETRIES)
def pseudo_label_room(data_dir: str, split: str, room: str, frames: tuple[str, ...], scale: float, aggregate: str, tables: str, content_key: str) -> str:
    """Multi-view pseudo-labels of one room from its boundaries; write its ``pseudo_labels`` rows."""
    loaded = reload_room(data_dir, split, room, frames, scale)
    labels = multiview_pseudo_labels(read_boundaries(tables, room), loaded.poses, loaded.cam_h, aggregate)
    rows = pseudo_labels_table(room, list(frames), labels.phi, labels.std, labels.support, digest(aggregate))
    return str(write_partition(Path(tables), "pseudo_labels", room, rows, provenance=[content_key]))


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


@task(task_run_name="fine-tune-round{round_number}-lr{lr}", cache_policy=CONTENT, **RETRIES)
def fine_tune(
    data_dir: str, split: str, rooms: dict[str, tuple[str, ...]], scales: dict[str, float], checkpoint: str, settings: dict, lr: float, round_number: int,
    tables: str, out_dir: str, uri: str, experiment: str, content_key: str,
) -> FineTune:
    """360-MLC self-training of one configuration in one round (from ``checkpoint``, on the
    pseudo-labels in ``tables``), logged as an MLflow run (epoch by epoch).

    ``out_dir`` is named by the content key, so a fine-tune killed part-way resumes there after
    its last completed epoch (and continues its MLflow run) on the next flow run.
    """
    logger = get_run_logger()
    mlflow = tracking.client(uri)
    loaded = {name: reload_room(data_dir, split, name, frames, scales[name]) for name, frames in rooms.items()}
    pseudo = {name: read_pseudo_labels(tables, room) for name, room in loaded.items()}
    config = SelfTrainingConfig(**{**settings, "lr": lr})
    run_name = f"adapt-lr{lr:g}" if round_number == 1 else f"adapt-round{round_number}-lr{lr:g}"
    run_id = tracking.open_run(uri, experiment, content_key, run_name, {"data_dir": data_dir, "split": split})
    params = {**{k: v for k, v in asdict(config).items() if k != "augmentation"}, "checkpoint": checkpoint, "round": round_number, "rooms": len(rooms), "frames": sum(map(len, rooms.values()))}
    for name, value in params.items():
        mlflow.log_param(run_id, name, value)

    logged = {metric.step for metric in mlflow.get_metric_history(run_id, "h_mlc")}

    def log_epoch(entry: EpochScore) -> None:
        if entry.epoch in logged:
            return
        if np.isfinite(entry.loss):
            mlflow.log_metric(run_id, "loss", entry.loss, step=entry.epoch)
        mlflow.log_artifact(run_id, str(entry.checkpoint), "checkpoints")
        mlflow.log_metric(run_id, "selection_score", entry.selection_score, step=entry.epoch)
        mlflow.log_metric(run_id, "h_mlc", entry.h_mlc, step=entry.epoch)  # last: it marks the epoch as logged
        logged.add(entry.epoch)
        logger.info(
            "lr %g epoch %d/%d: loss %.4f, selection score (%s) %.4f, H_MLC %.4f bits (%.0f s)",
            lr, entry.epoch, config.epochs, entry.loss, config.selection, entry.selection_score, entry.h_mlc, entry.seconds,
        )

    try:
        model = load_horizonnet(Path(checkpoint)).to(best_device())
        # One fine-tune at a time per Prefect server when the limit exists (infra/stack.sh creates it); none otherwise.
        with IN_PROCESS_FINE_TUNE, concurrency(FINE_TUNE_LIMIT, occupy=1, strict=False):
            record = self_train(model, loaded, pseudo, Path(out_dir), config, metadata={"parent": checkpoint}, on_epoch=log_epoch)
        for entry in record.epochs:  # epochs an interrupted run completed but could not log
            log_epoch(entry)
    except BaseException:
        with contextlib.suppress(Exception):  # the tracking server may be what failed; keep the original error
            mlflow.set_terminated(run_id, "FAILED")
        raise
    mlflow.set_tag(run_id, "selected_epoch", str(record.selected_epoch))
    mlflow.set_terminated(run_id)
    epochs = [
        {"epoch": e.epoch, "loss": e.loss, "h_mlc": e.h_mlc, "selection_score": e.selection_score, "checkpoint": str(e.checkpoint), "room_h_mlc": e.room_h_mlc, "room_selection_score": e.room_selection_score}
        for e in record.epochs
    ]
    return FineTune(key=content_key, run_id=run_id, lr=lr, epochs=epochs, selected_epoch=record.selected_epoch, selection=config.selection, round_number=round_number)


@task(task_run_name="score-{room}", cache_policy=CONTENT, **RETRIES)
def score_room(
    data_dir: str, split: str, room: str, frames: tuple[str, ...], has_gt: bool, fine_tunes: list[FineTune], pseudo_labels: list[tuple[str, str]], aggregate: str, tables: str, content_key: str
) -> str:
    """The ``scores`` rows of one room: the selection score and H_MLC of every checkpoint, and GT
    metrics where labels exist, also of the pseudo-labels the fine-tunes learned from
    (``pseudo_labels``: per round, the checkpoint that predicted them and the tables holding them).

    The labels are read here only, after training and selection: nothing downstream of this
    table trains or selects.
    """
    loaded = reload_room(data_dir, split, room, frames) if has_gt else None
    rows = []
    for run in fine_tunes:
        for entry in run.epochs:
            metrics: dict = {}
            if loaded is not None:
                metrics = labelled_metrics(evaluate_rooms(load_horizonnet(Path(entry["checkpoint"])).to(best_device()), {room: loaded}).summary())
            rows.append({
                "run_id": run.run_id, "checkpoint": entry["checkpoint"], "epoch": entry["epoch"], "room": room, "h_mlc": entry["room_h_mlc"][room],
                "selection": run.selection, "selection_score": entry["room_selection_score"][room], **metrics,
            })
    for parent, round_tables in pseudo_labels if loaded is not None else []:
        pseudo = read_pseudo_labels(round_tables, loaded)
        metrics = labelled_metrics(score_predictions({room: loaded}, {room: pseudo.phi}).summary())
        if metrics:
            rows.append({"checkpoint": parent, "room": room, "kind": pseudo_label_kind(aggregate), **metrics})
    return str(write_partition(Path(tables), "scores", room, scores_table(rows), provenance=[content_key]))


def labelled_metrics(summary: dict) -> dict[str, float]:
    """The GT metrics of an evaluation summary; none when no frame had a label."""
    return {k: summary[k] for k in SCORE_METRICS} if summary.get("frames") else {}


def ground_truth_by_epoch(tables: str, rooms: dict[str, tuple[str, ...]]) -> dict[str, dict[int, dict[str, float]]]:
    """Per run and epoch, the mean GT metrics over the rooms that have labels (from the ``scores`` table;
    a room whose scoring failed has no rows and is left out)."""
    parts = []
    for room in rooms:
        with contextlib.suppress(FileNotFoundError):
            parts.append(read_partition(Path(tables), "scores", room).to_pandas())
    if not parts:
        return {}
    rows = pd.concat(parts)
    rows = rows[rows["kind"] == CHECKPOINT_ROWS].dropna(subset=list(SCORE_METRICS))
    means = rows.groupby(["run_id", "epoch"])[list(SCORE_METRICS)].mean()
    result: dict[str, dict[int, dict[str, float]]] = {}
    for (run_id, epoch), metrics in means.iterrows():
        result.setdefault(run_id, {})[int(epoch)] = {k: float(v) for k, v in metrics.items()}
    return result


@task(task_run_name="register", **RETRIES)
def register(
    data_dir: str, split: str, rooms: dict[str, tuple[str, ...]], scales: dict[str, float], winner: FineTune, parent: str, parent_sha: str, rooms_key: str, tables: str, uri: str, workdir: str, model_name: str
) -> dict:
    """Log GT metrics where labels exist; register the winner; ``champion`` moves only for a lower
    selection score (of the same name) on the same rooms."""
    for run_id, by_epoch in ground_truth_by_epoch(tables, rooms).items():
        tracking.log_ground_truth(uri, run_id, by_epoch)
    best = winner.selected
    tags = {
        "data_dir": data_dir, "split": split, "rooms": ",".join(sorted(rooms)), "rooms_key": rooms_key, "parent_checkpoint": parent, "parent_sha256": parent_sha,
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

        champion = None if current is None else champion_score(tracking.client(uri).get_model_version(model_name, current).tags, rooms_key, winner.selection, rescore)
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


@dataclass
class StageCounts:
    computed: int = 0
    cached: int = 0
    failed: int = 0

    def add(self, state: State) -> None:
        if state.is_failed() or state.is_crashed():
            self.failed += 1
        elif state.name == "Cached":
            self.cached += 1
        else:
            self.computed += 1


@dataclass
class Progress:
    """Task counts per stage and the failures (per room for the room stages, per task otherwise)."""

    stages: dict[str, StageCounts] = field(default_factory=lambda: {s.name: StageCounts() for s in STAGES if s.summary == "always"})
    failures: list[dict] = field(default_factory=list)

    @property
    def failed_rooms(self) -> dict[str, str]:
        return {f["name"]: f"{f['stage']}: {f['reason']}" for f in self.failures if STAGE[f["stage"]].per_room}

    @property
    def failed_tasks(self) -> list[dict]:
        return [f for f in self.failures if not STAGE[f["stage"]].per_room]

    def settle(self, stage: str, futures: dict[str, PrefectFuture]) -> dict[str, Any]:
        """Wait for one stage; count its states; return the results of the rooms that succeeded."""
        wait(list(futures.values()))
        if futures and STAGE[stage].summary == "when run":
            self.stages.setdefault(stage, StageCounts())
        results = {}
        for name, future in futures.items():
            state = future.state
            if stage in self.stages:
                self.stages[stage].add(state)
            if state.is_completed():
                results[name] = future.result()
            else:
                self.failures.append({"stage": stage, "name": name, "reason": str(future.result(raise_on_failure=False))})
        return results


@dataclass(frozen=True)
class Stage:
    """One stage of the flow (DESIGN section 7), in order.

    ``per_room``: one task per room (a failure sets that room aside) or one per run. ``table``: the
    room table a per-room stage writes; a cached stage whose rows were since replaced (by a run
    with another checkpoint, say) or removed runs again, so the tables always hold what the cached
    results describe. ``summary``: whether the JSON summary counts its tasks always, only when it
    ran (the scale stage: some room's poses are up to scale), or never (the pictures).
    ``cached``: its results and cache records live in the work directory."""

    name: str
    task: Any
    per_room: bool
    table: str | None = None
    summary: Literal["always", "when run", "never"] = "always"
    cached: bool = True


STAGES = (
    Stage("ingest", ingest_room, per_room=True, table="frames"),
    Stage("infer", infer_room, per_room=True, table="boundaries"),
    Stage(SCALE_STAGE, scale_room, per_room=True, table="frames", summary="when run"),
    Stage("pseudo_labels", pseudo_label_room, per_room=True, table="pseudo_labels"),
    Stage("fine_tune", fine_tune, per_room=False),
    Stage("score", score_room, per_room=True, table="scores"),
    Stage("register", register, per_room=False, cached=False),  # compares with the registry as it is now
    Stage("pictures", picture_rooms, per_room=False, summary="never"),
)
STAGE = {stage.name: stage for stage in STAGES}


def submit_room_stage(stage_task, stage: str, tables: str, room: str, *args: Any, content_key: str) -> PrefectFuture:
    """Submit a per-room stage; refresh its cache when its table no longer carries its key."""
    current = content_key in partition_provenance(Path(tables), STAGE[stage].table, room)
    return (stage_task if current else stage_task.with_options(refresh_cache=True)).submit(*args, content_key=content_key)


def configured(stage_task, workdir: Path):
    """The task with its results and cache records stored in the work directory."""
    return stage_task.with_options(result_storage=workdir / "prefect" / "results", cache_policy=CONTENT.configure(key_storage=str(workdir / "prefect" / "cache")))


@flow(name="adapt", log_prints=True)
def adapt(
    data_dir: str,
    checkpoint: str | None = None,
    split: str = "training",
    epochs: int = SelfTrainingConfig.epochs,
    learning_rates: list[float] | None = None,
    batch_size: int = SelfTrainingConfig.batch_size,
    aggregate: str = SelfTrainingConfig.aggregate,
    std_floor: float = SelfTrainingConfig.std_floor,
    workdir: str = ".mlc",
    model_name: str = tracking.MODEL_NAME,
    poses: str | None = None,
    selection: str = DEFAULT_SELECTION,
    rounds: int = 1,
) -> dict:
    """Adapt a layout model to the rooms of ``data_dir`` without labels; register the checkpoint of lowest selection score.

    ``checkpoint``: a ``.pth`` path or ``models:/name@alias`` (default: the shipped checkpoint).
    ``learning_rates``: one fine-tune per rate, taking turns (default ``ADAPT_LEARNING_RATES``: 3e-4, measured);
    the winner is the lowest ``selection`` score (:mod:`mlc.selection`) over all of their
    epochs; the official H_MLC is computed and reported beside it. ``rounds``: self-training
    rounds; each after the first re-labels the rooms with the last round's selected checkpoint
    and fine-tunes it again, and the rounds stop when the selection score stops improving.
    ``poses``: ``metric`` or
    ``up-to-scale`` (default: what the scene list's metadata declares); the scale of an
    up-to-scale room (and of one whose frames give no ``cam_h``) is recovered from the
    boundaries before its pseudo-labels. Returns the JSON summary of ``mlc adapt``.
    """
    scenes = check_arguments(data_dir, split, poses=poses, aggregate=aggregate, selection=selection, rounds=rounds)
    learning_rates = list(learning_rates or ADAPT_LEARNING_RATES)
    logger = get_run_logger()
    work = writable_workdir(workdir)
    tables = str(work / "tables")
    data = str(Path(data_dir).resolve())
    uri = tracking.tracking_uri(work)
    experiment = tracking.experiment_id(uri, work)  # created here, once, before any task writes
    parent = local_checkpoint(checkpoint, uri, work)
    parent_sha = file_sha256(parent)
    tasks = {stage.name: configured(stage.task, work) if stage.cached else stage.task for stage in STAGES}
    progress = Progress()

    up_to_scale = (poses or read_scene_metadata(Path(data), split)["poses"]) == "up-to-scale"
    owner = first_listing(scenes)
    logger.info("%d rooms in %s (split %s, %s poses); checkpoint %s", len(scenes), data, split, "up-to-scale" if up_to_scale else "metric", parent)
    ingested = progress.settle("ingest", {
        room: submit_room_stage(tasks["ingest"], "ingest", tables, room, data, split, room, names, owner, up_to_scale, tables, content_key=keys.ingest_key(split, room, up_to_scale, listed_elsewhere(names, owner, room), room_fingerprint(Path(data), names)))
        for room, names in scenes.items()
    })
    def infer(checkpoint: Path, checkpoint_sha: str, round_tables: str, names: list[str]) -> dict[str, str]:
        return progress.settle("infer", {
            room: submit_room_stage(tasks["infer"], "infer", round_tables, room, data, split, room, ingested[room].frames, str(checkpoint), checkpoint_sha, round_tables, content_key=keys.infer_key(ingested[room].images_key, checkpoint_sha))
            for room in names
        })

    def pseudo_label(checkpoint_sha: str, round_tables: str, scales: dict[str, float]) -> dict[str, str]:
        return progress.settle("pseudo_labels", {
            room: submit_room_stage(
                tasks["pseudo_labels"], "pseudo_labels", round_tables, room, data, split, room, ingested[room].frames, scale, aggregate, round_tables,
                content_key=keys.pseudo_labels_key(ingested[room].images_key, ingested[room].poses_key, scale, checkpoint_sha, aggregate),
            )
            for room, scale in scales.items()
        })

    inferred = infer(parent, parent_sha, tables, list(ingested))
    to_scale = [room for room in inferred if ingested[room].up_to_scale]
    scales = {room: 1.0 for room in inferred if not ingested[room].up_to_scale} | progress.settle(SCALE_STAGE, {
        room: submit_room_stage(tasks[SCALE_STAGE], SCALE_STAGE, tables, room, data, split, room, ingested[room].frames, tables, content_key=keys.scale_key(SCALE_STAGE, ingested[room].images_key, ingested[room].poses_key, parent_sha))
        for room in to_scale
    })
    labelled = pseudo_label(parent_sha, tables, scales)
    rooms = {room: ingested[room].frames for room in sorted(labelled)}
    scales = {room: scales[room] for room in rooms}
    summary: dict[str, Any] = {
        "run_id": None, "experiment_id": experiment, "flow_run_id": str(flow_run.id), "selected_epoch": None, "h_mlc": None, "selection": selection, "selection_score": None, "registered_version": None,
        "champion_version": tracking.champion_version(uri, model_name),
    }
    if to_scale:
        summary["scales"] = {room: scales.get(room) for room in sorted(to_scale)}  # None: unscalable, set aside
    if len(rooms) == 0:
        logger.error("no room could be used; nothing to fine-tune")
        return finish(summary, progress, ingested, tables, uri, work)

    settings = {"epochs": epochs, "batch_size": batch_size, "aggregate": aggregate, "std_floor": std_floor, "selection": selection}
    data_key = keys.data_key(((room, ingested[room].images_key, ingested[room].poses_key, scales[room]) for room in rooms), parent_sha, aggregate)
    fine_tunes: list[FineTune] = []
    pseudo_label_sources = [(str(parent), tables)]
    round_parent, round_key, round_tables, best_score = parent, data_key, tables, None
    for number in range(1, rounds + 1):
        if number > 1:  # re-label every room with the last round's selected checkpoint
            round_parent = Path(best.selected["checkpoint"])
            round_parent_sha = file_sha256(round_parent)
            round_tables = str(work / "rounds" / str(number) / "tables")
            relabelled = pseudo_label(round_parent_sha, round_tables, {room: scales[room] for room in infer(round_parent, round_parent_sha, round_tables, list(rooms))})
            if set(relabelled) != set(rooms):
                logger.error("round %d: some rooms could not be re-labelled; the rounds stop at round %d", number, number - 1)
                break
            round_key = keys.round_key(data_key, number, round_parent_sha)
            pseudo_label_sources.append((str(round_parent), round_tables))
        runs = progress.settle("fine_tune", {
            f"round={number} lr={lr:g}": tasks["fine_tune"].submit(
                data, split, rooms, scales, str(round_parent), settings, lr, number, round_tables, str(work / "runs" / keys.run_folder(round_key, settings, lr)), uri, experiment,
                content_key=keys.fine_tune_key(round_key, settings, lr),
            )
            for lr in learning_rates
        })
        if not runs:
            break
        fine_tunes.extend(runs.values())
        best = min(runs.values(), key=lambda run: run.selected["selection_score"])
        go_on = another_round(best_score, best.selected_epoch, best.selected["selection_score"])
        logger.info("round %d: selection score %.4f (epoch %d, lr %g)%s", number, best.selected["selection_score"], best.selected_epoch, best.lr, "" if go_on or number == rounds else "; no better model: the rounds stop")
        if not go_on:
            break
        best_score = best.selected["selection_score"]
    if not fine_tunes:
        logger.error("every fine-tune failed")
        return finish(summary, progress, ingested, tables, uri, work)
    checkpoints_key = keys.checkpoints_key(run.key for run in fine_tunes)
    progress.settle("score", {
        room: submit_room_stage(
            tasks["score"], "score", tables, room, data, split, room, frames, ingested[room].has_gt, fine_tunes, pseudo_label_sources, aggregate, tables,
            content_key=keys.score_key(ingested[room].files_key, checkpoints_key),
        )
        for room, frames in rooms.items()
    })
    summary["rounds"] = [
        {"round": number, "selection_score": run.selected["selection_score"], "h_mlc": run.selected["h_mlc"], "selected_epoch": run.selected_epoch, "lr": run.lr, "run_id": run.run_id}
        for number, run in best_of_each_round(fine_tunes).items()
    ]
    winner = min(fine_tunes, key=lambda run: run.selected["selection_score"])
    summary.update(run_id=winner.run_id, selected_epoch=winner.selected_epoch, h_mlc=winner.selected["h_mlc"], selection_score=winner.selected["selection_score"], lr=winner.lr, round=winner.round_number)
    registered = progress.settle("register", {"register": tasks["register"].submit(data, split, rooms, scales, winner, str(parent), parent_sha, data_key, tables, uri, str(work), model_name)})
    if "register" not in registered:  # the tracking server is what failed, most likely: the next run draws the pictures
        return finish(summary, progress, ingested, tables, uri, work)
    summary.update({k: registered["register"][k] for k in ("registered_version", "champion_version", "champion_moved")})
    pictured = progress.settle("pictures", {"pictures": tasks["pictures"].submit(
        data, split, rooms, scales, winner, aggregate, tables, str(work / "pictures" / winner.key[:16]), uri, content_key=keys.pictures_key(data_key, checkpoints_key, winner.run_id),
    )})
    summary["pictures"] = pictured.get("pictures", [])
    return finish(summary, progress, ingested, tables, uri, work)


def best_of_each_round(fine_tunes: list[FineTune]) -> dict[int, FineTune]:
    """Per round (in order), its fine-tune whose selected checkpoint has the lowest selection score."""
    best: dict[int, FineTune] = {}
    for run in fine_tunes:
        if run.round_number not in best or run.selected["selection_score"] < best[run.round_number].selected["selection_score"]:
            best[run.round_number] = run
    return dict(sorted(best.items()))


def local_checkpoint(checkpoint: str | None, uri: str, work: Path) -> Path:
    """A checkpoint file for ``--checkpoint``: a path, None (shipped) or ``models:/`` (downloaded into the work directory)."""
    if checkpoint is not None and checkpoint.startswith("models:/"):
        return tracking.download_model(uri, checkpoint, work / "models" / digest(checkpoint)[:16])
    return resolve_checkpoint(checkpoint).resolve()


def run_adapt(task_runner: str = "thread", dask_address: str | None = None, **parameters: Any) -> dict:
    """Run the flow with per-room tasks on threads, or on a Dask cluster (``dask_address``; a local one if None)."""
    if task_runner == "dask":
        from prefect_dask import DaskTaskRunner

        runner = DaskTaskRunner(address=dask_address) if dask_address else DaskTaskRunner()
    else:
        check_choice("task runner", task_runner, TASK_RUNNERS)
        runner = ThreadPoolTaskRunner(max_workers=4)
    return adapt.with_options(task_runner=runner)(**parameters)


def rejected_frames(tables: str, room: str) -> list[dict]:
    """A room's rejected frames with path and reason, from its ``frames`` rows (ingest writes them even when the room fails)."""
    try:
        rows = read_partition(Path(tables), "frames", room).to_pylist()
    except FileNotFoundError:
        return []
    return [{"frame": r["frame"], "path": r["img_path"], "reason": r["reason"]} for r in rows if r["status"] == "rejected"]


def picture_lines(summary: dict, work: Path) -> str:
    """The markdown list of the run's pictures: MLflow artifacts of the run, and files in the work directory."""
    if not summary.get("pictures"):
        return ""
    folder = work / "pictures"
    lines = "\n".join(f"- `{artifact}`" for artifact in summary["pictures"])
    return f"\n## Pictures\n\nIn the artifacts of MLflow run {tracking.run_link(summary['tracking_uri'], summary['experiment_id'], summary['run_id'])} (and under `{folder}`):\n\n{lines}\n"


def finish(summary: dict, progress: Progress, ingested: dict[str, IngestedRoom], tables: str, uri: str, work: Path) -> dict:
    """Complete the summary and publish the Prefect artifacts (a per-room table and a markdown summary)."""
    rooms = list(ingested) + [room for room in progress.failed_rooms if room not in ingested]
    rejected = {room: rejected_frames(tables, room) for room in rooms}
    summary.update(
        stages={stage: asdict(counts) for stage, counts in progress.stages.items()},
        failed_rooms=[{"room": room, "reason": reason} for room, reason in progress.failed_rooms.items()],
        failed_tasks=progress.failed_tasks,
        rejected=[entry for entries in rejected.values() for entry in entries],
        tracking_uri=uri,
        workdir=str(work),
    )
    room_rows = [
        {"room": room, "status": "failed" if room in progress.failed_rooms else "ok", "frames": len(ingested[room].frames) if room in ingested else 0,
         "rejected_frames": len(rejected[room]), "reason": progress.failed_rooms.get(room, "")}
        for room in rooms
    ]
    create_table_artifact(key="adapt-rooms", table=room_rows, description="Rooms of this adaptation run")
    stage_lines = "\n".join(f"| {stage} | {c['computed']} | {c['cached']} | {c['failed']} |" for stage, c in summary["stages"].items())
    create_markdown_artifact(
        key="adapt-summary",
        markdown=(
            f"# Adaptation\n\nMLflow run {tracking.run_link(uri, summary['experiment_id'], summary['run_id'])}, selected epoch {summary['selected_epoch']}, "
            f"selection score ({summary['selection']}) {summary['selection_score']}, H_MLC {summary['h_mlc']}, registered version {summary['registered_version']}, champion {summary['champion_version']}.\n\n"
            f"| stage | computed | cached | failed |\n|---|---:|---:|---:|\n{stage_lines}\n"
            + picture_lines(summary, work)
        ),
    )
    return summary
