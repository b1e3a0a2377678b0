"""The per-room stages of the flow ``adapt`` (architecture section 7) as Prefect tasks: ingest, infer,
scale, pseudo-label and score, each task a chunk of rooms with per-room semantics inside it
(:func:`flows.tasking.each_room`): a room's rows carry its key, a room that breaks a rule of the
format (:class:`InvalidInput`) is set aside with its reason, and a room whose rows are current
is reused. The tasks are thin: the work is in :mod:`mlc`.
"""

from __future__ import annotations

import contextlib
import functools
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from prefect import get_run_logger, task

from flows import keys
from flows.keys import digest
from flows.records import RunRooms, StageInputs
from flows.tasking import CONTENT, RETRIES, RoomJob, RoomOutcome, each_room, reuse_partition
from mlc.align import copy_frame_files, tilt_row, upright_image_path, write_upright_image
from mlc.camera_heights import with_consistent_heights
from mlc.evaluation import evaluate_rooms, score_predictions
from mlc.inference import best_device, predict_boundaries
from mlc.layouts import room_layouts_table
from mlc.models.checkpoints import file_sha256, load_horizonnet
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.scale import recover_scale
from mlc.scenes.files import InvalidInput
from mlc.scenes.mvl import Room, load_room
from mlc.tables import (
    boundaries_table,
    boundary_columns,
    frames_table,
    frames_with_scale,
    partition_notes,
    partition_path,
    partition_provenance,
    predictions_of,
    pseudo_label_kind,
    pseudo_labels_table,
    read_partition,
    scores_table,
    write_partition,
)
from mlc.training.self_training import RoomPseudoLabels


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
    loaded, rejected = load_room(
        Path(data_dir), split, room, list(frames), {name: room for name in frames}, decode_images=False
    )
    if loaded is None or rejected:
        raise InvalidInput(f"room {room} changed on disk since ingest: {[asdict(r) for r in rejected]}")
    return loaded if scale == 1.0 else loaded.rescaled(scale)


def reload_rooms(rooms: RunRooms) -> dict[str, Room]:
    """Every room of a run, scaled (:func:`reload_room`)."""
    return {
        name: reload_room(rooms.frames_dir, rooms.split, name, frames, rooms.scales[name])
        for name, frames in rooms.frames.items()
    }


def ingest_room(inputs: StageInputs, tables: str, job: RoomJob) -> IngestedRoom:
    """Validate one room (its listed frames, and the room listing each first) and write its
    ``frames`` rows (rejected frames with their reasons), with what ingest hands on."""
    room = job.room
    loaded, rejected = load_room(
        Path(inputs.data_dir), inputs.split, room, list(job.inputs.frames), job.inputs.listed_by
    )
    frames = list(loaded.frames) if loaded else []
    up_to_scale = loaded is not None and loaded.needs_scale(inputs.declared_up_to_scale)
    image_sha = {f.name: file_sha256(f.image_path) for f in frames}
    ingested = (
        None
        if loaded is None
        else IngestedRoom(
            room=room,
            frames=tuple(f.name for f in frames),
            files_key=job.key,
            images_key=keys.images_key((f.name, image_sha[f.name]) for f in frames),
            poses_key=keys.poses_key((f.name, f.geometry.to_json()) for f in frames),
            has_gt=any(f.label_path is not None for f in frames),
            up_to_scale=up_to_scale,
        )
    )
    outcome = {"ingested": asdict(ingested)} if ingested else {"rejected": rejected[-1].reason}
    rows = frames_table(
        room, frames, [r for r in rejected if r.kind == "frame"], image_sha, scale=None if up_to_scale else 1.0
    )
    write_partition(Path(tables), "frames", room, rows, provenance=[job.key], notes={INGEST_NOTE: json.dumps(outcome)})
    for rejection in rejected:
        get_run_logger().warning(
            "rejected %s %s (%s): %s", rejection.kind, rejection.name, rejection.path, rejection.reason
        )
    if ingested is None:
        raise RoomRejected(outcome["rejected"])
    return ingested


