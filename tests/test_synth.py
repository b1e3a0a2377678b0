import itertools
from pathlib import Path

import numpy as np
import pytest
import shapely

from mlc.geometry import FLOOR, pose_matrix, row_latitudes, yaw_rotation
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.scenes import load_split, read_label
from mlc.synth.generate import DOMAIN_STREAMS, SynthConfig, generate_dataset, room_name, room_stream
from mlc.synth.layout import footprint_boundaries, sample_camera_positions
from mlc.synth.render import FLAT_COLORS, SURFACE_CEILING, SURFACE_FLOOR, render_panorama
from mlc.synth.rooms import random_room


@pytest.fixture(scope="module")
def source_data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("source")
    generate_dataset(out, SynthConfig(domain="source", rooms=3, views=5, height=64, seed=1))
    return out


def test_generated_data_validates_and_is_deterministic(source_data, tmp_path):
    scenes = load_split(source_data)
    assert scenes.rejected == [] and len(scenes.rooms) == 3
    assert all(len(room.frames) == 5 for room in scenes.rooms.values())
    assert all(
        frame.label_path is not None and (frame.height, frame.width) == (64, 128)
        for room in scenes.rooms.values()
        for frame in room.frames
    )
    generate_dataset(tmp_path, SynthConfig(domain="source", rooms=1, views=5, height=64, seed=1))
    name = "source-training-s1_0_room0_3"
    for part in (f"img/{name}.jpg", f"geometry_info/{name}.json", f"labels/gt/{name}.npz"):
        assert (tmp_path / part).read_bytes() == (source_data / part).read_bytes(), part


def test_ground_truth_is_multi_view_consistent_in_convex_rooms(tmp_path):
    config = SynthConfig(domain="source", rooms=6, views=6, height=256, seed=5)
    generate_dataset(tmp_path, config)
    scenes = load_split(tmp_path)
    convex = 0
    for k in range(config.rooms):
        # The generator draws room k from its stream: the same footprint again.
        footprint = shapely.Polygon(random_room("source", room_stream("source", config.seed, k)).footprint_xz)
        if footprint.convex_hull.area > footprint.area + 1e-9:
            continue
        convex += 1
        room = scenes.rooms[room_name(config, k)]
        labels = np.stack([read_label(f.label_path, f.width) for f in room.frames])
        pseudo = multiview_pseudo_labels(labels, room.poses, room.cam_h)
        error = np.abs(pseudo.phi[:, FLOOR] - labels[:, FLOOR])
        assert np.median(error) < 2e-3
        assert np.quantile(error, 0.99) < 5e-3
    assert convex >= 2


def test_labels_match_the_pixels_of_a_flat_rendering():
    rng = np.random.default_rng(3)
    height = 128
    rows = row_latitudes(height)
    for domain in ("source", "target"):
        for _ in range(3):
            spec = random_room(domain, rng)
            ((x, z),) = sample_camera_positions(spec.footprint_xz, 1, rng)
            cam_h = float(rng.uniform(1.2, 1.8))
            pose = pose_matrix(yaw_rotation(rng.uniform(-np.pi, np.pi)), (x, -cam_h, z))
            image = render_panorama(spec, pose, cam_h, height, flat=True)
            label = footprint_boundaries(spec.footprint_xz, pose, cam_h, spec.room_height, 2 * height)
            floor_rows = (image == FLAT_COLORS[SURFACE_FLOOR]).all(axis=-1)
            ceiling_rows = (image == FLAT_COLORS[SURFACE_CEILING]).all(axis=-1)
            first_floor = floor_rows.argmax(axis=0)  # first floor row from the top, per column
            last_ceiling = height - 1 - ceiling_rows[::-1].argmax(axis=0)
            # The label's row: the first row centre below the floor boundary, the last above the ceiling one.
            expected_floor = np.searchsorted(rows, label[1], side="right")
            expected_ceiling = np.searchsorted(rows, label[0], side="left") - 1
            assert np.abs(first_floor - expected_floor).max() <= 1
            assert np.abs(last_ceiling - expected_ceiling).max() <= 1


