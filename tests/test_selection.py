"""The label-free selection scores of mlc.selection, on analytic rooms with exact boundaries."""

import numpy as np
import pytest
from test_entropy import scaled

from conftest import BOX, L_SHAPE, room
from mlc.entropy import h_mlc, h_mlc_density
from mlc.selection import (
    MAX_FLOOR_DISTANCE,
    SELECTION_SCORES,
    check_selection,
    free_space_intrusion,
    selection_scores,
    vote_spread,
)
from mlc.training.self_training import SelfTrainingConfig


def noisy(views, sigma: float, seed: int = 0) -> np.ndarray:
    return views.phi_coords + np.random.default_rng(seed).normal(0.0, sigma, views.phi_coords.shape)


@pytest.mark.parametrize("name", ["scale_free", "density", "vote_spread", "free_space"])
def test_the_non_official_scores_ignore_room_size_and_grow_with_noise(box_room, name):
    score = SELECTION_SCORES[name]
    base = score(*scaled(box_room, 1.0))
    assert score(*scaled(box_room, 0.7)) == pytest.approx(base, rel=0.02, abs=0.02)
    values = [score(noisy(box_room, sigma), box_room.poses, box_room.cam_h) for sigma in (0.0, 0.005, 0.02)]
    assert values[0] < values[1] < values[2], values


def test_the_density_score_does_not_saturate_with_few_views_where_the_official_one_does():
    # A room of 6 views x 512 columns, as a sparse capture: 3,072 floor points. Boundaries off by
    # 0.01 rad and by 0.1 rad are a good and a poor model.
    views = room(BOX, n_views=6, width=512)
    ceiling = np.log2(views.phi_coords.shape[0] * views.phi_coords.shape[2])
    good, poor = noisy(views, 0.01), noisy(views, 0.1)
    official = [h_mlc(phi, views.poses, views.cam_h) for phi in (good, poor)]
    density = [h_mlc_density(phi, views.poses, views.cam_h) for phi in (good, poor)]
    # The official score has already climbed to within a bit of log2(points) and can barely tell them apart ...
    assert ceiling - official[0] < 1.0 and official[1] - official[0] < 0.6
    # ... the density score keeps its range.
    assert ceiling - density[1] > 1.0 and density[1] - density[0] > 1.5


def test_more_views_of_an_exact_room_keep_the_density_score_in_place():
    few, many = room(L_SHAPE, n_views=4, width=512), room(L_SHAPE, n_views=32, width=512)
    excess = [
        h_mlc_density(v.phi_coords, v.poses, v.cam_h) - np.log2(v.phi_coords.shape[0] * v.phi_coords.shape[2])
        for v in (few, many)
    ]
    assert excess[0] == pytest.approx(excess[1], abs=0.5)


def test_vote_spread_is_zero_for_exact_boundaries_of_a_convex_room(box_room):
    assert vote_spread(box_room.phi_coords, box_room.poses, box_room.cam_h) < 2e-3


def test_free_space_counts_no_occluded_wall_against_the_exact_layout_of_an_l_room(l_room):
    # vote_spread does: the votes for the walls a frame cannot see land in its columns.
    assert free_space_intrusion(l_room.phi_coords, l_room.poses, l_room.cam_h) == 0.0
    assert vote_spread(l_room.phi_coords, l_room.poses, l_room.cam_h) > 0.01


def test_free_space_grows_with_noise_and_with_one_frame_far_off(l_room):
    values = [free_space_intrusion(noisy(l_room, sigma), l_room.poses, l_room.cam_h) for sigma in (0.005, 0.01, 0.02)]
    assert 0.0 < values[0] < values[1] < values[2], values
    shifted = l_room.phi_coords.copy()
    shifted[0, 1] *= 0.8  # frame 0 sees every wall 25% or more too far
    assert free_space_intrusion(shifted, l_room.poses, l_room.cam_h) > values[0]


def test_free_space_counts_floor_columns_left_at_the_horizon_as_failures(box_room):
    phi = box_room.phi_coords.copy()
    far = np.arctan(1 / MAX_FLOOR_DISTANCE) * 0.9
    phi[:, 1, : phi.shape[2] // 2] = far  # half of every frame's floor beyond the range
    value = free_space_intrusion(phi, box_room.poses, box_room.cam_h)
    assert value >= 0.5  # at least every check of the uncovered half fails
    with pytest.raises(ValueError, match="at least 2 frames"):
        free_space_intrusion(phi[:1], box_room.poses[:1], box_room.cam_h[:1])


def test_selection_scores_are_per_room_and_names_are_checked(box_room):
    class Posed:  # what selection_scores reads of a Room
        poses, cam_h = box_room.poses, box_room.cam_h

    scores = selection_scores("official", {"a": Posed()}, {"a": box_room.phi_coords})
    assert scores == {"a": pytest.approx(h_mlc(box_room.phi_coords, box_room.poses, box_room.cam_h))}
    with pytest.raises(ValueError, match="one of official, scale_free, density, vote_spread"):
        check_selection("lowest")
    with pytest.raises(ValueError, match="selection score must be one of"):
        SelfTrainingConfig(selection="lowest")


def test_the_champion_is_compared_by_its_own_score_only_on_the_same_rooms_and_score():
    from mlc.selection import champion_moves, champion_score

    calls = []

    def rescore() -> float:
        calls.append(1)
        return 0.25

    tags = {"data_key": "rooms-a", "selection": "vote_spread", "selection_score": "0.5"}
    assert champion_score(tags, "rooms-a", "vote_spread", rescore) == 0.5 and calls == []  # comparable: its tag
    assert champion_score(tags, "rooms-b", "vote_spread", rescore) == 0.25 and len(calls) == 1  # other rooms: re-scored
    assert champion_score(tags, "rooms-a", "official", rescore) == 0.25 and len(calls) == 2  # another score: re-scored
    assert (
        champion_score({}, "rooms-a", "vote_spread", rescore) == 0.25 and len(calls) == 3
    )  # an untagged (older) version
    assert champion_moves(0.4, None) and champion_moves(0.4, 0.5)
    assert not champion_moves(0.5, 0.5) and not champion_moves(0.6, 0.5)  # ties keep the first


def test_the_selection_rule_takes_the_lowest_score_and_the_first_of_equals():
    from mlc.selection import lowest_score

    candidates = [("a", 0.3), ("b", 0.1), ("c", 0.1), ("d", 0.2)]
    assert lowest_score(candidates, lambda c: c[1]) == ("b", 0.1)
    assert lowest_score(iter(candidates[::-1]), lambda c: c[1]) == ("c", 0.1)
