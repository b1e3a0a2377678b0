"""The stages of the flow ``adapt`` (architecture section 7): the per-run tasks (fine-tune, register,
pictures) and the declaration of every stage, in order (``STAGES``); the per-room tasks are in
:mod:`flows.room_stages`.

Every stage but register and floor_plan (a folder published whole, skipped when its ``coverage.json``
says it holds these layouts already) is cached on the content hash of what it reads (``content_key``, the
functions of :mod:`flows.keys`) plus the task's source, never the run id, so a new flow run hits
the cache of the last one; transient errors (I/O, a tracking server that does not answer) retry
with backoff, while a room that breaks a rule of the format or a full disk fails at once
(:mod:`flows.tasking`). The tasks are thin: the work is in :mod:`mlc`, MLflow in :mod:`flows.tracking`.
"""

from __future__ import annotations

import contextlib
import functools
import json
import threading
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from prefect import get_run_logger, task
from prefect.client.orchestration import get_client
from prefect.concurrency.sync import concurrency
from prefect.exceptions import ObjectNotFound

from flows import tracking
from flows.code import stage_code
from flows.records import FineTune, RunRooms
from flows.room_stages import (
    align_rooms,
    infer_rooms,
    ingest_rooms,
    layout_rooms,
    pseudo_label_rooms,
    read_boundaries,
    read_pseudo_labels,
    reload_room,
    reload_rooms,
    scale_rooms,
    score_rooms,
)
from flows.tasking import CONTENT, RETRIES
from mlc.atomic import publish_folder, write_text_atomic
from mlc.floor_plan import layout_file_paths, write_layout_files
from mlc.inference import best_device, predict_boundaries, room_predictions
from mlc.models.checkpoints import file_sha256, load_horizonnet
from mlc.pictures import room_pictures
from mlc.scenes.mvl import Room
from mlc.selection import champion_score
from mlc.tables import boundaries_table, ground_truth_by_epoch, predictions_of, read_partition, write_partition
from mlc.training.self_training import EpochScore, SelfTrainingConfig, dataset_score, self_train

SCALE_STAGE = "scale"
PICTURED_ROOMS = 3  # rooms drawn per run: the first names in sorted order
FINE_TUNE_LIMIT = "mlc-fine-tune"  # Prefect global concurrency limits
REGISTRY_LIMIT = "mlc-registry"
# A held slot is a lease the holder renews; a holder that died (a killed worker) frees its slot when the lease ends,
# after this long instead of Prefect's 300 s, in which every other fine-tune would wait.
SLOT_LEASE_S = 60.0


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


@contextlib.contextmanager
def defined_limit(name: str) -> Iterator[None]:
    """One slot of the Prefect global concurrency limit ``name`` where the server defines it
    (infra/stack.sh does); nothing where it does not, as on a temporary server, of which Prefect
    would warn at every fine-tune and registration."""
    try:
        with get_client(sync_client=True) as client:
            client.read_global_concurrency_limit_by_name(name)
    except ObjectNotFound:
        yield
        return
    with concurrency(name, occupy=1, strict=False, lease_duration=SLOT_LEASE_S):
        yield