def test_domains_differ_in_shape_and_clutter():
    rng = np.random.default_rng(0)
    source = [random_room("source", rng) for _ in range(30)]
    target = [random_room("target", rng) for _ in range(30)]

    def manhattan(spec) -> bool:
        edges = np.roll(spec.footprint_xz, -1, axis=0) - spec.footprint_xz
        return bool(np.all(np.isclose(edges, 0, atol=1e-9).any(axis=1)))

    assert all(manhattan(s) for s in source)
    assert sum(manhattan(s) for s in target) <= 12
    assert np.mean([len(s.furniture) for s in target]) >= 3 > np.mean([len(s.furniture) for s in source])
    assert all(2.4 <= s.room_height <= 3.4 for s in source + target)


def test_pose_noise_and_scale_change_only_the_written_poses(tmp_path):
    exact, noisy = tmp_path / "exact", tmp_path / "noisy"
    generate_dataset(exact, SynthConfig(rooms=1, views=4, height=32, seed=2))
    generate_dataset(noisy, SynthConfig(rooms=1, views=4, height=32, seed=2, pose_noise_m=0.1, pose_scale=3.7))
    for a, b in zip(load_split(exact).rooms.values(), load_split(noisy).rooms.values()):
        for fa, fb in zip(a.frames, b.frames):
            assert fa.image_path.read_bytes() == fb.image_path.read_bytes()
            assert fa.label_path.read_bytes() == fb.label_path.read_bytes()
            assert fa.cam_h == fb.cam_h
            offset = fb.geometry.translation / 3.7 - fa.geometry.translation
            assert 0 < np.abs(offset[[0, 2]]).max() < 0.5 and abs(offset[1]) < 1e-12


def test_generating_into_an_existing_split_extends_its_scene_list(tmp_path):
    generate_dataset(tmp_path, SynthConfig(rooms=1, views=2, height=32, seed=0))
    generate_dataset(tmp_path, SynthConfig(rooms=1, views=2, height=32, seed=1))
    assert len(load_split(tmp_path).rooms) == 2


def test_a_seed_never_gives_another_domains_rooms():
    """Rooms of one seed in two domains are drawn from streams of their own: over many seeds no
    room of one domain repeats another domain's footprint and height (with one stream, a
    target room drawn Manhattan was the source room of its seed)."""
    from mlc.synth.rooms import DOMAINS

    def fingerprint(domain: str, seed: int, k: int) -> tuple[float, float]:
        spec = random_room(domain, room_stream(domain, seed, k))
        return round(shapely.Polygon(spec.footprint_xz).area, 9), round(spec.room_height, 9)

    rooms = {domain: {fingerprint(domain, seed, k) for seed in range(150) for k in range(4)} for domain in DOMAINS}
    assert all(len(drawn) == 600 for drawn in rooms.values())  # and no repeats within a domain
    assert all(not rooms[a] & rooms[b] for a, b in itertools.combinations(DOMAINS, 2))


def test_source_rooms_are_those_of_the_shipped_checkpoints_commands():
    """The source domain's stream is (seed, room), the stream of every source room before the domains
    had their own: the shipped model's training rooms are what its recorded commands generate."""
    assert DOMAIN_STREAMS["source"] == 0
    for seed, k in ((100, 0), (100, 149), (101, 3)):
        assert room_stream("source", seed, k).random(4).tolist() == np.random.default_rng([seed, k]).random(4).tolist()


def test_a_split_that_would_repeat_another_splits_rooms_is_refused(tmp_path):
    generate_dataset(tmp_path, SynthConfig(rooms=1, views=2, height=32, seed=4, split="training"))
    with pytest.raises(ValueError, match="split 'training' .* already holds source rooms of seed 4"):
        generate_dataset(tmp_path, SynthConfig(rooms=1, views=2, height=32, seed=4, split="testing"))
    assert not (tmp_path / "scene_list__testing.json").exists()
    generate_dataset(tmp_path, SynthConfig(rooms=1, views=2, height=32, seed=5, split="testing"))  # another seed
    generate_dataset(tmp_path, SynthConfig(domain="target", rooms=1, views=2, height=32, seed=4, split="testing"))
    assert len(load_split(tmp_path, "testing").rooms) == 2


