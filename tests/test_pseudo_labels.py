import numpy as np
import pytest

from conftest import L_SHAPE, room
from mlc.geometry import FLOOR, boundaries_to_world, reproject
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.synth.layout import RoomViews, ray_polygon_distances


def straightforward_votes(views: RoomViews) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median, std and count of votes per column, one target frame and column at a time."""
    n, _, width = views.phi_coords.shape
    world = boundaries_to_world(views.phi_coords, views.poses, views.cam_h)
    median = np.full((n, 2, width), np.nan)
    std = np.full((n, 2, width), np.nan)
    count = np.zeros((n, 2, width), dtype=int)
    for target in range(n):
        for boundary in range(2):
            cols, phi = reproject(world[:, boundary].reshape(-1, 3), views.poses[target], width)
            for c in range(width):
                votes = phi[cols == c]
                count[target, boundary, c] = len(votes)
                if len(votes):
                    median[target, boundary, c] = np.median(votes)
                    std[target, boundary, c] = np.std(votes)
    return median, std, count


@pytest.mark.parametrize("fixture", ["box_room", "pentagon_room"])
def test_convex_rooms_reproduce_the_truth(fixture, request):
    views = request.getfixturevalue(fixture)
    labels = multiview_pseudo_labels(views.phi_coords, views.poses, views.cam_h)
    error = np.abs(labels.phi - views.phi_coords)
    assert np.mean(error < 2e-3) >= 0.99
    # Every view agrees up to the column quantisation: std is a fraction of a pixel (6e-3 rad).
    assert np.nanmedian(labels.std) < 1e-3
    assert np.nanquantile(labels.std, 0.99) < 3e-3
    # In a convex room every frame sees every wall: each column gets about one vote per frame.
    assert labels.support.mean() == pytest.approx(len(views.poses), rel=0.01)


def test_occluded_columns_of_an_l_shaped_room_have_a_large_std(l_room):
    labels = multiview_pseudo_labels(l_room.phi_coords, l_room.poses, l_room.cam_h)
    n, _, width = l_room.phi_coords.shape
    world = boundaries_to_world(l_room.phi_coords, l_room.poses, l_room.cam_h)[:, FLOOR].reshape(-1, 3)
    occluded = np.zeros((n, width), dtype=bool)
    for target in range(n):
        # A vote is occluded when its wall point lies beyond the wall this camera sees in that column.
        cols, _ = reproject(world, l_room.poses[target], width)
        centre = l_room.poses[target][[0, 2], 3]
        offsets = world[:, [0, 2]] - centre
        distance = np.linalg.norm(offsets, axis=1)
        visible = ray_polygon_distances(centre, offsets / distance[:, None], L_SHAPE)
        occluded[target, np.unique(cols[distance > visible + 0.05])] = True
    assert 0.02 < occluded.mean() < 0.5  # the room really hides some walls from some views
    std = labels.std[:, FLOOR]
    assert np.median(std[occluded]) > 0.05
    assert np.median(std[~occluded]) < 2e-3
    assert np.median(std[occluded]) > 30 * np.median(std[~occluded])


@pytest.mark.parametrize("aggregate", ["median", "mean", "mode"])
def test_aggregates_on_a_box(box_room, aggregate):
    labels = multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h, aggregate)
    error = np.abs(labels.phi - box_room.phi_coords)
    # The mode is the centre of an image row (H = W / 2): within half a row of the truth.
    tolerance = np.pi / 512 if aggregate == "mode" else 2e-3
    assert np.mean(error <= tolerance) >= 0.99


def test_the_kernel_matches_a_straightforward_implementation():
    rng = np.random.default_rng(3)
    views = room(L_SHAPE, n_views=5, width=128, seed=3)
    noisy = RoomViews(
        phi_coords=(views.phi_coords + rng.normal(0, 0.03, views.phi_coords.shape)).astype(np.float32),
        poses=views.poses,
        cam_h=views.cam_h,
    )
    labels = multiview_pseudo_labels(noisy.phi_coords, noisy.poses, noisy.cam_h)
    median, std, count = straightforward_votes(noisy)
    # The kernel projects in float32: a vote within 1e-6 rad of a column edge may change column.
    same = labels.support == count
    assert same.mean() > 0.995
    voted = same & (count > 0)
    np.testing.assert_allclose(labels.phi[voted], median[voted], atol=1e-5)
    np.testing.assert_allclose(labels.std[voted], std[voted], atol=1e-5)


def test_memory_budget_only_changes_chunking(box_room):
    default = multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h)
    tiny = multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h, memory_budget_bytes=1)
    for field in ("phi", "std", "support"):
        np.testing.assert_array_equal(getattr(default, field), getattr(tiny, field))


def test_unliftable_boundaries_cast_no_vote(box_room):
    phi = box_room.phi_coords.copy()
    phi[0] = np.nan  # a frame the model failed on
    phi[1, FLOOR, :100] = -0.1  # floor above the horizon: not liftable
    labels = multiview_pseudo_labels(phi, box_room.poses, box_room.cam_h)
    n = len(phi)
    # Frame 0 still gets pseudo-labels from the others, and they are right.
    assert (labels.support[0] > 0).all()
    assert np.mean(np.abs(labels.phi[0] - box_room.phi_coords[0]) < 2e-3) >= 0.99
    # Everyone lost frame 0's votes and frame 1's first 100 floor points.
    assert labels.support[:, FLOOR].sum() == n * (n - 1) * phi.shape[2] - n * 100
    assert np.isfinite(labels.std).all()


def test_columns_without_votes_keep_their_estimate_with_nan_std(box_room):
    phi = box_room.phi_coords[:2].copy()
    phi[:, FLOOR] = np.nan  # no floor votes at all
    labels = multiview_pseudo_labels(phi, box_room.poses[:2], box_room.cam_h[:2])
    assert (labels.support[:, FLOOR] == 0).all()
    assert np.isnan(labels.phi[:, FLOOR]).all() and np.isnan(labels.std[:, FLOOR]).all()
    # Without a floor the ceiling height is unknown, so the ceilings cannot vote either:
    # they keep the frame's own estimate.
    assert (labels.support[:, 0] == 0).all()
    np.testing.assert_array_equal(labels.phi[:, 0], phi[:, 0])


def test_labels_follow_frame_order(box_room):
    order = np.random.default_rng(0).permutation(len(box_room.poses))
    labels = multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h)
    shuffled = multiview_pseudo_labels(box_room.phi_coords[order], box_room.poses[order], box_room.cam_h[order])
    np.testing.assert_allclose(shuffled.phi, labels.phi[order], atol=1e-6)
    np.testing.assert_array_equal(shuffled.support, labels.support[order])


def test_outputs_have_the_documented_types(box_room):
    labels = multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h)
    assert labels.phi.dtype == np.float32 and labels.std.dtype == np.float32
    assert np.issubdtype(labels.support.dtype, np.integer)
    assert labels.phi.shape == labels.std.shape == labels.support.shape == box_room.phi_coords.shape


def test_degenerate_input_is_refused(box_room):
    with pytest.raises(ValueError, match="at least 2 frames"):
        multiview_pseudo_labels(box_room.phi_coords[:1], box_room.poses[:1], box_room.cam_h[:1])
    with pytest.raises(ValueError, match="poses must have shape"):
        multiview_pseudo_labels(box_room.phi_coords, box_room.poses[:3], box_room.cam_h)
    with pytest.raises(ValueError, match="aggregate"):
        multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h, "max")
    with pytest.raises(ValueError, match="distance_power"):
        multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h, distance_power=-1)
    with pytest.raises(ValueError, match="ray casting does not vote"):
        multiview_pseudo_labels(box_room.phi_coords, box_room.poses, box_room.cam_h, "ray_casting", distance_power=2)


WIDTH = 64  # a frame of 32 rows for the mode


def one_column_statistics(votes: list[float], weights: list[float], aggregate: str) -> tuple[float, float]:
    """The kernel's value and std of one column holding ``votes`` (weights empty: every vote alike)."""
    from mlc.pseudo_labels import AGGREGATES, _aggregate_columns

    phi = np.array([votes])
    columns = np.full_like(phi, 0.5, dtype=np.float32)  # every vote in column 0
    weights = np.array(weights, dtype=np.float64)
    value, std, _ = _aggregate_columns(columns, phi, weights, WIDTH, AGGREGATES.index(aggregate))
    return value[0, 0], std[0, 0]


