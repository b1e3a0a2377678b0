"""Layouts as users take them (mlc.layouts): a frame's corners and outline, a room's fused footprint, the served
answer."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
import torch

from conftest import BOX, L_SHAPE, room
from mlc.footprints import MAX_CELLS, FootprintGrid, fuse_room
from mlc.geometry import invert_pose, transform_points
from mlc.layouts import frame_layout, layouts_table, panorama_layouts, read_layouts
from mlc.models import CPU_CONFIG, HorizonNet
from mlc.tables import write_partition

U_SHAPE = np.array([[0.0, 0.0], [7.0, 0.0], [7.0, 5.0], [5.0, 5.0], [5.0, 2.0], [2.0, 2.0], [2.0, 5.0], [0.0, 5.0]])


def iou(ring: np.ndarray, footprint: np.ndarray) -> float:
    ours, truth = shapely.Polygon(ring), shapely.Polygon(footprint)
    return ours.intersection(truth).area / ours.union(truth).area


def test_a_frame_of_a_box_room_has_its_four_corners_in_horizonnet_order(box_room):
    phi, pose, cam_h = box_room.phi_coords[0], box_room.poses[0], box_room.cam_h[0]
    layout = frame_layout(phi, cam_h)
    truth_cam = transform_points(np.column_stack([BOX[:, 0], np.zeros(4), BOX[:, 1]]), invert_pose(pose))[:, [0, 2]]
    assert len(layout.outline) == 4
    assert all(np.min(np.linalg.norm(truth_cam - corner, axis=1)) < 0.05 for corner in layout.outline)
    u, v = layout.corners[:, 0], layout.corners[:, 1]
    assert (
        layout.corners.shape == (8, 2) and np.all(np.diff(u[::2]) > 0) and np.all(u[::2] == u[1::2])
    )  # ceiling, floor per corner, left to right
    assert np.all(v[::2] < 0.5) and np.all(v[1::2] > 0.5)  # the ceiling above the horizon, the floor below
    assert layout.room_height == pytest.approx(2.8, abs=0.02)
    document = layout.horizonnet_json()
    assert document["z0"] == 50.0 and document["z1"] == pytest.approx(-50.0 * cam_h / (2.8 - cam_h), rel=0.02)
    assert document["uv"] == layout.corners.tolist()


def test_a_floor_boundary_that_makes_no_polygon_has_no_corners(box_room):
    phi = box_room.phi_coords[0].copy()
    phi[1, 10] = -0.1  # a floor point above the horizon
    layout = frame_layout(phi, box_room.cam_h[0])
    assert layout.corners.shape == (0, 2) and layout.outline.shape == (0, 2)


@pytest.mark.parametrize("footprint", [BOX, L_SHAPE, U_SHAPE], ids=["box", "L", "U"])
def test_a_room_no_frame_sees_whole_is_fused_into_its_footprint(footprint):
    views = room(footprint, n_views=16, width=512, seed=3)
    singles = [
        iou(frame_layout(phi, h).outline, footprint) for phi, h in zip(views.phi_coords, views.cam_h)
    ]  # camera frame: only the area counts here
    fused = fuse_room(views.phi_coords, views.poses, views.cam_h, aggregate=None)
    assert iou(fused.polygon, footprint) >= 0.97
    assert fused.area == pytest.approx(shapely.Polygon(footprint).area, rel=0.04) and fused.height == pytest.approx(
        2.8, abs=0.02
    )
    assert fused.support == tuple(range(16))
    assert shapely.Polygon(fused.polygon).exterior.is_ccw and len(fused.polygon) == len(footprint)  # its corners
    if len(footprint) > 4:
        assert min(singles) < 0.9  # a precondition: some frames see only part of the room


def test_noisy_frames_fuse_into_a_footprint_better_than_the_average_frame():
    views = room(L_SHAPE, n_views=12, width=512, seed=4)
    rng = np.random.default_rng(0)
    # Each frame wrong in its own way: a smooth error along its columns, as a model's are.
    columns = np.linspace(0, 2 * np.pi, 512, endpoint=False)
    noisy = views.phi_coords + 0.03 * np.sin(
        columns[None, None, :] * rng.integers(1, 4, (12, 1, 1)) + rng.uniform(0, 6, (12, 2, 1))
    )
    from mlc.footprints import world_outline

    frames = [world_outline(phi, pose, h) for phi, pose, h in zip(noisy, views.poses, views.cam_h)]
    average = np.mean([0.0 if f is None else iou(np.asarray(f.exterior.coords), L_SHAPE) for f in frames])
    for aggregate in (None, "mode", "median"):
        assert iou(fuse_room(noisy, views.poses, views.cam_h, aggregate).polygon, L_SHAPE) > average, aggregate


def test_a_wild_frame_neither_stretches_the_grid_nor_spoils_the_footprint():
    views = room(BOX, n_views=8, width=512, seed=5)
    wild = views.phi_coords.copy()
    wild[0, 1] = 1e-5  # a floor boundary on the horizon: walls kilometres away
    grid = FootprintGrid.around(np.array([[0.0, 0.0, 0.0], [5e4, 0.0, 3e4]] * 50), 0.04, 0.4)
    assert grid.shape[0] * grid.shape[1] <= MAX_CELLS * 1.01
    fused = fuse_room(wild, views.poses, views.cam_h, aggregate=None)
    assert iou(fused.polygon, BOX) >= 0.95 and 0 not in fused.support


def test_the_layouts_rows_round_trip(tmp_path, box_room):
    names = [f"f{i}" for i in range(len(box_room.phi_coords))]
    frames = [frame_layout(phi, h) for phi, h in zip(box_room.phi_coords, box_room.cam_h)]
    footprint = fuse_room(box_room.phi_coords, box_room.poses, box_room.cam_h, "mode")
    write_partition(
        tmp_path, "layouts", "box", layouts_table("box", names, box_room.phi_coords, frames, footprint, "sha", 1.0)
    )
    rows = read_layouts(tmp_path, "box")
    assert list(rows.frames) == names and rows.scale == 1.0
    np.testing.assert_allclose(rows.phi_coords, box_room.phi_coords, atol=1e-6)  # stored as float32
    np.testing.assert_allclose(rows.frames["f3"].corners, frames[3].corners)
    np.testing.assert_allclose(rows.footprint.polygon, footprint.polygon)
    assert rows.footprint.support == footprint.support and rows.footprint.area == footprint.area


def test_a_ceiling_the_model_does_not_see_is_null_in_the_served_answer_not_nan():
    model = HorizonNet(CPU_CONFIG).eval()
    head = model.linear if isinstance(model.linear, torch.nn.Linear) else model.linear[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias[4:8] = 0.2  # the ceiling boundary below the horizon in every column: no ceiling
    images = np.random.default_rng(0).integers(0, 255, (2, 64, 128, 3), dtype=np.uint8)
    answer = panorama_layouts(model, images, np.array([1.5, 1.7]))
    assert answer["room_height"] == [None, None] and answer["ceiling_height"] == [None, None]
    json.dumps(
        {key: np.asarray(value).tolist() if key == "phi_coords" else value for key, value in answer.items()}
        | {"cam_h": answer["cam_h"].tolist()},
        allow_nan=False,
    )


def test_the_served_answer_has_the_contract_shapes():
    model = HorizonNet(CPU_CONFIG).eval()
    images = np.random.default_rng(0).integers(0, 255, (2, 64, 128, 3), dtype=np.uint8)
    answer = panorama_layouts(model, images, np.array([1.5, 1.7]))
    assert answer["phi_coords"].shape == (2, 2, 128) and answer["phi_coords"].dtype == np.float32
    assert len(answer["corners"]) == len(answer["floor_polygon"]) == 2 and len(answer["room_height"]) == 2
    assert answer["cam_h"].tolist() == [1.5, 1.7]
    with pytest.raises(ValueError, match="uint8"):
        panorama_layouts(model, images.astype(np.float32), np.array([1.6, 1.6]))
    with pytest.raises(ValueError, match="W = 2 H"):
        panorama_layouts(model, images[:, :, :100], np.array([1.6, 1.6]))
    with pytest.raises(ValueError, match="positive"):
        panorama_layouts(model, images, np.array([1.6, 0.0]))


def test_each_frame_votes_with_the_nearer_of_its_own_wall_and_the_consensus(l_room):
    from mlc.footprints import FLOOR, voting_boundaries
    from mlc.pseudo_labels import multiview_pseudo_labels

    own = l_room.phi_coords.copy()
    own[0, FLOOR, :100] += 0.05  # frame 0 sees a wall nearer than the others put it there
    own[1, FLOOR, :100] -= 0.05  # frame 1 puts one farther than the others see it
    consensus = multiview_pseudo_labels(own, l_room.poses, l_room.cam_h, "median").phi
    voting = voting_boundaries(own, l_room.poses, l_room.cam_h, "median")
    np.testing.assert_array_equal(voting[:, FLOOR], np.fmax(own[:, FLOOR], consensus[:, FLOOR]))
    np.testing.assert_array_equal(voting[0, FLOOR, :100], own[0, FLOOR, :100])
    assert np.mean(voting[1, FLOOR, :100] > own[1, FLOOR, :100]) > 0.5  # where the others see that wall
    np.testing.assert_array_equal(voting[:, 0], consensus[:, 0])  # the ceiling is the consensus's
    assert voting_boundaries(own, l_room.poses, l_room.cam_h, None) is own
