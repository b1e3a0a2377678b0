"""Pictures of a room (mlc.pictures) and `mlc show`: real synthetic rooms, real PNG files."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from typer.testing import CliRunner

from mlc import curves, pictures
from mlc.entropy import (
    DEFAULT_GRID_SIZE,
    density_map,
    floor_points_world,
    h_mlc,
    histogram_entropy,
    points_h_mlc,
    top_view_extent,
)
from mlc.models.checkpoints import SHIPPED_CHECKPOINT
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.scenes import load_split, read_label
from mlc.scenes.images import decode_rgb
from mlc.synth.generate import SynthConfig, generate_dataset

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TINY = dict(domain="target", rooms=1, views=4, height=64, split="training", seed=3)
NOISE_RAD = 0.05


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pictures") / "data"
    generate_dataset(path, SynthConfig(**TINY))
    return path


@pytest.fixture(scope="module")
def room(data_dir):
    scenes = load_split(data_dir, "training")
    assert len(scenes.rooms) == 1 and not scenes.rejected
    return next(iter(scenes.rooms.values()))


@pytest.fixture(scope="module")
def gt(room) -> np.ndarray:
    return np.stack([read_label(frame.label_path, frame.width) for frame in room.frames])


@pytest.fixture(scope="module")
def noisy(gt) -> np.ndarray:
    return (gt + np.random.default_rng(0).normal(0.0, NOISE_RAD, gt.shape)).astype(np.float32)


def read_png(path: Path) -> np.ndarray:
    """Check a PNG file's signature and header; returns its pixels (H, W, C) in [0, 1]."""
    data = Path(path).read_bytes()
    assert data.startswith(PNG_SIGNATURE) and data[12:16] == b"IHDR", f"{path} is not a PNG"
    width, height = struct.unpack(">II", data[16:24])
    pixels = imread(path)
    assert pixels.shape[:2] == (height, width)
    return pixels


def assert_picture(path: Path, size: tuple[int, int]) -> np.ndarray:
    """A PNG of ``size`` (width, height) pixels that is not blank."""
    pixels = read_png(path)
    assert (pixels.shape[1], pixels.shape[0]) == size
    grey = pixels[..., :3].mean(axis=2)
    assert grey.var() > 1e-3, f"{path} looks blank (variance {grey.var():.2e})"
    return pixels


def test_density_map_is_normalised_on_the_h_mlc_grid(room, gt):
    points = floor_points_world(gt, room.poses, room.cam_h)
    extent = top_view_extent(points)
    histogram = density_map(points, DEFAULT_GRID_SIZE, extent)
    n_x = round((extent[1] - extent[0]) / DEFAULT_GRID_SIZE)
    n_z = round((extent[3] - extent[2]) / DEFAULT_GRID_SIZE)
    assert histogram.shape == (n_z, n_x)
    assert histogram.sum() == pytest.approx(1.0) and histogram.min() >= 0
    # 20 empty cells of padding on every side, as the H_MLC grid has.
    assert (
        not histogram[:20].any()
        and not histogram[-20:].any()
        and not histogram[:, :20].any()
        and not histogram[:, -20:].any()
    )
    # On its own extent the map has the cells of H_MLC, hence its entropy.
    assert histogram_entropy(histogram) == pytest.approx(h_mlc(gt, room.poses, room.cam_h), abs=1e-2)
    assert points_h_mlc(points) == pytest.approx(h_mlc(gt, room.poses, room.cam_h), abs=1e-12)
    # Points outside an extent are left out; none inside gives zeros.
    far = (extent[1] + 10, extent[1] + 20, extent[3] + 10, extent[3] + 20)
    assert not density_map(points, DEFAULT_GRID_SIZE, far).any()


def test_perfect_boundaries_give_a_sharper_density_map_than_noisy_ones(room, gt, noisy):
    perfect = floor_points_world(gt, room.poses, room.cam_h)
    blurred = floor_points_world(noisy, room.poses, room.cam_h)
    extent = top_view_extent(perfect, blurred)  # one extent for both, as in the picture
    sharp = histogram_entropy(density_map(perfect, DEFAULT_GRID_SIZE, extent))
    smeared = histogram_entropy(density_map(blurred, DEFAULT_GRID_SIZE, extent))
    assert sharp < smeared - 0.3, (sharp, smeared)


