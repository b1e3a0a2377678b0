"""The generator's real-capture conditions (issue 26): walks, clutter, camera-height error, drift and tilt."""

from dataclasses import replace

import numpy as np
import pytest
import shapely
from typer.testing import CliRunner

from flows.cli import app
from mlc.geometry import (
    FLOOR,
    bearings,
    column_longitudes,
    latitude_rows,
    longitude_columns,
    pose_matrix,
    row_latitudes,
    spherical,
    yaw_rotation,
)
from mlc.scenes import load_split
from mlc.synth import render
from mlc.synth.capture import drifted_trajectory
from mlc.synth.furnishings import add_clutter, add_doorways
from mlc.synth.generate import PRESETS, SynthConfig, generate_dataset, room_stream, room_with_cameras, with_preset
from mlc.synth.layout import WALK_STEP_M, footprint_boundaries, occluded_floor_columns, walk_camera_positions
from mlc.synth.rooms import Doorway, random_room
from mlc.upright import rotate_panorama, tilt_rotation

L_ROOM = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 3.0], [3.0, 3.0], [3.0, 6.0], [0.0, 6.0]])


def test_a_walk_takes_short_steps_inside_the_free_space_and_turns_smoothly():
    obstacle = np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 1.6], [1.0, 1.6]])
    positions, headings = walk_camera_positions(L_ROOM, 60, np.random.default_rng(3), obstacles=(obstacle,))
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert positions.shape == (60, 2) and np.all(steps >= WALK_STEP_M[0] - 1e-9) and np.all(steps <= WALK_STEP_M[1])
    room, box = shapely.Polygon(L_ROOM), shapely.Polygon(obstacle)
    points = shapely.points(positions)
    assert np.all(shapely.distance(room.exterior, points) >= 0.5) and np.all(shapely.distance(box, points) >= 0.4)
    # Each step goes where its heading points; most turns are small (a wall makes the walker turn more).
    directions = np.diff(positions, axis=0) / steps[:, None]
    assert np.allclose(directions, np.stack([np.sin(headings[1:]), np.cos(headings[1:])], axis=1))
    turns = np.abs(np.angle(np.exp(1j * np.diff(headings))))
    assert np.median(turns) < 0.4
    # The same stream gives the same walk.
    again, _ = walk_camera_positions(L_ROOM, 60, np.random.default_rng(3), obstacles=(obstacle,))
    assert np.array_equal(positions, again)


def test_a_walk_dataset_follows_the_walk_with_its_yaw_and_one_carrying_height(tmp_path):
    config = SynthConfig(domain="target", rooms=2, views=12, height=32, seed=5, placement="walk")
    generate_dataset(tmp_path, config)
    scenes = load_split(tmp_path, "training")
    assert not scenes.rejected and sum(len(room.frames) for room in scenes.rooms.values()) == 24
    for room in scenes.rooms.values():
        positions = room.poses[:, [0, 2], 3]
        steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
        assert np.all((steps > 0.19) & (steps < 0.61))
        assert np.ptp(room.cam_h) < 0.1  # one carrying height, a centimetre of bob
        forward = room.poses[:, [0, 2], 2]  # each camera's yaw-0 direction in the top view
        heading_steps = np.diff(np.unwrap(np.arctan2(forward[:, 0], forward[:, 1])))
        walk_steps = np.diff(np.unwrap(np.arctan2(*np.diff(positions, axis=0).T)))
        assert np.allclose(heading_steps[1:], walk_steps, atol=1e-6)  # the yaw turns as the walk does


def test_clutter_lines_the_walls_and_draws_nothing_when_off():
    drawn = random_room("target", np.random.default_rng(0))
    spec = replace(drawn, footprint_xz=L_ROOM, walls=drawn.walls[:1] * len(L_ROOM), furniture=())
    rng = np.random.default_rng(1)
    assert not add_clutter(spec, 0.0, rng).furniture and rng.random() == np.random.default_rng(1).random()
    cluttered = add_clutter(spec, 0.3, np.random.default_rng(1))
    added = cluttered.furniture
    room = shapely.Polygon(spec.footprint_xz)
    # Each added box's side against a wall (2 cm off it).
    walls = room.exterior.buffer(0.03)
    lined = sum(shapely.Polygon(b.footprint_xz).exterior.intersection(walls).length for b in added) / 1.0
    assert added and lined >= 0.3 * room.length
    boxes = [shapely.Polygon(b.footprint_xz) for b in cluttered.furniture]
    assert all(room.contains(b) for b in boxes)
    assert all(a.distance(b) >= 0.05 for i, a in enumerate(boxes) for b in boxes[i + 1 :])
    with pytest.raises(ValueError, match="share of the wall length"):
        add_clutter(spec, 1.5, rng)


