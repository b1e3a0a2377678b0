"""``mlc align``: a split's panoramas turned upright (:mod:`mlc.upright`), written as a data directory of its own.

Into ``out_dir``: every valid frame's image, upright, under its own name and in its own format
(``img/<frame>.<ext>``), its geometry and label files as they were (the tilt taken out is pitch and roll
only, so the poses still hold, and labels describe the upright room), the split's scene list, and per room
the tilt taken out of each frame (``alignment/<room>/part-0.parquet``: ``frame``, ``pitch_deg``,
``roll_deg``, ``segments``). A frame whose image cannot be read after all is reported with its path and
reason and set aside; the others go on.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa

from mlc.atomic import write_bytes_atomic
from mlc.scenes.images import encode_image, read_rgb
from mlc.scenes.mvl import Frame, SceneSplit, read_scene_metadata, write_scene_list
from mlc.tables import write_partition
from mlc.upright import Tilt, upright_panorama


def upright_image_path(frame: Frame, out_dir: Path) -> Path:
    """Where ``frame``'s upright image goes in ``out_dir``: its own name under ``img/``."""
    return Path(out_dir) / "img" / frame.image_path.name


def write_upright_image(frame: Frame, out_dir: Path) -> Tilt:
    """Write ``frame``'s upright image into ``out_dir`` in its own format; the tilt taken out."""
    upright, tilt = upright_panorama(read_rgb(frame.image_path))
    write_bytes_atomic(upright_image_path(frame, out_dir), encode_image(upright, frame.image_path.suffix.lower()))
    return tilt


def copy_frame_files(frame: Frame, out_dir: Path) -> None:
    """Copy ``frame``'s geometry and label files into ``out_dir`` as they are: the tilt taken out is pitch and roll
    only, so the poses still hold, and labels describe the upright room."""
    for path, folder in ((frame.geometry_path, "geometry_info"), (frame.label_path, "labels/gt")):
        if path is not None:
            write_bytes_atomic(Path(out_dir) / folder / path.name, path.read_bytes())


def align_frame(frame: Frame, out_dir: Path) -> Tilt:
    """Write ``frame``'s upright image, its geometry and its label into ``out_dir``; the tilt taken out."""
    tilt = write_upright_image(frame, out_dir)
    copy_frame_files(frame, out_dir)
    return tilt


def tilt_row(room: str, frame: str, tilt: Tilt) -> dict:
    """A frame's row of the ``alignment`` table."""
    return {"room": room, "frame": frame, "pitch_deg": tilt.pitch, "roll_deg": tilt.roll, "segments": tilt.segments}


def align_split(scenes: SceneSplit, out_dir: Path, progress: Callable[[int], None] | None = None) -> dict:
    """Write the upright copy of ``scenes`` into ``out_dir`` (not the data directory itself). Returns the summary of
    ``mlc align --json``: frames and rooms written, where, the tilts' median and largest size in degrees, the
    frames whose tilt could not be estimated (too few vertical lines; written as they were), the frames set aside
    and the validation's rejections."""
    out_dir = Path(out_dir)
    if out_dir.resolve() == Path(scenes.data_dir).resolve():
        raise ValueError(f"the upright copy must go to another folder than the data itself ({out_dir})")
    written: dict[str, list[str]] = {}
    tilts: dict[str, Tilt] = {}
    failed = []
    for name, room in scenes.rooms.items():
        rows = []
        for frame in room.frames:
            try:
                tilts[frame.name] = tilt = align_frame(frame, out_dir)
                rows.append(tilt_row(name, frame.name, tilt))
            except (ValueError, OSError) as error:
                reason = f"{type(error).__name__}: {error}"
                failed.append({"frame": frame.name, "path": str(frame.image_path), "reason": reason})
            if progress is not None:
                progress(1)
        if rows:
            written[name] = [row["frame"] for row in rows]
            write_partition(out_dir, "alignment", name, pa.Table.from_pylist(rows))
    write_scene_list(out_dir, scenes.split, written, read_scene_metadata(scenes.data_dir, scenes.split))
    sizes = np.array([np.hypot(tilt.pitch, tilt.roll) for tilt in tilts.values() if tilt.segments])
    return {
        "frames": len(tilts),
        "rooms": len(written),
        "out": str(out_dir),
        "alignment": str(out_dir / "alignment"),
        "tilt_deg": {
            "median": float(np.median(sizes)) if len(sizes) else None,
            "max": float(sizes.max()) if len(sizes) else None,
        },
        "not_estimated": sorted(name for name, tilt in tilts.items() if not tilt.segments),
        "failed_frames": failed,
        "rejected": [rejection.to_json() for rejection in scenes.rejected],
    }
