"""Room heights from the images' ceiling edges (mlc.ceiling_edges) on rendered rooms with known truth, where the
model's ceiling boundary is biased as the shipped model's is on target rooms."""

from __future__ import annotations

import numpy as np
import pytest

from mlc.ceiling_edges import edge_map, height_from_edges
from mlc.footprints import fuse_room
from mlc.geometry import pose_matrix, yaw_rotation
from mlc.layouts import frame_layout
from mlc.synth.generate import room_stream, room_with_cameras
from mlc.synth.layout import footprint_boundaries
from mlc.synth.render import render_panorama

HEIGHT = 128
CEILING_BIAS = 0.8  # metres: the shipped model's ceilings on target rooms are 0.6-1.0 m too high


@pytest.fixture(scope="module")
def rendered_room():
    """A furnished target-domain room seen by four cameras at different heights: its images, poses, camera
    heights, exact boundaries, boundaries whose ceiling is 0.8 m too high, and its true height."""
    spec, positions, _ = room_with_cameras("target", 4, room_stream("target", 3, 0), clutter=0.3)
    cam_h = np.array([1.35, 1.5, 1.6, 1.7])
    yaws = np.linspace(-2.0, 2.5, 4)
    poses = np.stack([pose_matrix(yaw_rotation(a), (x, -h, z)) for (x, z), h, a in zip(positions, cam_h, yaws)])
    images = [render_panorama(spec, pose, h, HEIGHT, noise_seed=k) for k, (pose, h) in enumerate(zip(poses, cam_h))]

    def boundaries(room_height: float) -> np.ndarray:
        return np.stack(
            [footprint_boundaries(spec.footprint_xz, p, h, room_height, 2 * HEIGHT) for p, h in zip(poses, cam_h)]
        )

    exact, higher = boundaries(spec.room_height), boundaries(spec.room_height + CEILING_BIAS)
    biased = np.stack([higher[:, 0], exact[:, 1]], axis=1)  # only the ceiling is off
    return images, poses, cam_h, exact, biased, spec


def test_the_ceiling_edge_gives_the_true_height_where_the_models_ceiling_is_far_off(rendered_room):
    images, poses, cam_h, exact, biased, spec = rendered_room
    without_images = fuse_room(biased, poses, cam_h, aggregate=None)
    assert without_images.height - spec.room_height > 0.5  # the biased ceiling, trusted
    with_images = fuse_room(biased, poses, cam_h, aggregate=None, edges=[edge_map(image) for image in images])
    assert abs(with_images.height - spec.room_height) < 0.02


def test_the_true_walls_give_the_height_within_a_centimetre_whatever_the_candidate_grid(rendered_room):
    images, poses, cam_h, _, _, spec = rendered_room
    edges = [edge_map(image) for image in images]
    assert abs(height_from_edges(edges, poses, cam_h, spec.footprint_xz) - spec.room_height) < 0.01
    # One frame alone fixes it as well (the served model's one panorama), its walls given.
    assert abs(height_from_edges(edges[:1], poses[:1], cam_h[:1], spec.footprint_xz) - spec.room_height) < 0.02


def test_one_panorama_gets_its_height_from_its_own_edges(rendered_room):
    images, poses, cam_h, _, biased, spec = rendered_room
    heights = [frame_layout(phi, h, edges=edge_map(image)).room_height for phi, h, image in zip(biased, cam_h, images)]
    trusted = [frame_layout(phi, h).room_height for phi, h in zip(biased, cam_h)]
    assert np.median(np.abs(np.array(heights) - spec.room_height)) < 0.05
    assert np.median(np.array(trusted) - spec.room_height) > 0.5


def test_an_image_without_edges_leaves_the_height_to_the_models_ceiling(rendered_room):
    _, poses, cam_h, exact, _, spec = rendered_room
    blank = [edge_map(np.full((HEIGHT, 2 * HEIGHT, 3), 128, np.uint8)) for _ in poses]
    assert np.isnan(height_from_edges(blank, poses, cam_h, spec.footprint_xz))
    assert abs(fuse_room(exact, poses, cam_h, aggregate=None, edges=blank).height - spec.room_height) < 0.02


def test_a_real_photograph_with_its_annotated_walls_gives_its_annotated_height():
    import cv2
    from test_metrics import real_corners
    from test_serving import PHOTO

    theta, distance, cam_h, height = real_corners()
    walls = np.stack([distance * np.sin(theta), distance * np.cos(theta)], axis=1)  # the camera's top view
    photo = cv2.cvtColor(cv2.imread(str(PHOTO)), cv2.COLOR_BGR2RGB)
    found = height_from_edges([edge_map(photo)], np.eye(4)[None], np.array([cam_h]), walls)
    assert abs(found - height) < 0.05  # 2.94 m against the annotation's 2.98