def test_density_map_png(room, gt, noisy, tmp_path):
    before = floor_points_world(noisy, room.poses, room.cam_h)
    after = floor_points_world(gt, room.poses, room.cam_h)
    path = pictures.density_map_png(before, after, tmp_path / "density.png", title="a room")
    assert path == tmp_path / "density.png"
    pixels = assert_picture(path, pictures.DENSITY_SIZE)
    # Not only axes and text: the maps put many distinct colours on the page.
    assert len(np.unique(pixels[..., :3].reshape(-1, 3), axis=0)) > 50
    assert not list(tmp_path.glob(".*.tmp")), "the atomic write left a temporary file"


def test_pseudo_label_overlay_png_at_another_width_than_the_boundaries(room, noisy, tmp_path):
    image = decode_rgb(room.frames[0].image_path.read_bytes())
    pseudo = multiview_pseudo_labels(noisy, room.poses, room.cam_h)
    path = pictures.pseudo_label_overlay_png(image, 0, noisy, room.poses, room.cam_h, pseudo, tmp_path / "overlay.png")
    assert_picture(path, pictures.OVERLAY_SIZE)
    # An image twice as wide as the boundaries (W != Wb) gives a picture of the same size.
    wide = np.repeat(np.repeat(image, 2, axis=0), 2, axis=1)
    assert_picture(
        pictures.pseudo_label_overlay_png(wide, 1, noisy, room.poses, room.cam_h, pseudo, tmp_path / "wide.png"),
        pictures.OVERLAY_SIZE,
    )
    with pytest.raises(ValueError, match="frame_index"):
        pictures.pseudo_label_overlay_png(
            image, len(room.frames), noisy, room.poses, room.cam_h, pseudo, tmp_path / "bad.png"
        )
    assert not (tmp_path / "bad.png").exists()


def test_rows_and_columns_follow_the_design_convention():
    from mlc.geometry import column_longitudes, latitude_rows, longitude_columns, row_latitudes

    height = 64
    assert np.allclose(latitude_rows(row_latitudes(height), height), np.arange(height))
    assert latitude_rows(0.3, height) > latitude_rows(0.0, height)  # phi > 0 is below the horizon
    assert np.allclose(longitude_columns(column_longitudes(2 * height), 2 * height), np.arange(2 * height))
    assert np.allclose(pictures.columns_to_x(128, 256), np.arange(128) * 2 + 0.5)


def test_h_mlc_curve_png(tmp_path):
    epochs, scores = [0, 1, 2, 3], [9.1, 8.7, 8.5, 8.6]
    plain = curves.h_mlc_curve_png(epochs, scores, 2, tmp_path / "plain.png")
    with_iou = curves.h_mlc_curve_png(epochs, scores, 2, tmp_path / "iou.png", iou_2d=[0.61, 0.66, 0.7, float("nan")])
    assert_picture(plain, curves.H_MLC_CURVE_SIZE)
    assert_picture(with_iou, curves.H_MLC_CURVE_SIZE)
    assert plain.read_bytes() != with_iou.read_bytes()
    with pytest.raises(ValueError, match="selected epoch"):
        curves.h_mlc_curve_png(epochs, scores, 7, tmp_path / "bad.png")
    with pytest.raises(ValueError):
        curves.h_mlc_curve_png(epochs, scores[:2], 0, tmp_path / "bad.png")


def test_the_curve_draws_the_selection_score_beside_the_official_h_mlc(tmp_path):
    epochs, official, scale_free = [0, 1, 2, 3], [9.1, 9.2, 9.4, 9.3], [9.5, 9.2, 9.0, 9.1]
    alone = curves.h_mlc_curve_png(epochs, official, 0, tmp_path / "official.png", iou_2d=[0.5, 0.6, 0.7, 0.65])
    both = curves.h_mlc_curve_png(
        epochs,
        official,
        2,
        tmp_path / "both.png",
        iou_2d=[0.5, 0.6, 0.7, 0.65],
        selection="scale_free",
        selection_score=scale_free,
    )
    assert not np.array_equal(
        assert_picture(alone, curves.H_MLC_CURVE_SIZE), assert_picture(both, curves.H_MLC_CURVE_SIZE)
    )
    with pytest.raises(ValueError, match="one value per epoch"):
        curves.h_mlc_curve_png(epochs, official, 2, tmp_path / "bad.png", selection="scale_free")


def test_frame_outlines_png_with_and_without_ground_truth(room, gt, noisy, tmp_path):
    both = pictures.frame_outlines_png(noisy, gt, room.poses, room.cam_h, tmp_path / "both.png")
    alone = pictures.frame_outlines_png(noisy, None, room.poses, room.cam_h, tmp_path / "alone.png")
    assert not np.array_equal(
        assert_picture(both, pictures.OUTLINES_SIZE), assert_picture(alone, pictures.OUTLINES_SIZE)
    )


