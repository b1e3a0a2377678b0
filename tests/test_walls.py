"""Walls, corners and heights against rooms with known truth (mlc.walls, mlc.plan_metrics, mlc.footprints,
mlc.layouts): corner counts, corner positions in centimetres, wall angles and room heights, not only IoU."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from conftest import BOX, L_SHAPE, PENTAGON, room
from mlc.evidence_raster import EvidenceRaster
from mlc.footprints import fuse_room
from mlc.layouts import frame_layout, room_in_view
from mlc.plan_metrics import angle_matches, corner_matches, counter_clockwise, interior_angles
from mlc.walls import fit_walls, resample_ring

SHEARED_L = np.array([[0.0, 0.0], [6.0, 0.0], [7.2, 3.0], [4.2, 3.0], [5.4, 6.0], [2.4, 6.0]])  # walls at 68 degrees
HEXAGON = np.array(
    [[0.0, 0.0], [3.0, -1.0], [5.5, 0.5], [5.8, 3.5], [2.0, 5.5], [-0.5, 2.5]]
)  # no two walls 6 degrees apart
U_SHAPE = np.array([[0.0, 0.0], [7.0, 0.0], [7.0, 5.0], [5.0, 5.0], [5.0, 2.0], [2.0, 2.0], [2.0, 5.0], [0.0, 5.0]])
ROOMS = {"box": BOX, "L": L_SHAPE, "U": U_SHAPE, "sheared L": SHEARED_L, "hexagon": HEXAGON, "pentagon": PENTAGON}


def corner_errors(predicted: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Each true corner's distance to the nearest predicted one."""
    return np.linalg.norm(true[:, None] - predicted[None], axis=2).min(axis=1)


def same_angles(predicted: np.ndarray, true: np.ndarray, degrees: float) -> bool:
    ours, theirs = interior_angles(counter_clockwise(predicted)), interior_angles(counter_clockwise(true))
    return len(ours) == len(theirs) and np.allclose(np.sort(ours), np.sort(theirs), atol=degrees)


@pytest.mark.parametrize("name", list(ROOMS))
def test_noisy_wall_evidence_gives_the_true_corners_within_three_centimetres(name):
    truth = ROOMS[name]
    points = resample_ring(truth, 0.02)
    noisy = points + np.random.default_rng(0).normal(0.0, 0.01, points.shape)
    corners = fit_walls(noisy, 1.6)
    assert len(corners) == len(truth)
    assert corner_errors(corners, truth).max() < 0.03  # 1 cm noise, amplified where walls meet at 50-60 degrees
    assert same_angles(corners, truth, 1.0)


@pytest.mark.parametrize("degrees", [0.0, 17.0, 40.0])
def test_a_raster_staircase_is_one_straight_wall_per_side(degrees):
    turn = np.radians(degrees)
    rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    truth = BOX @ rotation.T
    staircase = np.round(resample_ring(truth, 0.01) / 0.04) * 0.04  # cells of 4 cm, as the fused grid's
    corners = fit_walls(staircase, 1.6)
    assert len(corners) == 4
    assert corner_errors(corners, truth).max() < 0.05
    assert same_angles(corners, truth, 1.0)


def test_a_bump_in_one_wall_is_no_wall_of_its_own():
    bumped = resample_ring(BOX, 0.02)
    on_left_wall = (bumped[:, 0] < 1e-9) & (bumped[:, 1] > 1.5) & (bumped[:, 1] < 2.5)
    bumped[on_left_wall, 0] -= 0.15 * np.sin(np.pi * (bumped[on_left_wall, 1] - 1.5))  # 15 cm out over 1 m
    corners = fit_walls(bumped, 1.6)
    assert len(corners) == 4 and corner_errors(corners, BOX).max() < 0.05


def test_an_outline_that_is_no_polygon_has_no_walls():
    assert fit_walls(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), 1.6).shape == (0, 2)


@pytest.mark.parametrize("name", ["box", "L", "U", "sheared L"])
def test_a_fused_room_has_its_true_corners_angles_and_height(name):
    truth = ROOMS[name]
    views = room(truth, n_views=16, width=512, seed=3)
    fused = fuse_room(views.phi_coords, views.poses, views.cam_h, aggregate=None)
    assert len(fused.polygon) == len(truth)
    assert corner_errors(fused.polygon, truth).max() < 0.05  # 5 cm, cells are 4 cm
    assert same_angles(fused.polygon, truth, 1.0)
    assert fused.height == pytest.approx(2.8, abs=0.01)


def test_a_frame_alone_has_its_room_corners_and_height(box_room):
    layout = frame_layout(box_room.phi_coords[0], box_room.cam_h[0])
    assert len(layout.outline) == 4 and layout.corners.shape == (8, 2)
    assert same_angles(layout.outline, BOX, 1.0)
    assert layout.room_height == pytest.approx(2.8, abs=0.01)


def test_a_frame_in_a_fused_room_takes_its_corners_and_height_and_one_outside_it_its_own(l_room):
    fused = fuse_room(l_room.phi_coords, l_room.poses, l_room.cam_h, aggregate=None)
    for pose, h in zip(l_room.poses, l_room.cam_h):
        outline, height = room_in_view(fused, pose, h)
        assert len(outline) == 6 and height == fused.height  # round the L's corner too: the room's corners
        assert shapely.Polygon(outline).area == pytest.approx(shapely.Polygon(L_SHAPE).area, rel=0.02)
    away = l_room.poses[0].copy()
    away[[0, 2], 3] = [20.0, 20.0]  # a camera the fusion puts far outside the room
    assert room_in_view(fused, away, l_room.cam_h[0]) is None


def test_corners_match_one_to_one_within_the_threshold():
    shifted = L_SHAPE + np.array([0.08, 0.0])
    assert corner_matches(shifted, L_SHAPE, 0.10).f1 == 1.0 and corner_matches(shifted, L_SHAPE, 0.05).f1 == 0.0
    doubled = np.vstack([L_SHAPE, L_SHAPE + 0.01])  # two predictions at one corner: one of them counts
    matches = corner_matches(doubled, L_SHAPE, 0.10)
    assert (matches.hits, matches.precision, matches.recall) == (6, 0.5, 1.0)


def test_an_angle_counts_only_at_a_matched_corner_within_five_degrees():
    assert angle_matches(L_SHAPE, L_SHAPE, 0.10).f1 == 1.0
    leaning = L_SHAPE.copy()
    leaning[2, 0] += 0.3  # the wall at x = 6 leans by 5.7 degrees: the angles at both its ends are off
    assert angle_matches(leaning, L_SHAPE, 0.5).hits == 4 and angle_matches(leaning, L_SHAPE, 0.1).hits == 4


@pytest.mark.parametrize(
    "candidate",
    [BOX * 1.2, L_SHAPE + 0.3, HEXAGON, SHEARED_L[::-1] * 0.9],
    ids=["larger box", "shifted L", "hexagon", "sheared L"],
)
def test_the_rasterised_disagreement_is_the_area_where_two_polygons_differ(candidate):
    evidence = shapely.Polygon(L_SHAPE)
    raster = EvidenceRaster.of(evidence, 0.02, 2.0)
    polygon = shapely.Polygon(counter_clockwise(candidate))
    expected = polygon.symmetric_difference(evidence).area
    assert raster.disagreement(counter_clockwise(candidate)) == pytest.approx(expected, abs=0.02 * polygon.length)
    assert raster.disagreement(counter_clockwise(L_SHAPE)) == pytest.approx(0.0, abs=1e-9)
    assert raster.disagreement(counter_clockwise(candidate) + 50.0) == float("inf")  # off the grid
