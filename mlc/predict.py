"""``mlc predict``: a model's layouts of a whole split, written for users.

Into ``out_dir``: the ``layouts`` table (``layouts/<room>/part-0.parquet``, :func:`mlc.layouts.layouts_table`),
the split's floor plan (``floor_plan.geojson``, ``floor_plan.svg``) and every frame's HorizonNet
JSON (``horizonnet/<frame>.json``). A room whose poses are up to scale gets its scale recovered
from the model's boundaries (:func:`mlc.scale.recover_scale`); when that fails its footprint is
kept in the units of its poses and marked so. A room that cannot be laid out is reported with the
reason and set aside; the others go on.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from mlc.floor_plan import write_layout_files
from mlc.inference import predict_boundaries
from mlc.layouts import read_layouts, room_layouts_table
from mlc.models.checkpoints import file_sha256
from mlc.models.horizonnet import HorizonNet
from mlc.pseudo_labels import Aggregate
from mlc.scale import recover_scale
from mlc.scenes.mvl import SceneSplit, read_scene_metadata
from mlc.tables import write_partition


def predict_split(
    scenes: SceneSplit,
    model: HorizonNet,
    checkpoint: Path,
    model_label: str,
    aggregate: Aggregate,
    out_dir: Path,
    progress: Callable[[int], None] | None = None,
    refine_heights: bool = False,
) -> dict:
    """Lay out every room of ``scenes`` with ``model`` (loaded from ``checkpoint``; ``model_label``
    names it in the floor plan) and write the outputs into ``out_dir``. Returns the summary of
    ``mlc predict --json``: per room its area, height, frames, support and scale, the paths written,
    and the rooms set aside with their reasons. ``refine_heights``: the written camera heights re-estimated by
    multi-view consistency first (:func:`mlc.layouts.room_layouts_table`)."""
    tables = out_dir = Path(out_dir)  # the table at out_dir/layouts, as in a work directory's tables/
    sha = file_sha256(checkpoint)
    declared_up_to_scale = read_scene_metadata(scenes.data_dir, scenes.split)["poses"] == "up-to-scale"
    done, failed = [], []
    predicted = split_predictions(model, scenes, progress)
    for name, room in scenes.rooms.items():
        try:
            phi = (
                predicted[name]
                if name in predicted
                else np.stack(predict_boundaries(model, room.frames, progress=progress))
            )
            scale = 1.0
            if room.needs_scale(declared_up_to_scale):
                scale = recover_scale(phi, room.poses, room.cam_h).scale
                room = room if scale is None else room.rescaled(scale)
            table = room_layouts_table(room, phi, aggregate, sha, scale, refine_heights)
            write_partition(tables, "layouts", name, table)
            done.append(name)
        except (ValueError, OSError) as error:  # a frame that cannot be read after all, poses that give no room
            failed.append({"room": name, "path": str(scenes.data_dir), "reason": f"{type(error).__name__}: {error}"})
    title = f"{scenes.data_dir.name} ({scenes.split}): {len(done)} rooms, model {model_label}"
    written = write_layout_files(out_dir, tables, done, {"model": model_label, "model_sha256": sha}, title)
    return {
        "rooms": room_summaries(tables, done),
        "frames": sum(len(scenes.rooms[name].frames) for name in done),
        "model": model_label,
        "layouts": str(tables / "layouts"),
        **written,
        "failed_rooms": failed,
        "rejected": [rejection.to_json() for rejection in scenes.rejected],
    }


def split_predictions(
    model: HorizonNet, scenes: SceneSplit, progress: Callable[[int], None] | None
) -> dict[str, np.ndarray]:
    """Every room's boundaries, predicted in batches that run across rooms (rooms of a few frames
    leave a model's batches half empty); empty when a frame cannot be read after all, and the rooms
    are then predicted one by one, so that the failure sets aside that room only."""
    frames = [frame for room in scenes.rooms.values() for frame in room.frames]
    try:
        phi = predict_boundaries(model, frames, batch_size=PREDICT_BATCH, progress=progress)
    except (ValueError, OSError):
        return {}
    ends = np.cumsum([len(room.frames) for room in scenes.rooms.values()])
    return {name: np.stack(phi[end - len(room.frames) : end]) for (name, room), end in zip(scenes.rooms.items(), ends)}


PREDICT_BATCH = 16


def room_summaries(tables: Path, rooms: list[str]) -> dict[str, dict]:
    """Per room of the ``layouts`` table: area, height, frames, supporting frames and scale (None: up to scale)."""
    summaries = {}
    for name in rooms:
        rows = read_layouts(tables, name)
        footprint = rows.footprint
        summaries[name] = {
            "frames": len(rows.frames),
            "scale": rows.scale,
            **(
                {"area": footprint.area, "height": footprint.height, "support": len(footprint.support)}
                if footprint
                else {"area": None, "height": None, "support": 0}
            ),
        }
    return summaries
