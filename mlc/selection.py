"""The label-free selection score: which checkpoint (epoch, learning rate, round) to keep.

Selection needs a number that falls as a model's layouts of a room become more consistent
across its views, computed from poses and predictions only. The candidates, by name:

- ``official``: the paper's H_MLC (:func:`mlc.entropy.h_mlc`), fixed 2.5 cm cells. With a few
  thousand floor points per room it saturates near ``log2(points)`` and mostly counts how many
  cells the predicted room covers, so it prefers rooms predicted smaller, consistent or not.
- ``scale_free``: H_MLC with cells of 1% of the predicted room's size
  (:func:`mlc.entropy.h_mlc_scale_free`); no size bias, same saturation with few views.
- ``density``: H_MLC with cells sized to the point density along the boundary
  (:func:`mlc.entropy.h_mlc_density`): a perfectly consistent room fills a fixed number of
  points per cell whatever its size and its number of views, so the score does not saturate.
- ``vote_spread``: the mean relative disagreement of the re-projected floor votes in each
  column (:func:`vote_spread`), a direct leave-nothing-out measure of multi-view disagreement.
  Occlusion fools it: a frame's votes for walls another frame cannot see land in that frame's
  columns as disagreement, so the exact layout of an L room scores worse than its convex hull.
- ``free_space``: how far the frames' floor boundaries intrude into each other's seen floor
  (:func:`free_space_intrusion`); a wall hidden behind a nearer one says nothing, so occlusion
  costs the exact layout nothing, and floor columns a frame leaves at the horizon count as
  failures (a coverage term).

Lower is better for all of them. ``h_mlc`` (the official value) is always computed and
reported beside the configured score.
"""

from __future__ import annotations

from typing import Callable, Iterable, Mapping, TypeVar

import numpy as np

from mlc.entropy import h_mlc, h_mlc_density, h_mlc_scale_free
from mlc.geometry import (
    FLOOR,
    boundaries_to_world,
    check_boundaries,
    check_poses,
    invert_pose,
    longitude_columns,
    spherical,
    transform_points,
)
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.scenes.mvl import Room

RoomScore = Callable[[np.ndarray, np.ndarray, np.ndarray], float]

# Relative spreads are capped so that a column whose floor boundary grazes the horizon (a
# distance that explodes) counts as one full disagreement, not as infinity.
MAX_RELATIVE_SPREAD = 1.0


def vote_spread(phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray) -> float:
    """Mean relative spread of a room's floor votes: how much its frames disagree on each wall.

    Every frame's floor boundary is re-projected into every frame (the pseudo-label votes of
    :func:`mlc.pseudo_labels.multiview_pseudo_labels`); a column's angular std ``s`` at latitude
    ``phi`` is a relative spread of wall distance of ``2 s / sin(2 phi)`` (the derivative of
    ``cam_h / tan(phi)`` over the distance), which does not depend on the room's scale. Mean over
    the columns with at least two votes, each capped at ``MAX_RELATIVE_SPREAD``.
    """
    labels = multiview_pseudo_labels(phi_coords, poses, cam_h)
    floor_phi, floor_std = labels.phi[:, FLOOR].astype(np.float64), labels.std[:, FLOOR].astype(np.float64)
    voted = (labels.support[:, FLOOR] >= 2) & np.isfinite(floor_std) & (floor_phi > 0)
    if not voted.any():
        raise ValueError("no floor column received two votes; the frames do not see a common floor")
    relative = 2 * floor_std[voted] / np.sin(2 * floor_phi[voted])
    return float(np.mean(np.minimum(relative, MAX_RELATIVE_SPREAD)))


# A floor boundary farther than this (in camera heights: 30 m at 1.5 m) is taken as no boundary at
# all: a column the model left at the horizon, which a score must not reward with silence.
MAX_FLOOR_DISTANCE = 20.0
# Relative intrusions up to this (beyond the local step between columns) are discretisation, not
# disagreement (chosen on the dev rooms of benchmarks.adversarial: with it, no exact layout there
# has an intrusion).
INTRUSION_TOLERANCE = 0.005