def test_occluded_floor_columns_are_those_the_renderer_shows_furniture_at():
    hidden, shown = [], []
    for k in range(4):
        spec, positions, _ = room_with_cameras("target", 3, room_stream("target", 40, k), clutter=0.3)
        boxes = tuple((b.footprint_xz, b.height) for b in spec.furniture)
        for x, z in positions:
            pose, cam_h, width = pose_matrix(yaw_rotation(0.4), (x, -1.5, z)), 1.5, 128
            label = footprint_boundaries(spec.footprint_xz, pose, cam_h, spec.room_height, width)
            wall = cam_h / np.tan(label[FLOOR].astype(np.float64))
            # Just above each column's floor boundary (on the wall, were nothing in front of it).
            tan_phi = (cam_h / wall)[None] * (1 - 1e-3)
            theta = column_longitudes(width)
            directions = (np.stack([np.sin(theta), 0 * theta, np.cos(theta)], axis=1) @ pose[:3, :3].T)[:, [0, 2]]
            # The renderer's surface there, one column (a one-pixel image) at a time.
            surface = [
                render._in_front_of_furniture(
                    spec,
                    pose[[0, 2], 3],
                    directions[c : c + 1],
                    tan_phi[:, c : c + 1],
                    cam_h,
                    wall[None, c : c + 1],
                    np.full((1, 1), render.SURFACE_WALL),
                    np.zeros((1, 1), int),
                )[1][0, 0]
                for c in range(width)
            ]
            shown.append(np.isin(surface, [render.SURFACE_BOX_SIDE, render.SURFACE_BOX_TOP]))
            hidden.append(occluded_floor_columns(spec.footprint_xz, boxes, pose, cam_h, width))
    hidden, shown = np.concatenate(hidden), np.concatenate(shown)
    assert hidden.mean() > 0.2 and np.mean(hidden == shown) > 0.995


def test_a_tilted_panorama_shows_the_upright_boundary_where_the_tilt_moves_it():
    footprint = np.array([[-2.0, -1.5], [2.5, -1.5], [2.5, 2.0], [-2.0, 2.0]])
    spec = replace(random_room("source", np.random.default_rng(0)), footprint_xz=footprint, furniture=())
    height, cam_h = 256, 1.4
    pose = pose_matrix(yaw_rotation(0.0), (0.3, -cam_h, 0.2))
    upright = render.render_panorama(spec, pose, cam_h, height, flat=True)
    assert np.array_equal(rotate_panorama(upright, np.eye(3)), upright)  # no tilt, the same pixels
    rotation = tilt_rotation(np.radians(2.0), np.radians(-1.5))
    tilted = rotate_panorama(upright, rotation)
    # The upright label's floor-boundary points, seen from the tilted camera (the inverse rotation).
    label = footprint_boundaries(footprint, pose, cam_h, spec.room_height, 2 * height)
    moved_theta, moved_phi = spherical(
        bearings(column_longitudes(2 * height), label[FLOOR].astype(np.float64)) @ rotation
    )
    columns = np.round(longitude_columns(moved_theta, 2 * height)).astype(int) % (2 * height)
    # The boundary lies between pixel centres; the first floor pixel is the one half a row below it, on average.
    expected = latitude_rows(moved_phi, height) + 0.5

    def first_floor_rows(image: np.ndarray) -> np.ndarray:
        colours = np.array(list(render.FLAT_COLORS.values()), dtype=np.float64)
        nearest = np.linalg.norm(image[..., None, :] - colours, axis=-1).argmin(axis=-1)
        return np.argmax(nearest == list(render.FLAT_COLORS).index(render.SURFACE_FLOOR), axis=0)[columns]

    assert np.median(np.abs(first_floor_rows(tilted) - expected)) < 0.5
    assert np.median(np.abs(first_floor_rows(upright) - expected)) > 1.0  # the tilt moved it by more than a row


