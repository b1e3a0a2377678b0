"""The held-back selection benchmark picks each room's checkpoint on the other rooms only."""

import numpy as np

from benchmarks.held_back import cross_picked


def test_a_room_is_scored_by_a_pick_made_on_the_other_rooms():
    # Two rooms that disagree on the best checkpoint, and a score that knows each room's own 2D IoU: each room gets
    # the checkpoint the other room prefers, never its own best.
    iou = np.array([[0.5, 0.5], [0.9, 0.6], [0.6, 0.8]])
    picked, starting = cross_picked(iou, -iou, any_epoch=True, rng=np.random.default_rng(0))
    assert starting == 0.0 and np.allclose(picked, [0.6, 0.6])


def test_the_starting_model_is_left_out_when_asked():
    iou = np.array([[0.5] * 4, [0.7] * 4, [0.8] * 4])
    flattering = np.array([[0.0] * 4, [0.2] * 4, [0.1] * 4])  # a score that ranks the starting model first
    picked, starting = cross_picked(iou, flattering, any_epoch=True, rng=np.random.default_rng(0))
    assert starting == 1.0 and np.allclose(picked, 0.5)
    picked, starting = cross_picked(iou, flattering, any_epoch=False, rng=np.random.default_rng(0))
    assert starting == 0.0 and np.allclose(picked, 0.8)