def test_room_pictures_writes_the_set_with_deterministic_names(room, gt, noisy, tmp_path):
    epochs = [
        {"epoch": 0, "h_mlc": 9.0, "selection_score": 9.5, "iou_2d": 0.6},
        {"epoch": 1, "h_mlc": 8.4, "selection_score": 9.6, "iou_2d": 0.7},
        {"epoch": 2, "h_mlc": 8.8, "selection_score": 9.1},
    ]
    written = pictures.room_pictures(room, noisy, list(gt), tmp_path / "out", epochs=epochs, selection="scale_free")
    expected = {
        kind: tmp_path / "out" / f"{room.name}_{kind}.png" for kind in ("density", "overlay", "outlines", "h_mlc")
    }
    assert written == expected
    sizes = {
        "density": pictures.DENSITY_SIZE,
        "overlay": pictures.OVERLAY_SIZE,
        "outlines": pictures.OUTLINES_SIZE,
        "h_mlc": curves.H_MLC_CURVE_SIZE,
    }
    for kind, path in written.items():
        assert_picture(path, sizes[kind])
    # Without epochs there is no H_MLC curve; the rest is redrawn in place.
    again = pictures.room_pictures(room, noisy, gt, tmp_path / "out")
    assert set(again) == {"density", "overlay", "outlines"}
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(p.name for p in expected.values())


def test_a_poor_model_whose_floor_lies_kilometres_away_is_drawn_in_bounded_memory(room, gt, tmp_path):
    """A floor boundary just below the horizon lifts points kilometres away (seen with an official
    checkpoint on these rooms: `Unable to allocate 166. GiB`): the map coarsens its cells instead."""
    import resource

    from mlc.entropy import MAX_MAP_CELLS, map_grid_size

    poor = gt.copy()
    poor[:, 1, : poor.shape[2] // 3] = 1e-4  # a third of every floor boundary on the horizon: walls 10+ km away
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    written = pictures.room_pictures(room, gt, poor, tmp_path / "poor")
    assert_picture(written["density"], pictures.DENSITY_SIZE)
    assert (
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    ) * 1024 < 2 * 2**30  # far below the dense grid's 166 GiB
    extent = (0.0, 3e4, 0.0, 2e4)
    coarse = map_grid_size(extent, DEFAULT_GRID_SIZE)
    assert coarse > DEFAULT_GRID_SIZE and density_map(np.zeros((1, 3)), coarse, extent).size <= MAX_MAP_CELLS
    with pytest.raises(ValueError, match="too large"):
        density_map(np.zeros((1, 3)), DEFAULT_GRID_SIZE, extent)


def test_safe_names_stay_inside_the_folder():
    assert pictures.safe_name("../etc/passwd") == "_etc_passwd"
    assert pictures.picture_paths("a b/c", Path("x"))["density"] == Path("x") / "a_b_c_density.png"


@pytest.mark.parametrize("checkpoint", [None, str(SHIPPED_CHECKPOINT)], ids=["shipped", "explicit"])
def test_mlc_show_writes_the_pictures(data_dir, room, tmp_path, checkpoint):
    from flows.cli import app

    out = tmp_path / "pictures"
    arguments = [
        "show",
        str(data_dir),
        "--room",
        room.name,
        "--out",
        str(out),
        "--workdir",
        str(tmp_path / "work"),
        "--json",
    ]
    result = CliRunner().invoke(app, arguments + (["--checkpoint", checkpoint] if checkpoint else []))
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)  # exactly one object on stdout
    assert report["room"] == room.name and set(report["pictures"]) == {"density", "overlay", "outlines"}
    for kind, path in report["pictures"].items():
        assert Path(path) == out / f"{room.name}_{kind}.png"
        read_png(Path(path))
    assert_picture(Path(report["pictures"]["density"]), pictures.DENSITY_SIZE)


def test_mlc_show_an_unknown_room_exits_2_naming_the_rooms(data_dir, room, tmp_path):
    from flows.cli import app

    result = CliRunner().invoke(
        app, ["show", str(data_dir), "--room", "no-such-room", "--out", str(tmp_path / "out"), "--json"]
    )
    assert result.exit_code == 2
    assert result.stdout == ""
    assert "no-such-room" in result.stderr and room.name in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