@task(task_run_name="fine-tune-round{round_number}-lr{config.lr}", cache_policy=CONTENT, **RETRIES)
def fine_tune(
    rooms: RunRooms,
    checkpoint: str,
    config: SelfTrainingConfig,
    round_number: int,
    tables: str,
    out_dir: str,
    uri: str,
    experiment: str,
    content_key: str,
) -> FineTune:
    """360-MLC self-training of one configuration in one round (from ``checkpoint``, on the
    pseudo-labels in ``tables``), logged as an MLflow run (epoch by epoch).

    ``out_dir`` is named by :func:`flows.keys.run_folder` (the round's data, the settings and the
    code), so a fine-tune killed part-way resumes there after its last completed epoch (and continues
    its MLflow run) on the next flow run.

    Long because it is one MLflow run's life: started or resumed, trained and logged epoch by epoch, closed."""
    logger = get_run_logger()
    loaded = reload_rooms(rooms)
    pseudo = {name: read_pseudo_labels(tables, room) for name, room in loaded.items()}
    # The round's boundaries are its starting model's predictions, epoch 0's: not predicted again.
    start_sha = file_sha256(Path(checkpoint))
    known = {
        name: phi
        for name, frames in rooms.frames.items()
        if (phi := predictions_of(Path(tables), name, frames, start_sha)) is not None
    }
    run_name = f"adapt-lr{config.lr:g}" if round_number == 1 else f"adapt-round{round_number}-lr{config.lr:g}"
    run_id = tracking.open_run(
        uri, experiment, content_key, run_name, {"data_dir": rooms.data_dir, "split": rooms.split}, out_dir
    )
    settings = {k: v for k, v in asdict(config).items() if k != "augmentation"}
    tracking.log_params(
        uri,
        run_id,
        {
            **settings,
            "checkpoint": checkpoint,
            "round": round_number,
            "rooms": len(rooms.frames),
            "frames": sum(map(len, rooms.frames.values())),
        },
    )

    def report(entry: EpochScore) -> None:
        logger.info(
            "lr %g epoch %d/%d: loss %.4f, selection score (%s) %.4f, H_MLC %.4f bits (%.0f s)",
            config.lr,
            entry.epoch,
            config.epochs,
            entry.loss,
            config.selection,
            entry.selection_score,
            entry.h_mlc,
            entry.seconds,
        )

    log_epoch = tracking.EpochLog(uri, run_id, report)
    with tracking.finished_run(uri, run_id):
        # One fine-tune at a time per Prefect server when the limit exists (infra/stack.sh creates it); none otherwise.
        # The model is built in turn too: building one draws its initial weights from torch's generator.
        with IN_PROCESS_FINE_TUNE, defined_limit(FINE_TUNE_LIMIT):
            model = load_horizonnet(Path(checkpoint)).to(best_device())
            record = self_train(
                model,
                loaded,
                pseudo,
                Path(out_dir),
                config,
                metadata={"parent": checkpoint},
                on_epoch=log_epoch,
                start_predictions=known,
            )
        for entry in record.epochs:  # epochs an interrupted run completed but could not log
            log_epoch(entry)
        tracking.client(uri).set_tag(run_id, "selected_epoch", str(record.selected_epoch))
    predictions = keep_predictions(record.selected, loaded, Path(out_dir) / "tables", content_key)
    epochs = [
        {
            "epoch": e.epoch,
            "loss": e.loss,
            "h_mlc": e.h_mlc,
            "selection_score": e.selection_score,
            "checkpoint": str(e.checkpoint),
            "room_h_mlc": e.room_h_mlc,
            "room_selection_score": e.room_selection_score,
        }
        for e in record.epochs
    ]
    return FineTune(
        key=content_key,
        run_id=run_id,
        lr=config.lr,
        epochs=epochs,
        selected_epoch=record.selected_epoch,
        selection=config.selection,
        round_number=round_number,
        predictions=predictions,
    )


def keep_predictions(selected: EpochScore, rooms: dict[str, Room], tables: Path, content_key: str) -> str:
    """Write the ``boundaries`` rows of the checkpoint ``selected`` (its predictions of the rooms, made to score it)
    into ``tables``; the folder, or "" when they are not in memory (an epoch resumed from its file)."""
    kept = [name for name in rooms if name in selected.predictions]
    sha = file_sha256(selected.checkpoint) if kept else ""
    for name in kept:
        frames = [frame.name for frame in rooms[name].frames]
        write_partition(
            tables, "boundaries", name, boundaries_table(name, frames, selected.predictions[name], sha), [content_key]
        )
    return str(tables) if kept else ""


@task(task_run_name="register", **RETRIES)
def register(
    rooms: RunRooms,
    winner: FineTune,
    parent: str,
    parent_sha: str,
    data_key: str,
    tables: str,
    uri: str,
    workdir: str,
    model_name: str,
) -> dict:
    """Log GT metrics where labels exist; register the winner; ``champion`` moves only for a lower
    selection score (of the same name) on the same rooms.

    Long because registration is one critical section under the registry's lock: log, register, compare, move the
    aliases."""
    for run_id, by_epoch in ground_truth_by_epoch(Path(tables), rooms.frames).items():
        tracking.log_ground_truth(uri, run_id, by_epoch)
    best = winner.selected
    tags = {
        "data_dir": rooms.data_dir,
        "split": rooms.split,
        "rooms": ",".join(sorted(rooms.frames)),
        "data_key": data_key,
        "parent_checkpoint": parent,
        "parent_sha256": parent_sha,
        "round": str(winner.round_number),
        "epoch": str(best["epoch"]),
        "lr": f"{winner.lr:g}",
        "h_mlc": repr(float(best["h_mlc"])),
    }
    # Reading the champion, comparing and moving the alias is one step (compare-and-set): two
    # runs registering at once would otherwise both compare against the same old champion. The
    # file lock covers processes sharing the work directory, the Prefect limit (when it exists)
    # runs sharing a Prefect server.
    with defined_limit(REGISTRY_LIMIT), tracking.registry_lock(Path(workdir)):
        current = tracking.champion_version(uri, model_name)

        def rescore() -> float:
            path = tracking.download_model(
                uri, f"models:/{model_name}/{current}", Path(workdir) / "models" / model_name / current
            )
            loaded = reload_rooms(rooms)
            return dataset_score(
                winner.selection, loaded, room_predictions(load_horizonnet(path).to(best_device()), loaded)
            )

        champion = (
            None
            if current is None
            else champion_score(
                tracking.client(uri).get_model_version(model_name, current).tags, data_key, winner.selection, rescore
            )
        )
        result = tracking.register_winner(
            uri,
            winner.run_id,
            Path(best["checkpoint"]),
            tags,
            winner.selection,
            best["selection_score"],
            champion,
            model_name,
        )
    return asdict(result)