def free_space_intrusion(phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray) -> float:
    """Mean intrusion of a room's floor boundaries into the floor its other frames see.

    A frame's floor boundary says that the floor is free up to it. Every other frame's floor
    point is re-projected into the frame: below the boundary (nearer to the camera) it
    contradicts the frame, by the relative depth ``1 - d_boundary / d_point`` of the intrusion
    (``tan(phi_boundary) / tan(phi_point)``, free of the room's scale); behind it, it is hidden
    and counts nothing, so the walls one frame sees and another cannot never count against the
    exact layout. At the point's longitude the nearer of the two neighbouring columns is the
    boundary, and an intrusion counts only beyond the largest relative step between the four
    nearest columns plus ``INTRUSION_TOLERANCE``: between two column centres a boundary can come
    nearer than both (a corner pointing at the camera, an occluding edge), by up to about that
    step. A floor column farther than ``MAX_FLOOR_DISTANCE`` camera heights (or at the horizon)
    is uncovered: its point fails all of its checks, and it bounds nothing (any point seen
    through it intrudes fully). The score is the mean over every (point, other frame) check, in
    ``[0, 1]``; 0 is a room the frames agree on.
    """
    phi_coords, cam_h = check_boundaries(phi_coords, cam_h)
    n_frames, _, width = phi_coords.shape
    if n_frames < 2:
        raise ValueError(f"free-space intrusion needs at least 2 frames of a room, got {n_frames}")
    poses = check_poses(poses, n_frames)
    floor = phi_coords[:, FLOOR]
    with np.errstate(invalid="ignore"):
        covered = np.isfinite(floor) & (np.tan(floor) * MAX_FLOOR_DISTANCE > 1)  # (N, W)
    world = boundaries_to_world(phi_coords, poses, cam_h)[:, FLOOR]  # (N, W, 3)
    world_to_camera = invert_pose(poses)
    # A bound of latitude 0 (the horizon) for an uncovered column: every point below it intrudes fully.
    bound = np.tan(np.where(covered, floor, 0.0))
    intrusion = 0.0
    for target in range(n_frames):
        sources = np.delete(np.arange(n_frames), target)
        points = world[sources][covered[sources]]  # (P, 3)
        theta, phi = spherical(transform_points(points, world_to_camera[target]))
        left = np.floor(longitude_columns(theta, width)).astype(np.int64)
        window = bound[target, (left[:, None] + np.arange(-1, 3)) % width]  # (P, 4): the point between columns 1 and 2
        with np.errstate(invalid="ignore", divide="ignore"):
            depth = np.where(phi > 0, 1.0 - window[:, 1:3].max(axis=1) / np.tan(phi), 0.0)
            pairs = np.stack([window[:, :-1], window[:, 1:]])
            farther, nearer = pairs.min(axis=0), pairs.max(axis=0)
            steps = np.where(farther > 0, 1.0 - farther / nearer, 0.0)
        intrusion += float(np.sum(np.maximum(depth - steps.max(axis=1) - INTRUSION_TOLERANCE, 0.0)))
    uncovered_checks = float(np.sum(~covered)) * (n_frames - 1)
    return (intrusion + uncovered_checks) / (n_frames * (n_frames - 1) * width)


SELECTION_SCORES: Mapping[str, RoomScore] = {
    "official": h_mlc,
    "scale_free": h_mlc_scale_free,
    "density": h_mlc_density,
    "vote_spread": vote_spread,
    "free_space": free_space_intrusion,
}
# Chosen on the dev seeds (docs/experiments: part `default_recipe` and the adversarial suite): it picked as well as
# vote_spread or better in every run of both regimes, and no consistent-but-wrong layout fools it.
DEFAULT_SELECTION = "free_space"


def check_selection(name: str) -> str:
    """``name`` if it is a selection score, else a ``ValueError`` naming the choices."""
    if name not in SELECTION_SCORES:
        raise ValueError(f"selection score must be one of {', '.join(SELECTION_SCORES)}, got {name!r}")
    return name


def scores_by(score: RoomScore, rooms: Mapping[str, Room], predictions: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Each room's ``score`` from ``predictions`` ((N, 2, W) per room)."""
    return {name: score(predictions[name], room.poses, room.cam_h) for name, room in rooms.items()}


def selection_scores(
    selection: str, rooms: Mapping[str, Room], predictions: Mapping[str, np.ndarray]
) -> dict[str, float]:
    """Each room's ``selection`` score (one of :data:`SELECTION_SCORES`); a dataset's is their mean
    (:func:`mean_score`)."""
    return scores_by(SELECTION_SCORES[check_selection(selection)], rooms, predictions)


def mean_score(score: RoomScore, rooms: Mapping[str, Room], predictions: Mapping[str, np.ndarray]) -> float:
    """A dataset's ``score``, what a checkpoint is selected by: the mean of its rooms' scores."""
    return float(np.mean(list(scores_by(score, rooms, predictions).values())))


def champion_score(
    champion_tags: Mapping[str, str], data_key: str, selection: str, rescore: Callable[[], float]
) -> float:
    """The current champion's score by ``selection`` on the data of ``data_key`` (the rooms' content).

    Its registered score when it was scored that way on that data (tags ``data_key``, ``selection``,
    ``selection_score``); otherwise ``rescore()``: scores of other rooms or of another score are
    not comparable."""
    if champion_tags.get("data_key") == data_key and champion_tags.get("selection") == selection:
        return float(champion_tags["selection_score"])
    return float(rescore())


Choice = TypeVar("Choice")


def lowest_score(candidates: Iterable[Choice], score: Callable[[Choice], float]) -> Choice:
    """The selection rule: the candidate (epoch, learning rate, round) of lowest selection score,
    the first of equals; a registered model replaces the champion by the same rule (:func:`champion_moves`)."""
    return min(candidates, key=score)


def champion_moves(selection_score: float, champion: float | None) -> bool:
    """Whether a new model with ``selection_score`` replaces a champion scoring ``champion`` (None: no
    champion yet): only a strictly lower score moves it, so ties keep the first."""
    return champion is None or selection_score < champion