def test_drift_grows_with_the_distance_walked_and_leaves_the_first_frame_exact():
    positions, _ = walk_camera_positions(L_ROOM, 40, np.random.default_rng(0))
    exact, no_yaw = drifted_trajectory(positions, 0.0, 0.0, np.random.default_rng(1))
    assert np.array_equal(exact, positions) and not no_yaw.any()
    errors = []
    for seed in range(30):
        written, yaw = drifted_trajectory(positions, 0.02, 1.0, np.random.default_rng(seed))
        assert np.array_equal(written[0], positions[0]) and yaw[0] == 0.0
        errors.append(np.linalg.norm(written - positions, axis=1))
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    assert rms[5] < rms[20] < rms[39] and 0.01 < rms[39] < 0.5


def test_pose_and_height_errors_change_only_what_is_written(tmp_path):
    exact, wrong = tmp_path / "exact", tmp_path / "wrong"
    base = dict(domain="target", rooms=1, views=6, height=32, seed=2, placement="walk")
    generate_dataset(exact, SynthConfig(**base))
    generate_dataset(wrong, SynthConfig(**base, cam_h_error=0.03, drift=0.02, drift_deg=1.0))
    a, b = load_split(exact, "training"), load_split(wrong, "training")
    (room_a,), (room_b,) = a.rooms.values(), b.rooms.values()
    for frame_a, frame_b in zip(room_a.frames, room_b.frames):
        assert frame_a.image_path.read_bytes() == frame_b.image_path.read_bytes()
        assert frame_a.label_path.read_bytes() == frame_b.label_path.read_bytes()
    relative = room_b.cam_h / room_a.cam_h - 1
    assert 0 < np.abs(relative).max() < 0.15 and np.abs(relative).mean() < 0.06
    assert np.array_equal(room_a.poses[0, [0, 2], 3], room_b.poses[0, [0, 2], 3])
    assert not np.allclose(room_a.poses[1:, [0, 2], 3], room_b.poses[1:, [0, 2], 3])


def test_tilt_changes_the_images_not_the_labels_or_poses(tmp_path):
    base = dict(domain="target", rooms=1, views=3, height=32, seed=3)
    generate_dataset(tmp_path / "upright", SynthConfig(**base))
    generate_dataset(tmp_path / "tilted", SynthConfig(**base, tilt_deg=2.0))
    (upright,), (tilted,) = (load_split(tmp_path / name, "training").rooms.values() for name in ("upright", "tilted"))
    for a, b in zip(upright.frames, tilted.frames):
        assert a.image_path.read_bytes() != b.image_path.read_bytes()
        assert a.label_path.read_bytes() == b.label_path.read_bytes()
        assert a.geometry_path.read_bytes() == b.geometry_path.read_bytes()


def test_the_preset_turns_every_condition_on_and_options_beside_it_win():
    conditions = with_preset({"placement": "scattered", "tilt_deg": 0.0, "drift": 0.05}, "real-capture")
    assert conditions == {**PRESETS["real-capture"], "clutter": 0.0, "drift": 0.05}
    assert with_preset({"tilt_deg": 1.0}, None)["tilt_deg"] == 1.0
    with pytest.raises(ValueError, match="preset must be one of"):
        with_preset({}, "studio")


def test_mlc_synth_writes_a_real_capture_that_validates(tmp_path):
    result = CliRunner().invoke(
        app,
        ["synth", str(tmp_path), "--domain", "target", "--rooms", "1", "--views", "8", "--height", "32"]
        + ["--preset", "real-capture", "--json"],
    )
    assert result.exit_code == 0, result.output
    scenes = load_split(tmp_path, "training")
    assert not scenes.rejected and [len(room.frames) for room in scenes.rooms.values()] == [8]
    bad = CliRunner().invoke(app, ["synth", str(tmp_path / "x"), "--placement", "zigzag"])
    assert bad.exit_code == 2 and "placement must be one of" in bad.output