def test_synth_into_a_folder_with_a_corrupt_scene_list_stops_before_rendering(tmp_path):
    import subprocess
    import sys

    (tmp_path / "scene_list__validation.json").write_text("{not json")
    mlc = str(Path(sys.executable).with_name("mlc"))
    run = subprocess.run(
        [mlc, "synth", str(tmp_path), "--rooms", "1", "--views", "2", "--height", "16"], capture_output=True, text=True
    )
    assert run.returncode == 2 and "scene_list__validation.json" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "img").exists() and (tmp_path / "scene_list__validation.json").read_text() == "{not json"
    refused = subprocess.run(
        [mlc, "synth", str(tmp_path / "b"), "--rooms", "1", "--views", "2", "--height", "16", "--split", "testing"],
        capture_output=True,
        text=True,
    )
    assert refused.returncode == 0
    again = subprocess.run(
        [mlc, "synth", str(tmp_path / "b"), "--rooms", "1", "--views", "2", "--height", "16"],
        capture_output=True,
        text=True,
    )
    assert again.returncode == 2 and "already holds source rooms of seed 0" in again.stderr


def test_no_seed_crashes_the_generator():
    """A footprint with no place for a camera is redrawn from the same stream: every seed gives a room."""
    from mlc.synth.generate import room_with_cameras
    from mlc.synth.layout import NoCameraPlace

    redrawn = 0
    for domain in ("source", "target"):
        for seed in range(50, 100):
            for k in range(10):
                first = random_room(domain, room_stream(domain, seed, k))
                try:
                    sample_camera_positions(
                        first.footprint_xz,
                        2,
                        np.random.default_rng(0),
                        obstacles=tuple(b.footprint_xz for b in first.furniture),
                    )
                except NoCameraPlace:
                    redrawn += 1
                for views in (2, 12):
                    spec, positions, _ = room_with_cameras(domain, views, room_stream(domain, seed, k))
                    assert positions.shape == (views, 2)
                    assert shapely.contains_xy(
                        shapely.Polygon(spec.footprint_xz), positions[:, 0], positions[:, 1]
                    ).all()
    assert redrawn >= 3  # target rooms of seeds 54, 57, 61, 68, 86 and 95 need a redraw


def test_a_thin_footprint_is_drawn_again_not_a_crash():
    """Points bunched on one side of the ellipse once gave a sliver with no place for the lights
    (``mlc synth --domain target --rooms 12 --seed 100`` crashed at its 12th room)."""
    from mlc.synth.rooms import DOMAINS

    for domain in DOMAINS:
        for seed in (*range(30), 100):
            for k in range(12):
                spec = random_room(domain, room_stream(domain, seed, k))  # generate_dataset's room k
                lights = np.array([light.position[[0, 2]] for light in spec.lights])
                assert shapely.contains_xy(shapely.Polygon(spec.footprint_xz), lights[:, 0], lights[:, 1]).all()


def test_the_reported_crash_now_writes_valid_rooms_and_one_view_is_refused(tmp_path):
    import subprocess
    import sys

    mlc = str(Path(sys.executable).with_name("mlc"))
    out = tmp_path / "data"
    subprocess.run(
        [
            mlc,
            "synth",
            str(out),
            "--domain",
            "target",
            "--rooms",
            "10",
            "--views",
            "8",
            "--height",
            "16",
            "--seed",
            "1",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    scenes = load_split(out)
    assert len(scenes.rooms) == 10 and scenes.rejected == []
    refused = subprocess.run(
        [mlc, "synth", str(tmp_path / "one"), "--rooms", "1", "--views", "1"], capture_output=True, text=True
    )
    assert refused.returncode == 2 and "views" in refused.stderr and not (tmp_path / "one").exists()
    with pytest.raises(ValueError, match="views must be at least 2"):
        SynthConfig(views=1)
