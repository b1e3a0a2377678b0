"""Ray-cast pseudo-labels (mlc.ray_casting) on analytic rooms with exact boundaries."""

import numpy as np
import pytest

from conftest import L_SHAPE
from mlc.geometry import CEILING, FLOOR
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.ray_casting import RayCastingConfig, ray_cast_boundaries
from mlc.ray_kernels import _LONGITUDE_ERROR, _longitude
from mlc.synth.layout import render_room_views


def test_in_a_convex_room_ray_casting_and_the_median_agree(box_room):
    cast = multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h, "ray_casting")
    median = multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h, "median")
    assert np.mean(np.abs(cast.phi - median.phi) < 2e-3) >= 0.99
    assert np.mean(np.abs(cast.phi - box_room.phi_coords) < 2e-3) >= 0.99
    assert (cast.support > 0).all() and np.isfinite(cast.std).all() and np.nanmedian(cast.std) < 1e-3


def test_in_an_l_shaped_room_the_closest_surface_wins_where_the_median_is_dragged(l_room):
    cast = multiview_pseudo_labels(l_room.phi_coords, l_room.poses, l_room.cam_h, "ray_casting")
    median = multiview_pseudo_labels(l_room.phi_coords, l_room.poses, l_room.cam_h, "median")
    truth = l_room.phi_coords
    dragged = np.abs(median.phi - truth)[:, FLOOR] > 0.01  # votes of hidden walls pulled the median off
    assert 0.02 < dragged.mean() < 0.2
    error = np.abs(cast.phi - truth)
    # Measured: 99.3% of the floor and ceiling columns within 2e-3 rad (the median 95.0%) and 94% of
    # those where the median is off by more than 0.01 rad; 99.8% with no consensus cycle.
    assert np.mean(error[:, FLOOR] < 2e-3) >= 0.99 and np.mean(error[:, CEILING] < 2e-3) >= 0.99
    assert np.mean(error[:, FLOOR][dragged] < 2e-3) >= 0.9
    assert np.median(error[:, FLOOR][dragged]) < 0.1 * np.median(np.abs(median.phi - truth)[:, FLOOR][dragged])
    no_cycles = ray_cast_boundaries(l_room.phi_coords, l_room.poses, l_room.cam_h, RayCastingConfig(cycles=0))[0]
    assert np.mean(np.abs(no_cycles - truth)[:, FLOOR] < 2e-3) >= 0.99


def test_exact_input_gives_exact_labels_in_sparse_l_rooms():
    """Issue 26's exactness target: over L rooms of 10 views at W = 512, at least 97% of the columns
    within 2e-3 rad, and more than the median's. Votes beside an oblique wall cross the ray where
    that wall does; their projection on the ray (the published depth) left 8.5% of them off."""
    exact, median_exact = [], []
    for seed in range(4):
        room = render_room_views(L_SHAPE, 10, 512, np.random.default_rng(seed))
        for aggregate, scores in (("ray_casting", exact), ("median", median_exact)):
            labels = multiview_pseudo_labels(room.phi_coords, room.poses, room.cam_h, aggregate)
            scores.append(np.mean(np.abs(labels.phi - room.phi_coords) < 2e-3))
    assert np.mean(exact) >= 0.97 and np.mean(exact) > np.mean(median_exact)
    assert min(exact) >= 0.94


def test_the_published_projection_depth_stays_available_and_is_less_exact(l_room):
    truth = l_room.phi_coords
    shares = {
        depth: np.mean(
            np.abs(
                ray_cast_boundaries(truth, l_room.poses, l_room.cam_h, RayCastingConfig(member_depth=depth))[0] - truth
            )
            < 2e-3
        )
        for depth in ("crossing", "projection")
    }
    assert shares["projection"] < shares["crossing"] - 0.01
    with pytest.raises(ValueError, match="member_depth"):
        RayCastingConfig(member_depth="minimum")


def test_thresholds_follow_the_room_scale(l_room):
    """Distances are in camera heights: up-to-scale poses (translations and cam_h x 3.7) give the same labels."""
    poses = l_room.poses.copy()
    poses[:, :3, 3] *= 3.7
    metric = multiview_pseudo_labels(l_room.phi_coords, l_room.poses, l_room.cam_h, "ray_casting")
    scaled = multiview_pseudo_labels(l_room.phi_coords, poses, l_room.cam_h * 3.7, "ray_casting")
    assert np.mean(np.abs(scaled.phi - metric.phi) < 1e-4) >= 0.99


def test_rays_without_members_keep_the_frames_own_boundaries(box_room):
    """Nothing within reach (max depth below every wall): the input comes back, unmeasured."""
    phi, std, support = ray_cast_boundaries(
        box_room.phi_coords, box_room.poses, box_room.cam_h, RayCastingConfig(max_depth=0.2)
    )
    assert (support == 0).all() and np.isnan(std).all()
    np.testing.assert_allclose(phi, box_room.phi_coords.astype(np.float32))


def test_a_frame_without_boundaries_still_gets_labels_and_bad_input_is_refused(box_room):
    phi = box_room.phi_coords.copy()
    phi[0] = np.nan
    cast = multiview_pseudo_labels(phi, box_room.poses, box_room.cam_h, "ray_casting")
    assert np.mean(np.abs(cast.phi[0] - box_room.phi_coords[0]) < 2e-3) >= 0.98
    with pytest.raises(ValueError, match="at least 2 frames"):
        ray_cast_boundaries(phi[:1], box_room.poses[:1], box_room.cam_h[:1])
    with pytest.raises(ValueError, match="cycles"):
        RayCastingConfig(cycles=-1)


def test_the_fast_longitude_stays_within_the_margin_its_windows_allow():
    # It only places each point's window of candidate columns, widened by _LONGITUDE_ERROR; the
    # members are tested exactly. So it must never be further off than that, in any octant.
    theta = np.concatenate([np.linspace(-np.pi, np.pi, 20001), np.arange(-4, 5) * np.pi / 4])
    for radius in (1e-6, 1.0, 40.0):
        x, z = radius * np.sin(theta), radius * np.cos(theta)
        error = np.array([_longitude(a, b) for a, b in zip(x, z)]) - np.arctan2(x, z)
        error = (error + np.pi) % (2 * np.pi) - np.pi  # +pi and -pi are one longitude
        assert np.abs(error).max() < _LONGITUDE_ERROR / 5
    assert _longitude(0.0, 0.0) == 0.0