@pytest.mark.parametrize("aggregate", ["median", "mean", "mode"])
def test_equal_weights_give_the_unweighted_statistics(aggregate):
    rng = np.random.default_rng(5)
    for count in (1, 2, 5, 8):
        votes = list(rng.uniform(-1, 1, count))
        alike = one_column_statistics(votes, [], aggregate)
        assert one_column_statistics(votes, [0.7] * count, aggregate) == pytest.approx(alike, abs=1e-12)


def test_near_votes_outweigh_more_numerous_far_ones():
    near, far = [0.30, 0.31], [0.80, 0.81, 0.82]
    weights = [25.0, 25.0, 1.0, 1.0, 1.0]  # (5 m / 1 m)^2: the near camera's votes
    assert one_column_statistics(near + far, [], "median")[0] == pytest.approx(0.80)
    assert one_column_statistics(near + far, weights, "median")[0] == pytest.approx(0.31)
    assert one_column_statistics(near + far, weights, "mean")[0] == pytest.approx(
        np.average(near + far, weights=weights)
    )
    # The mode: two far votes in row 28 of 32 outvote one near vote in row 19, unless it weighs more.
    rows = WIDTH // 2
    centre = {row: ((row + 0.5) / rows - 0.5) * np.pi for row in (19, 28)}
    assert one_column_statistics([0.3, 1.2, 1.21], [], "mode")[0] == pytest.approx(centre[28])
    assert one_column_statistics([0.3, 1.2, 1.21], [10.0, 1.0, 1.0], "mode")[0] == pytest.approx(centre[19])


def test_weighted_labels_are_exact_on_exact_input_and_free_of_the_poses_scale(box_room, pentagon_room):
    for views in (box_room, pentagon_room):
        labels = multiview_pseudo_labels(views.phi_coords, views.poses, views.cam_h, distance_power=2)
        assert np.mean(np.abs(labels.phi - views.phi_coords) < 2e-3) >= 0.99
    scaled = box_room.poses.copy()
    scaled[:, :3, 3] *= 3.0
    noisy = (box_room.phi_coords + np.random.default_rng(2).normal(0, 0.02, box_room.phi_coords.shape)).astype(
        np.float32
    )
    once = multiview_pseudo_labels(noisy, box_room.poses, box_room.cam_h, "mode", distance_power=2)
    thrice = multiview_pseudo_labels(noisy, scaled, 3.0 * box_room.cam_h, "mode", distance_power=2)
    assert np.mean(np.abs(once.phi - thrice.phi) < 1e-5) > 0.99