@task(task_run_name="pictures", cache_policy=CONTENT, **RETRIES)
def picture_rooms(
    rooms: RunRooms, winner: FineTune, aggregate: str, tables: str, out_dir: str, uri: str, content_key: str
) -> list[str]:
    """Pictures of a few rooms, logged to the winner's MLflow run under ``pictures/``: density maps
    before and after adaptation, the pseudo-labels on a panorama, floor plans, H_MLC per epoch."""
    mlflow = tracking.client(uri)
    model = load_horizonnet(Path(winner.selected["checkpoint"])).to(best_device())
    artifacts = []
    for name in sorted(rooms.frames)[:PICTURED_ROOMS]:
        room = reload_room(rooms.frames_dir, rooms.split, name, rooms.frames[name], rooms.scales[name])
        before = read_boundaries(tables, name)
        epochs = None  # a room whose scoring failed gets no H_MLC curve
        with contextlib.suppress(FileNotFoundError):
            scores = read_partition(Path(tables), "scores", name).to_pandas()
            scores = scores[scores["run_id"] == winner.run_id].sort_values("epoch")
            epochs = [
                {
                    "epoch": int(r.epoch),
                    "h_mlc": float(r.h_mlc),
                    "selection_score": float(r.selection_score),
                    **({"iou_2d": float(r.iou_2d)} if np.isfinite(r.iou_2d) else {}),
                }
                for r in scores.itertuples()
            ] or None
        pictures = room_pictures(
            room,
            before,
            np.stack(predict_boundaries(model, room.frames)),
            Path(out_dir),
            pseudo_from="before",
            aggregate=aggregate,
            epochs=epochs,
            selected_epoch=winner.selected_epoch,
            selection=winner.selection,
        )
        for path in pictures.values():
            mlflow.log_artifact(winner.run_id, str(path), "pictures")
            artifacts.append(f"pictures/{path.name}")
    return artifacts


COVERAGE_FILE = "coverage.json"


@task(task_run_name="floor-plan", **RETRIES)
def floor_plan(tables: str, rooms: list[str], out_dir: str, coverage: dict, title: str) -> dict[str, str]:
    """The floor plan (GeoJSON, SVG, glTF) and the HorizonNet JSON of the rooms' ``layouts`` rows, with
    ``coverage.json`` (``coverage``: the rooms, the data's key and the model they cover), published as one folder at
    ``out_dir`` (:func:`mlc.atomic.publish_folder`). A folder that already covers the same layouts (its
    ``plan_key``) is kept as it is."""
    link = Path(out_dir)
    with contextlib.suppress(OSError, ValueError):
        if json.loads((link / COVERAGE_FILE).read_text())["plan_key"] == coverage["plan_key"]:
            return layout_file_paths(link)

    def fill(folder: Path) -> None:
        properties = {"model": coverage["model"], "model_sha256": coverage["model_sha256"]}
        write_layout_files(folder, Path(tables), rooms, properties, title)
        write_text_atomic(folder / COVERAGE_FILE, json.dumps(coverage, indent=1, sort_keys=True) + "\n")

    publish_folder(link, fill)
    return layout_file_paths(link)


@dataclass(frozen=True)
class Stage:
    """One stage of the flow (architecture section 7), in order.

    ``per_room``: tasks of chunks of rooms (a failure sets that room aside) or one per run.
    ``table``: the room table a per-room stage writes (its rows carry their keys: rows replaced or
    removed are written again). ``summary``: whether the JSON summary counts it always, only when
    it ran (scale: some room's poses are up to scale), or never (the pictures). ``cached``: its
    results and cache records live in the work directory. ``code``: the digest of the code the
    task can run, the library's included (:func:`flows.code.stage_code`), part of every key of the stage."""

    name: str
    task: Any
    per_room: bool
    table: str | None = None
    summary: Literal["always", "when run", "never"] = "always"
    cached: bool = True

    @functools.cached_property
    def code(self) -> str:
        return stage_code(self.task)


STAGES = (
    Stage("ingest", ingest_rooms, per_room=True, table="frames"),
    Stage("align", align_rooms, per_room=True, table="alignment", summary="when run"),
    Stage("infer", infer_rooms, per_room=True, table="boundaries"),
    Stage(SCALE_STAGE, scale_rooms, per_room=True, table="frames", summary="when run"),
    Stage("pseudo_labels", pseudo_label_rooms, per_room=True, table="pseudo_labels"),
    Stage("fine_tune", fine_tune, per_room=False),
    Stage("score", score_rooms, per_room=True, table="scores"),
    Stage("register", register, per_room=False, cached=False),  # compares with the registry as it is now
    Stage("layouts", layout_rooms, per_room=True, table="layouts"),
    Stage(
        "floor_plan", floor_plan, per_room=False, summary="never", cached=False
    ),  # reads the layouts rows as they are now
    Stage("pictures", picture_rooms, per_room=False, summary="never"),
)
STAGE = {stage.name: stage for stage in STAGES}
