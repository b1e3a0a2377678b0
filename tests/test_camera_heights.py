"""Camera heights by multi-view consistency (mlc.camera_heights, and the layouts that use them): a room whose
written heights are 5% off comes out with right ones, a bad frame does not spoil the others, and the layouts
record the heights they used."""

from __future__ import annotations

import numpy as np

from conftest import L_SHAPE, room
from mlc.camera_heights import consistent_heights
from mlc.geometry import rotation_to_quaternion
from mlc.scenes.files import FrameGeometry
from mlc.scenes.mvl import Frame, Room


def written_heights(cam_h: np.ndarray, seed: int) -> np.ndarray:
    return cam_h * (1.0 + np.random.default_rng(seed).normal(0.0, 0.05, len(cam_h)))


def test_heights_written_five_percent_off_come_out_within_one_and_a_half():
    views = room(L_SHAPE, n_views=6, width=512, seed=2)
    written = written_heights(views.cam_h, 1)
    found = consistent_heights(views.phi_coords, views.poses, written)
    before, after = np.abs(written / views.cam_h - 1), np.abs(found / views.cam_h - 1)
    assert np.median(before) > 0.02  # a precondition: the written ones are off
    assert np.median(after) < 0.015 and after.mean() < before.mean()


def test_a_frame_whose_boundary_is_wrong_does_not_move_the_others():
    views = room(L_SHAPE, n_views=6, width=512, seed=3)
    written = written_heights(views.cam_h, 1)
    phi = views.phi_coords.copy()
    phi[0, 1] *= 0.6  # frame 0's floor boundary far off: walls 1.7 times too far
    found = consistent_heights(phi, views.poses, written)
    others = np.abs(found[1:] / views.cam_h[1:] - 1)
    assert np.median(others) < 0.015
    assert abs(found[0] / written[0] - 1) <= 0.25  # the bad frame stays within the searched range


def test_one_frame_keeps_its_written_height():
    views = room(L_SHAPE, n_views=2, width=256, seed=4)
    np.testing.assert_array_equal(consistent_heights(views.phi_coords[:1], views.poses[:1], np.array([1.7])), [1.7])


def test_the_layouts_record_the_heights_they_used(tmp_path):
    from mlc.layouts import room_layouts_table

    views = room(L_SHAPE, n_views=6, width=512, seed=2)
    written = written_heights(views.cam_h, 1)
    frames = tuple(
        Frame(
            name=f"f{k}",
            room="r",
            image_path=tmp_path / f"f{k}.png",
            geometry_path=tmp_path / f"f{k}.json",
            label_path=None,
            height=256,
            width=512,
            geometry=FrameGeometry(
                translation=pose[:3, 3], quaternion=rotation_to_quaternion(pose[:3, :3]), cam_h=float(h)
            ),
        )
        for k, (pose, h) in enumerate(zip(views.poses, written))
    )
    import cv2

    for frame in frames:  # plain images: the heights, not the edges, are under test
        cv2.imwrite(str(frame.image_path), np.full((256, 512, 3), 128, np.uint8))
    laid_out = room_layouts_table(Room("r", frames), views.phi_coords, "median", "sha", 1.0, refine_heights=True)
    used = np.array(laid_out.filter(laid_out["kind"].to_numpy(zero_copy_only=False) == "frame")["cam_h"].to_pylist())
    assert np.median(np.abs(used / views.cam_h - 1)) < 0.015
    trusted = room_layouts_table(Room("r", frames), views.phi_coords, "median", "sha", 1.0)
    kept = np.array(trusted.filter(trusted["kind"].to_numpy(zero_copy_only=False) == "frame")["cam_h"].to_pylist())
    np.testing.assert_allclose(kept, written)
