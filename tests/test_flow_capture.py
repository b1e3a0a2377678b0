"""Captures as they come, in the flow: tilted panoramas reach the model upright (a frame is turned upright once), and
camera heights written a few percent off are re-estimated when asked."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mlc.synth.generate import SynthConfig, condition_stream, generate_dataset

pytestmark = pytest.mark.slow

TILT_DEG = 2.0


def test_tilted_panoramas_reach_the_model_upright_and_each_frame_is_aligned_once(harness, tmp_path):
    from flows.adapt import run_adapt
    from flows.room_stages import read_boundaries, reload_room
    from mlc.inference import predict_boundaries
    from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
    from mlc.tables import read_partition

    data, work = tmp_path / "data", tmp_path / "work"
    # 128 rows: the tilt tests of mlc.upright's size (at 64 the panoramas have too few lines to measure it).
    config = SynthConfig(domain="target", rooms=2, views=3, height=128, seed=4, split="training", tilt_deg=TILT_DEG)
    generate_dataset(data, config)
    scenes = {k: v for k, v in json.loads((data / "scene_list__training.json").read_text()).items() if k[0] != "_"}
    first = run_adapt(data_dir=str(data), workdir=str(work), epochs=1)
    assert first["stages"]["align"]["computed"] == 2 and first["registered_version"] == "1"
    assert list(first["stages"])[:3] == ["ingest", "align", "infer"]  # the summary follows the pipeline
    tables = Path(first["tables"])
    upright = tables.parent / "upright"
    model = load_horizonnet(SHIPPED_CHECKPOINT)
    errors = []
    for room, frames in scenes.items():
        stream = condition_stream("target", 4, int(room.rsplit("room", 1)[1]), "tilt")  # the generator's draws
        rows = read_partition(tables, "alignment", room).to_pylist()
        assert [(row["room"], row["frame"]) for row in rows] == [(room, frame) for frame in frames]
        for row in rows:
            pitch, roll = stream.uniform(-TILT_DEG, TILT_DEG, 2)
            errors.append(max(abs(row["pitch_deg"] - pitch), abs(row["roll_deg"] - roll)))
        # What the model read is the upright copy, not the capture.
        read = predict_boundaries(model, reload_room(str(upright), "training", room, tuple(frames)).frames)
        np.testing.assert_allclose(read_boundaries(str(tables), room), np.stack(read), atol=1e-5)
        captured = predict_boundaries(model, reload_room(str(data), "training", room, tuple(frames)).frames)
        assert np.abs(read_boundaries(str(tables), room) - np.stack(captured)).max() > 1e-3
    assert np.median(errors) < 0.5, errors  # the 128-row bound of tests/test_upright.py

    # A pose edited: its room is aligned again, but no image is turned upright again, and the new pose is copied.
    turned = {path.name: path.stat().st_mtime_ns for path in (upright / "img").iterdir()}
    room, frames = sorted(scenes.items())[0]
    geometry = data / "geometry_info" / f"{frames[0]}.json"
    edited = json.loads(geometry.read_text())
    edited["translation"][0] += 0.05
    geometry.write_text(json.dumps(edited))
    second = run_adapt(data_dir=str(data), workdir=str(work), epochs=1)
    assert (second["stages"]["align"]["computed"], second["stages"]["align"]["cached"]) == (1, 1)
    assert {path.name: path.stat().st_mtime_ns for path in (upright / "img").iterdir()} == turned
    assert (upright / "geometry_info" / geometry.name).read_bytes() == geometry.read_bytes()
    assert second["stages"]["infer"]["cached"] == 2  # the same upright images: the same boundaries


def test_camera_heights_written_five_percent_off_come_out_closer_and_the_pseudo_labels_use_them(harness, tmp_path):
    from flows.adapt import run_adapt
    from flows.room_stages import read_boundaries
    from mlc.camera_heights import with_consistent_heights
    from mlc.pseudo_labels import multiview_pseudo_labels
    from mlc.scenes import load_split
    from mlc.tables import boundary_columns, read_partition

    config = SynthConfig(domain="source", rooms=2, views=4, height=256, seed=7, split="training")
    exact, written = tmp_path / "exact", tmp_path / "written"
    generate_dataset(exact, config)
    generate_dataset(written, replace(config, cam_h_error=0.05))  # the same images, the heights written off
    summary = run_adapt(data_dir=str(written), workdir=str(tmp_path / "work"), epochs=0, refine_heights=True)
    assert summary["registered_version"] == "1"
    tables = Path(summary["tables"])
    truth, rooms = load_split(exact, "training").rooms, load_split(written, "training").rooms
    before, after = [], []
    for name, room in rooms.items():
        layouts = read_partition(tables, "layouts", name).to_pandas()
        used = layouts[layouts["kind"] == "frame"].set_index("frame").loc[[f.name for f in room.frames], "cam_h"]
        before += list(np.abs(room.cam_h / truth[name].cam_h - 1))
        after += list(np.abs(used.to_numpy() / truth[name].cam_h - 1))
        # The pseudo-labels were lifted with the heights re-estimated from the boundaries they fuse.
        boundaries = read_boundaries(str(tables), name)
        refined = with_consistent_heights(room, boundaries)
        expected = multiview_pseudo_labels(boundaries, refined.poses, refined.cam_h, "mode").phi
        labels = boundary_columns(read_partition(tables, "pseudo_labels", name), "phi")
        np.testing.assert_allclose(labels, expected, atol=1e-6)
    assert np.median(before) > 0.03  # a precondition: the written heights are off
    assert np.median(after) < 0.5 * np.median(before), (before, after)