INGEST_NOTE = "mlc.ingest"  # the frames file's note of what ingest handed on, so a reused room needs no validation


def reuse_ingest(tables: str, job: RoomJob) -> RoomOutcome:
    outcome = json.loads(partition_notes(Path(tables), "frames", job.room)[INGEST_NOTE])
    if "rejected" in outcome:
        return RoomOutcome(error=outcome["rejected"], reused=True)
    return RoomOutcome(
        result=IngestedRoom(**{**outcome["ingested"], "frames": tuple(outcome["ingested"]["frames"])}), reused=True
    )


@task(task_run_name="ingest-{label}", cache_policy=CONTENT, **RETRIES)
def ingest_rooms(
    inputs: StageInputs, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """Ingest a chunk of rooms (:func:`ingest_room`)."""
    return each_room(
        jobs, tables, "frames", lambda job: ingest_room(inputs, tables, job), lambda job: reuse_ingest(tables, job)
    )


def align_room(inputs: StageInputs, tables: str, job: RoomJob) -> str:
    """Write the upright copy of one room's valid frames into ``inputs.upright_dir`` (:mod:`mlc.align`) and its
    ``alignment`` rows: per frame the tilt taken out and the SHA-256 of the image it came from (ingest's), so that
    a frame whose image is unchanged is not aligned again when its room changes (a frame added, a pose edited).
    Geometry and labels are copied each time: they are what changed."""
    room = reload_room(inputs.data_dir, inputs.split, job.room, job.inputs.frames)
    out_dir = Path(inputs.upright_dir)
    ingested = read_partition(Path(tables), "frames", job.room).to_pydict()
    image_sha = dict(zip(ingested["frame"], ingested["img_sha256"]))
    before = rows_by_frame(tables, "alignment", job.room)
    rows = []
    for frame in room.frames:
        row = before.get(frame.name)
        if (
            row is None
            or row["img_sha256"] != image_sha[frame.name]
            or not upright_image_path(frame, out_dir).is_file()
        ):
            tilt = write_upright_image(frame, out_dir)
            row = tilt_row(job.room, frame.name, tilt) | {"img_sha256": image_sha[frame.name]}
        copy_frame_files(frame, out_dir)
        rows.append({"room": job.room} | row)  # rows kept from before rooms were named in them get the name too
    return str(write_partition(Path(tables), "alignment", job.room, pa.Table.from_pylist(rows), provenance=[job.key]))


def rows_by_frame(tables: str, table: str, room: str) -> dict[str, dict]:
    """A room's rows of ``table`` by frame name; none when the room has no rows yet."""
    if not partition_path(Path(tables), table, room).is_file():
        return {}
    return {row["frame"]: row for row in read_partition(Path(tables), table, room).to_pylist()}


@task(task_run_name="align-{label}", cache_policy=CONTENT, **RETRIES)
def align_rooms(
    inputs: StageInputs, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """Turn a chunk of rooms' panoramas upright (:func:`align_room`)."""
    return each_room(
        jobs, tables, "alignment", lambda job: align_room(inputs, tables, job), reuse_partition(tables, "alignment")
    )


@task(task_run_name="infer-{label}", cache_policy=CONTENT, **RETRIES)
def infer_rooms(
    inputs: StageInputs, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """Predict the boundaries of a chunk of rooms with one checkpoint, loaded once for the chunk;
    write each room's ``boundaries`` rows."""
    model = functools.cache(lambda: load_horizonnet(Path(inputs.checkpoint)).to(best_device()))

    def infer(job: RoomJob) -> str:
        frames = job.inputs.frames
        phi = np.stack(predict_boundaries(model(), reload_room(inputs.data_dir, inputs.split, job.room, frames).frames))
        return str(
            write_partition(
                Path(tables),
                "boundaries",
                job.room,
                boundaries_table(job.room, list(frames), phi, inputs.checkpoint_sha),
                provenance=[job.key],
            )
        )

    return each_room(jobs, tables, "boundaries", infer, reuse_partition(tables, "boundaries"))


def read_boundaries(tables: str, room: str) -> np.ndarray:
    return boundary_columns(read_partition(Path(tables), "boundaries", room), "phi")


def scale_room(inputs: StageInputs, tables: str, job: RoomJob) -> float:
    """Recover an up-to-scale room's scale from its boundaries; record it in the room's
    ``frames`` rows, and under its key (:func:`scale_note`) beside the scales of other keys."""
    loaded = reload_room(inputs.data_dir, inputs.split, job.room, job.inputs.frames)
    estimate = recover_scale(read_boundaries(tables, job.room), loaded.poses, loaded.cam_h)
    if estimate.scale is None:
        raise RoomUnscalable(f"unscalable: {estimate.reason}")
    previous = read_partition(Path(tables), "frames", job.room)
    write_partition(
        Path(tables),
        "frames",
        job.room,
        frames_with_scale(previous, estimate.scale),
        provenance=[*partition_provenance(Path(tables), "frames", job.room), job.key],
        notes={scale_note(job.key): repr(estimate.scale)},
    )
    get_run_logger().info("room %s: scale %.4g", job.room, estimate.scale)
    return estimate.scale


def scale_note(key: str) -> str:
    """The note of a room's ``frames`` file that holds the scale recovered under ``key``: the provenance keeps every
    key that scaled the room (checkpoint A, then B, then A again), so each key's scale is kept apart."""
    return f"scale {key}"


def reuse_scale(tables: str, job: RoomJob) -> RoomOutcome:
    """The scale recovered under this job's key; the ``frames`` rows say it again if another key's scale was
    written since."""
    scale = float(partition_notes(Path(tables), "frames", job.room)[scale_note(job.key)])
    rows = read_partition(Path(tables), "frames", job.room)
    if {s for s in rows.column("scale").to_pylist() if s is not None} != {scale}:
        write_partition(
            Path(tables),
            "frames",
            job.room,
            frames_with_scale(rows, scale),
            provenance=partition_provenance(Path(tables), "frames", job.room),
        )
    return RoomOutcome(result=scale, reused=True)


@task(task_run_name="scale-{label}", cache_policy=CONTENT, **RETRIES)
def scale_rooms(
    inputs: StageInputs, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """Recover the scale of a chunk of up-to-scale rooms (:func:`scale_room`)."""
    return each_room(
        jobs, tables, "frames", lambda job: scale_room(inputs, tables, job), lambda job: reuse_scale(tables, job)
    )


@task(task_run_name="pseudo-labels-{label}", cache_policy=CONTENT, **RETRIES)
def pseudo_label_rooms(
    inputs: StageInputs, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """Multi-view pseudo-labels of a chunk of rooms from their boundaries (and each room's scale); write each
    room's ``pseudo_labels`` rows."""

    def pseudo_label(job: RoomJob) -> str:
        frames = job.inputs.frames
        loaded = reload_room(inputs.data_dir, inputs.split, job.room, frames, job.inputs.scale)
        boundaries = read_boundaries(tables, job.room)
        if inputs.refine_heights:
            loaded = with_consistent_heights(loaded, boundaries)
        labels = multiview_pseudo_labels(boundaries, loaded.poses, loaded.cam_h, inputs.aggregate)
        rows = pseudo_labels_table(
            job.room, list(frames), labels.phi, labels.std, labels.support, digest(inputs.aggregate)
        )
        return str(write_partition(Path(tables), "pseudo_labels", job.room, rows, provenance=[job.key]))

    return each_room(jobs, tables, "pseudo_labels", pseudo_label, reuse_partition(tables, "pseudo_labels"))


@task(task_run_name="layouts-{label}", cache_policy=CONTENT, **RETRIES)
def layout_rooms(
    inputs: StageInputs, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """The ``layouts`` rows of a chunk of rooms (at their scales) by one model, loaded once for the chunk if it has to
    predict (its predictions are read from ``inputs.known_boundaries`` where they are there): every frame's layout and
    the room's fused footprint (:mod:`mlc.layouts`)."""
    model = functools.cache(lambda: load_horizonnet(Path(inputs.checkpoint)).to(best_device()))

    def lay_out(job: RoomJob) -> str:
        scale = job.inputs.scale
        room = reload_room(inputs.data_dir, inputs.split, job.room, job.inputs.frames, scale)
        known = (
            predictions_of(Path(inputs.known_boundaries), job.room, job.inputs.frames, inputs.checkpoint_sha)
            if inputs.known_boundaries
            else None
        )
        phi = known if known is not None else np.stack(predict_boundaries(model(), room.frames))
        return str(
            write_partition(
                Path(tables),
                "layouts",
                job.room,
                room_layouts_table(room, phi, inputs.aggregate, inputs.checkpoint_sha, scale, inputs.refine_heights),
                provenance=[job.key],
            )
        )

    return each_room(jobs, tables, "layouts", lay_out, reuse_partition(tables, "layouts"))


def read_pseudo_labels(tables: str, room: Room) -> RoomPseudoLabels:
    rows = read_partition(Path(tables), "pseudo_labels", room.name)
    if rows.column("frame").to_pylist() != [f.name for f in room.frames]:
        raise InvalidInput(f"pseudo-labels of room {room.name} do not match its frames")
    return RoomPseudoLabels(room=room, phi=boundary_columns(rows, "phi"), std=boundary_columns(rows, "std"))


@task(task_run_name="score-{label}", cache_policy=CONTENT, **RETRIES)
def score_rooms(
    inputs: StageInputs, tables: str, jobs: list[RoomJob], label: str, content_key: str
) -> dict[str, RoomOutcome]:
    """The ``scores`` rows of a chunk of rooms: the selection score and H_MLC of every checkpoint
    (``inputs.fine_tunes``), and GT metrics where labels exist, also of the pseudo-labels the
    fine-tunes learned from (``inputs.pseudo_labels``: per round, the checkpoint that predicted
    them and the tables holding them).

    The labels are read here only, after training and selection: nothing downstream of this
    table trains or selects. Each checkpoint is loaded once per chunk, for the GT metrics of
    every labelled room the chunk computes.
    """
    labelled: dict[str, Room] = {}
    for job in jobs:
        if job.inputs.has_gt and job.key not in partition_provenance(Path(tables), "scores", job.room):
            with contextlib.suppress(InvalidInput):  # each_room reports it, room by room
                labelled[job.room] = reload_room(inputs.data_dir, inputs.split, job.room, job.inputs.frames)
    ground_truth: dict[tuple[str, str], dict] = {}
    for checkpoint in (
        dict.fromkeys(entry["checkpoint"] for run in inputs.fine_tunes for entry in run.epochs) if labelled else ()
    ):
        model = load_horizonnet(Path(checkpoint)).to(best_device())
        ground_truth |= {
            (room, checkpoint): evaluate_rooms(model, {room: loaded}).labelled_metrics()
            for room, loaded in labelled.items()
        }

    def score(job: RoomJob) -> str:
        room = job.room
        loaded = (
            (labelled.get(room) or reload_room(inputs.data_dir, inputs.split, room, job.inputs.frames))
            if job.inputs.has_gt
            else None
        )
        rows = [
            {
                "run_id": run.run_id,
                "checkpoint": entry["checkpoint"],
                "epoch": entry["epoch"],
                "room": room,
                "h_mlc": entry["room_h_mlc"][room],
                "selection": run.selection,
                "selection_score": entry["room_selection_score"][room],
                **ground_truth.get((room, entry["checkpoint"]), {}),
            }
            for run in inputs.fine_tunes
            for entry in run.epochs
        ]
        for parent, round_tables in inputs.pseudo_labels if loaded is not None else []:
            pseudo = read_pseudo_labels(round_tables, loaded)
            metrics = score_predictions({room: loaded}, {room: pseudo.phi}).labelled_metrics()
            if metrics:
                rows.append(
                    {"checkpoint": parent, "room": room, "kind": pseudo_label_kind(inputs.aggregate), **metrics}
                )
        return str(write_partition(Path(tables), "scores", room, scores_table(rows), provenance=[job.key]))

    return each_room(jobs, tables, "scores", score, reuse_partition(tables, "scores"))
