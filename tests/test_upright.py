"""Upright panoramas (mlc.upright, mlc.align, ``mlc align``): tilts found from vertical lines on rendered rooms and
on a real photograph tilted by known angles, the tilt taken out, and the upright copy of a split."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from flows.cli import app
from mlc.geometry import pose_matrix, yaw_rotation
from mlc.scenes import load_split
from mlc.scenes.images import read_rgb
from mlc.synth.generate import SynthConfig, condition_stream, generate_dataset, room_stream, room_with_cameras
from mlc.synth.render import render_panorama
from mlc.upright import (
    MAX_UNCERTAINTY_DEG,
    estimate_tilt,
    rotate_panorama,
    tilt_rotation,
    upright_panorama,
    vertical_direction,
)

TILT_DEG = 2.0


def rendered(domain: str, k: int, height: int = 256) -> np.ndarray:
    spec, positions, _ = room_with_cameras(domain, 1, room_stream(domain, 5, k), clutter=0.3)
    (x, z), yaw = positions[0], 0.7 * k - 1.0
    return render_panorama(spec, pose_matrix(yaw_rotation(yaw), (x, -1.5, z)), 1.5, height, noise_seed=k)


def angle_errors(found, pitch: float, roll: float) -> float:
    return max(abs(found.pitch - math.degrees(pitch)), abs(found.roll - math.degrees(roll)))


def test_rendered_rooms_tilted_by_two_degrees_come_back_within_a_third_of_a_degree():
    rng = np.random.default_rng(0)
    errors, kept = [], []
    for domain in ("source", "target"):
        for k in range(3):
            upright = rendered(domain, k)
            pitch, roll = np.radians(rng.uniform(-TILT_DEG, TILT_DEG, 2))
            rotation = tilt_rotation(pitch, roll)
            tilted = rotate_panorama(upright, rotation)
            aligned, found = upright_panorama(tilted)
            errors.append(angle_errors(found, pitch, roll))
            # Against undoing the true tilt, the alignment's own pixel error is a small share of the tilt's.
            exact = rotate_panorama(tilted, rotation.T, cv2.INTER_CUBIC).astype(float)
            kept.append(np.abs(aligned - exact).mean() / np.abs(tilted - exact).mean())
    assert np.median(errors) < 0.3, errors
    assert np.median(kept) < 0.3, kept


def test_an_upright_panorama_is_found_upright_and_comes_out_as_it_was():
    upright = rendered("target", 1)
    aligned, found = upright_panorama(upright)
    assert found.segments >= 4 and abs(found.pitch) < 0.2 and abs(found.roll) < 0.2
    assert np.abs(aligned.astype(float) - upright).mean() < 2.0  # grey levels: resampling, no turn


def test_a_panorama_without_lines_is_left_as_it_is():
    flat = np.full((64, 128, 3), 90, np.uint8)
    aligned, found = upright_panorama(flat)
    assert found.segments == 0 and np.array_equal(aligned, flat)


def test_planes_that_share_one_normal_leave_the_up_direction_uncertain():
    """Vertical segments on one wall only span planes that all hold the up direction and also one horizontal one: the
    direction may turn about their common normal, so its uncertainty must say so (such frames were turned by 10 to 90
    degrees before the estimate was refused)."""
    rng = np.random.default_rng(3)

    def planes(azimuths: np.ndarray) -> np.ndarray:
        normals = np.stack([np.cos(azimuths), np.zeros_like(azimuths), np.sin(azimuths)], axis=1)
        normals += rng.normal(0.0, math.radians(0.3), normals.shape)  # the segments' own noise
        return normals / np.linalg.norm(normals, axis=1, keepdims=True)

    one_wall = planes(rng.uniform(0.5, 0.55, 6))  # within 3 degrees of one another
    around = planes(rng.uniform(0.0, 2 * math.pi, 6))
    assert vertical_direction(one_wall, np.ones(6))[1] > MAX_UNCERTAINTY_DEG
    direction, uncertainty = vertical_direction(around, np.ones(6))
    assert uncertainty < 0.5 and math.degrees(math.acos(direction[1])) < 1.0


def test_a_real_photograph_tilted_by_one_to_three_degrees_is_found_within_a_third_of_a_degree():
    from test_serving import PHOTO

    photo = cv2.resize(
        cv2.cvtColor(cv2.imread(str(PHOTO)), cv2.COLOR_BGR2RGB), (512, 256), interpolation=cv2.INTER_AREA
    )
    own = estimate_tilt(photo)  # the photograph is upright to within a fraction of a degree
    assert abs(own.pitch) < 1.0 and abs(own.roll) < 1.0
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(4):
        pitch, roll = np.radians(rng.uniform(1.0, 3.0, 2) * rng.choice([-1.0, 1.0], 2))
        found = estimate_tilt(rotate_panorama(photo, tilt_rotation(pitch, roll)))
        errors.append(
            max(abs(found.pitch - own.pitch - math.degrees(pitch)), abs(found.roll - own.roll - math.degrees(roll)))
        )
    assert np.median(errors) < 0.3, errors


@pytest.fixture(scope="module")
def tilted_split(tmp_path_factory):
    data = tmp_path_factory.mktemp("tilted") / "data"
    config = SynthConfig(domain="target", rooms=2, views=3, height=128, seed=4, tilt_deg=TILT_DEG)
    generate_dataset(data, config)
    truth = {}
    for name, frames in json.loads((data / "scene_list__training.json").read_text()).items():
        if name.startswith("_"):
            continue
        stream = condition_stream("target", 4, int(name.rsplit("room", 1)[1]), "tilt")  # the generator's draws
        for frame in frames:
            truth[frame] = stream.uniform(-TILT_DEG, TILT_DEG, 2)  # degrees
    return data, truth


def test_mlc_align_writes_an_upright_copy_and_the_tilts_it_took_out(tilted_split, tmp_path):
    data, truth = tilted_split
    out = tmp_path / "upright"
    result = CliRunner().invoke(app, ["align", str(data), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 6 and summary["rooms"] == 2 and summary["failed_frames"] == []
    aligned = load_split(out, "training")
    original = load_split(data, "training")
    assert {room: [f.name for f in r.frames] for room, r in aligned.rooms.items()} == {
        room: [f.name for f in r.frames] for room, r in original.rooms.items()
    }
    errors = []
    for room, frames in aligned.rooms.items():
        rows = pq.read_table(out / "alignment" / room / "part-0.parquet").to_pylist()
        assert [(row["room"], row["frame"]) for row in rows] == [(room, f.name) for f in frames.frames]
        for row, frame, before in zip(rows, frames.frames, original.rooms[room].frames):
            errors.append(
                max(abs(row["pitch_deg"] - truth[frame.name][0]), abs(row["roll_deg"] - truth[frame.name][1]))
            )
            assert frame.image_path.suffix == before.image_path.suffix
            assert read_rgb(frame.image_path).shape == read_rgb(before.image_path).shape
            assert frame.geometry_path.read_bytes() == before.geometry_path.read_bytes()
            assert frame.label_path.read_bytes() == before.label_path.read_bytes()
    assert np.median(errors) < 0.5, errors  # 128 rows: half the resolution of the 0.3-degree target's
    refused = CliRunner().invoke(app, ["align", str(data), "--out", str(data)])
    assert refused.exit_code == 2 and "another folder" in refused.output