def test_doorways_open_walls_clear_of_furniture_onto_space_outside_the_room():
    drawn = random_room("target", np.random.default_rng(2))
    box = np.array([[0.5, 0.02], [2.5, 0.02], [2.5, 0.6], [0.5, 0.6]])  # against the first wall
    spec = replace(
        drawn,
        footprint_xz=L_ROOM,
        walls=drawn.walls[:1] * len(L_ROOM),
        furniture=(replace(drawn.furniture[0], footprint_xz=box),),
    )
    rng = np.random.default_rng(0)
    assert add_doorways(spec, 0, rng).doorways == () and rng.random() == np.random.default_rng(0).random()
    room = shapely.Polygon(L_ROOM)
    for seed in range(10):
        doorways = add_doorways(spec, 2, np.random.default_rng(seed)).doorways
        assert len(doorways) == 2
        for doorway in doorways:
            start, end = L_ROOM[doorway.edge], L_ROOM[(doorway.edge + 1) % len(L_ROOM)]
            along = (end - start) / np.linalg.norm(end - start)
            gap = shapely.LineString([start + along * doorway.start, start + along * (doorway.start + doorway.width)])
            assert gap.length == pytest.approx(doorway.width) and room.exterior.buffer(1e-6).contains(gap)
            assert gap.distance(shapely.Polygon(box)) >= 0.1 - 1e-9
            beyond = shapely.Polygon(doorway.beyond_xz)
            assert beyond.intersection(room).area < 1e-6 and beyond.buffer(1e-6).contains(gap)
    with pytest.raises(ValueError, match="doorways must be at least 0"):
        add_doorways(spec, -1, rng)


def test_through_a_doorway_the_floor_goes_on_past_the_label():
    footprint = np.array([[-3.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-3.0, 2.0]])
    drawn = random_room("source", np.random.default_rng(0))
    spec = replace(drawn, footprint_xz=footprint, walls=drawn.walls[:1] * 4, furniture=())
    beyond = np.array([[-1.5, -5.0], [1.5, -5.0], [1.5, -2.0], [-1.5, -2.0]])  # behind the first wall (z = -2)
    spec = replace(spec, doorways=(Doorway(0, 2.4, 1.2, 2.1, beyond, drawn.walls[0]),))
    height, cam_h = 128, 1.5
    pose = pose_matrix(yaw_rotation(0.0), (0.0, -cam_h, 0.0))
    image = render.render_panorama(spec, pose, cam_h, height, flat=True)
    label = footprint_boundaries(footprint, pose, cam_h, spec.room_height, 2 * height)
    first_floor = np.all(image == render.FLAT_COLORS[render.SURFACE_FLOOR], axis=-1).argmax(axis=0)
    label_row = np.searchsorted(row_latitudes(height), label[FLOOR], side="right")
    # The door spans x in [-0.6, 0.6] of the wall at z = -2: longitudes pi +- atan(0.6 / 2), looking along -z.
    theta = column_longitudes(2 * height)
    door = np.abs(np.angle(np.exp(1j * (theta - np.pi)))) < np.arctan(0.6 / 2) - 0.02
    wall = np.abs(np.angle(np.exp(1j * (theta - np.pi)))) > np.arctan(0.6 / 2) + 0.02
    assert door.sum() > 5 and np.abs(first_floor[wall] - label_row[wall]).max() <= 1
    # Through the door the floor reaches the far wall, 3 m further: its foot is nearer the horizon.
    assert np.all(first_floor[door] < label_row[door] - 5)


def test_doorways_change_the_images_not_the_rooms_cameras_or_labels(tmp_path):
    base = dict(domain="target", rooms=2, views=3, height=32, seed=6)
    generate_dataset(tmp_path / "closed", SynthConfig(**base))
    generate_dataset(tmp_path / "open", SynthConfig(**base, doorways=2))
    closed, opened = (load_split(tmp_path / name, "training") for name in ("closed", "open"))
    assert not opened.rejected
    changed = 0
    for a, b in zip(closed.rooms.values(), opened.rooms.values()):
        for frame_a, frame_b in zip(a.frames, b.frames):
            assert frame_a.label_path.read_bytes() == frame_b.label_path.read_bytes()
            assert frame_a.geometry_path.read_bytes() == frame_b.geometry_path.read_bytes()
            changed += frame_a.image_path.read_bytes() != frame_b.image_path.read_bytes()
    assert changed >= 3  # half the frames or more see a doorway (a small room may have no place for one)


def test_shifted_rooms_are_bigger_and_of_another_style_than_the_target():
    def draw(domain: str) -> list:
        return [random_room(domain, room_stream(domain, seed, 0)) for seed in range(40)]

    target, shifted = draw("target"), draw("shifted")
    area = {
        name: np.median([shapely.Polygon(s.footprint_xz).area for s in rooms])
        for name, rooms in (("target", target), ("shifted", shifted))
    }
    assert area["shifted"] > 1.5 * area["target"]
    assert {s.floor.kind for s in shifted} <= {"wood", "carpet"} and "tiles" in {s.floor.kind for s in target}
    assert all(s.lights[0].color == (0.92, 0.96, 1.0) for s in shifted)
