"""The cache keys of the flow's stages: what each stage's result depends on, one function each.

A stage's task is cached on its key (``content_key``, architecture section 7) and its table rows carry
the key as provenance, so a stage recomputes exactly when something it reads, or the code it runs
(:mod:`flows.code`), has changed, and a table whose rows another run overwrote is recomputed. Each
function below names those inputs; changing a recipe invalidates every cache built with it, which
``tests/test_keys.py`` guards.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Iterable


def digest(*parts: object) -> str:
    """SHA-256 of JSON-encodable parts."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def ingest_key(split: str, room: str, up_to_scale: bool, listed_elsewhere: list[str], fingerprint: str) -> str:
    """A room's ingest: its scene-list entry (and the frames another room lists first), the files' fingerprint, the pose
    kind."""
    return digest("ingest", split, room, up_to_scale, listed_elsewhere, fingerprint)


def images_key(image_sha: Iterable[tuple[str, str]]) -> str:
    """A room's images: (frame, SHA-256 of its image) pairs."""
    return digest(list(image_sha))


def poses_key(geometry: Iterable[tuple[str, dict]]) -> str:
    """A room's poses: (frame, its geometry as written) pairs."""
    return digest(list(geometry))


def align_key(files: str) -> str:
    """Of a room's upright copy: every file of the room (its images, and the geometry and labels copied beside them)."""
    return digest("align", files)


def upright_images_key(images: str, align_code: str) -> str:
    """Of a room's upright images, in the place of its images' key for the stages that read them: the images and the
    code that turned them upright."""
    return digest("upright", images, align_code)


def infer_key(images: str, checkpoint_sha: str) -> str:
    """A room's predictions: its images and the checkpoint that predicts them."""
    return digest("infer", images, checkpoint_sha)


def scale_key(stage: str, images: str, poses: str, checkpoint_sha: str) -> str:
    """A room's recovered scale: images, poses and the checkpoint whose boundaries it is recovered from."""
    return digest(stage, images, poses, checkpoint_sha)


def heights_part(refine_heights: bool) -> list[str]:
    """What re-estimated camera heights add to a key: nothing without them, so that keys made before the option
    existed still hold."""
    return ["consistent camera heights"] if refine_heights else []


def pseudo_labels_key(
    images: str, poses: str, scale: float, checkpoint_sha: str, aggregate: str, refine_heights: bool = False
) -> str:
    """A room's pseudo-labels: the predictions' inputs, the room's scale, the aggregate and whether the camera
    heights were re-estimated."""
    return digest("pseudo_labels", images, poses, scale, checkpoint_sha, aggregate, *heights_part(refine_heights))


def layouts_key(
    images: str, poses: str, scale: float, checkpoint_sha: str, aggregate: str, refine_heights: bool = False
) -> str:
    """A room's layouts: its images and poses, its scale, the model that lays it out, the aggregate of its
    consensus and whether the camera heights were re-estimated."""
    return digest("layouts", images, poses, scale, checkpoint_sha, aggregate, *heights_part(refine_heights))


def room_rows_key(stage_key: str, code: str) -> str:
    """A room's rows of a per-room stage: its stage key and the code of the stage that writes them."""
    return digest("rows", stage_key, code)


def chunk_key(room_keys: Iterable[str]) -> str:
    """A task of a per-room stage: the row keys of its rooms, in order."""
    return digest("chunk", list(room_keys))


def data_key(
    rooms: Iterable[tuple[str, str, str, float]], parent_sha: str, aggregate: str, refine_heights: bool = False
) -> str:
    """Everything a fine-tune learns from: per room (name, images, poses, scale), the parent checkpoint, the
    aggregate, and whether the pseudo-labels' camera heights were re-estimated."""
    return digest(list(rooms), parent_sha, aggregate, *heights_part(refine_heights))


def round_key(data: str, number: int, parent_sha: str) -> str:
    """A self-training round after the first: the data, the round, and the checkpoint that re-labelled it."""
    return digest(data, number, parent_sha)


def fine_tune_key(round_data: str, settings: dict, code: str) -> str:
    """One fine-tune: its round's data, every training setting (the fields of its ``SelfTrainingConfig``, learning rate
    included) and the code it runs."""
    return digest("fine_tune", round_data, settings, code)


def capture_key(data_dir: Path, split: str) -> str:
    """The key of one capture folder's split (its absolute path): its Prefect resource, and its folder in the work
    directory."""
    return digest(str(data_dir), split)[:16]


def capture_folder(workdir: Path, data_dir: Path, split: str) -> Path:
    """Where a work directory keeps what it derives from one capture folder's split: its tables, its rounds' tables,
    its floor plan and its watcher's records, ``<workdir>/captures/<folder name>-<split>-<key>``. Two folders whose
    rooms share names never share rows."""
    readable = re.sub(r"[^\w.-]+", "_", Path(data_dir).name) or "captures"
    return Path(workdir) / "captures" / f"{readable}-{split}-{capture_key(data_dir, split)[:8]}"


def run_folder(round_data: str, settings: dict, code: str) -> str:
    """The name of a fine-tune's checkpoint folder (under ``<workdir>/runs``): a fine-tune resumes there only with the
    same code."""
    return digest(round_data, settings, code)[:16]


def checkpoints_key(fine_tune_keys: Iterable[str]) -> str:
    """Every checkpoint of a run's fine-tunes."""
    return digest(list(fine_tune_keys))


def score_key(files: str, checkpoints: str) -> str:
    """A room's scores: its files (with labels) and the checkpoints scored."""
    return digest("score", files, checkpoints)


def pictures_key(data: str, checkpoints: str, winner_run_id: str, code: str) -> str:
    """The run's pictures: the data, the checkpoints, the winner they draw and the code that draws them."""
    return digest("pictures", data, checkpoints, winner_run_id, code)
