"""Ray-cast pseudo-labels (``aggregate="ray_casting"``) against the median: speed, and quality on real predictions.

Part ``speed``: rooms of ``n`` frames with model-like noise on exact boundaries (2e-2 rad, as
``benchmarks/pseudo_labels.py``), an L-shaped footprint so that occlusion is present. Targets
for a 40-frame room at W = 1024 with 15 cycles on 2 cores: at most 2 s (issue "Geometry-aware
pseudo-labels") and at most 10 times the median's time (issue 26). Also the pseudo-labels'
accuracy on the same rooms (share of columns within 2e-3 rad of the truth on the exact
boundaries; median absolute error on the noisy ones), and issue 26's exactness target over
L rooms of 10 views at W = 512: at least 97% of the columns within 2e-3 rad, and above the median.

Part ``quality``: the shipped model's predictions on rendered target-domain rooms (256 x 512) of
two sets, the standard ``target`` domain and the ``nonconvex`` one (L, T, U shapes and two rooms
through an opening, more furniture), 3 seeds each; GT 2D IoU of the predictions, of their median
pseudo-labels and of their ray-cast ones (from the predictions, and from the median labels), and
the share of columns occluded in the set (a column of a frame is occluded when some other view's
floor boundary falls in it beyond the wall this frame sees there, by more than 5%).

Part ``cycles``: how many consensus cycles (0, 1, 3, 15: the published default): the share of
columns within 2e-3 rad of the truth in the analytic L-shaped room of the tests (exact
boundaries, 16 views at W = 1024; all columns, and those where the median is dragged by more
than 0.01 rad), beside ray casting minus median on the model's predictions of part ``quality``.

    .venv/bin/python -m benchmarks.ray_casting --part speed --write     # a minute
    .venv/bin/python -m benchmarks.ray_casting --part quality --write   # a few minutes
    .venv/bin/python -m benchmarks.ray_casting --part cycles --write    # a few minutes
    .venv/bin/python -m benchmarks.ray_casting --part member_depth --write  # about 5 minutes

Part ``member_depth``: a member's depth where its own wall crosses the ray (the default) against
its projection on the ray (the published depth), on the dev rooms of
:mod:`benchmarks.capture_conditions` (3 seeds, 6 rooms x 12 views), exact and under the costliest
conditions; GT 2D IoU per room, paired with the median's and with each other.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from benchmarks.capture_conditions import HEIGHT, ROOMS, VIEWS, condition_rooms
from benchmarks.common import median_seconds, points, verdict, write_section
from benchmarks.protocol import benchmark_seeds, mean_interval, paired_interval
from mlc.evaluation import score_predictions, score_pseudo_labels
from mlc.geometry import FLOOR, boundaries_to_world, reproject
from mlc.inference import room_predictions
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.ray_casting import RayCastingConfig
from mlc.scenes import load_split
from mlc.scenes.mvl import read_room_labels
from mlc.synth.generate import SynthConfig, generate_dataset
from mlc.synth.layout import render_room_views

L_SHAPE = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 3.0], [3.0, 3.0], [3.0, 6.0], [0.0, 6.0]])
CASES = ((12, 512), (40, 512), (12, 1024), (40, 1024))
NOISE_RAD = 0.02
SEEDS = (5000, 5001, 5002)
FROM_PREDICTIONS = RayCastingConfig(start="predictions")


def speed(repeats: int) -> str:
    lines = [
        (
            "| frames x columns | median (s) | ray casting, 15 cycles (s) | ratio | target (40 x 1024) | exact input:"
            " within 2e-3 rad, median / ray casting | noisy input: median abs error (rad), median / ray casting |"
        ),
        "|---|---:|---:|---:|---|---|---|",
    ]
    for frames, width in CASES:
        rng = np.random.default_rng(frames + width)
        room = render_room_views(L_SHAPE, frames, width, rng)
        noisy = room.phi_coords + rng.normal(0.0, NOISE_RAD, room.phi_coords.shape)
        seconds = {
            a: median_seconds(lambda a=a: multiview_pseudo_labels(noisy, room.poses, room.cam_h, a), repeats)
            for a in ("median", "ray_casting")
        }
        exact = {
            a: np.mean(
                np.abs(multiview_pseudo_labels(room.phi_coords, room.poses, room.cam_h, a).phi - room.phi_coords) < 2e-3
            )
            for a in seconds
        }
        error = {
            a: np.nanmedian(np.abs(multiview_pseudo_labels(noisy, room.poses, room.cam_h, a).phi - room.phi_coords))
            for a in seconds
        }
        ratio = seconds["ray_casting"] / seconds["median"]
        target = (
            f"2 s {verdict(seconds['ray_casting'] <= 2.0)}, 10x {verdict(ratio <= 10.0)}"
            if (frames, width) == (40, 1024)
            else ""
        )
        lines.append(
            f"| {frames} x {width} | {seconds['median']:.3f} | {seconds['ray_casting']:.3f} |"
            f" {ratio:.1f}x | {target} | {exact['median']:.1%} /"
            f" {exact['ray_casting']:.1%} | {error['median']:.4f} / {error['ray_casting']:.4f} |"
        )
        print(lines[-1], file=sys.stderr, flush=True)
    cast, median = sparse_l_rooms_exactness()
    exact_target = verdict(cast >= 0.97 and cast > median)
    return section(
        "speed",
        f"Median of {repeats} runs after a warm-up (numba compiled and cached), L-shaped room (6 x 6 m), noise"
        f" {NOISE_RAD} rad on the exact boundaries. Exact input in {EXACT_ROOMS} L rooms of 10 views at W = 512"
        f" (camera draws 0-{EXACT_ROOMS - 1}): {cast:.1%} of the ray-cast columns within 2e-3 rad against the"
        f" median's {median:.1%} (target at least 97% and above the median: {exact_target}).",
        lines,
    )


EXACT_ROOMS = 8


def sparse_l_rooms_exactness(config: RayCastingConfig = RayCastingConfig()) -> tuple[float, float]:
    """Mean share of columns within 2e-3 rad of exact input, ray casting (``config``) and median, over L rooms
    of 10 views."""
    shares: dict[str, list[float]] = {"ray_casting": [], "median": []}
    for draw in range(EXACT_ROOMS):
        room = render_room_views(L_SHAPE, 10, 512, np.random.default_rng(draw))
        for aggregate, share in shares.items():
            labels = multiview_pseudo_labels(room.phi_coords, room.poses, room.cam_h, aggregate, ray_casting=config).phi
            share.append(float(np.mean(np.abs(labels - room.phi_coords) < 2e-3)))
    return float(np.mean(shares["ray_casting"])), float(np.mean(shares["median"]))


def occluded_columns(truth: np.ndarray, poses: np.ndarray, cam_h: np.ndarray, margin: float = 0.05) -> np.ndarray:
    """Per frame and column ``(N, W)``: whether another view's true floor boundary falls in the column
    more than ``margin`` (relative) beyond the wall this frame sees there."""
    n, _, width = truth.shape
    world = boundaries_to_world(truth, poses, cam_h)[:, FLOOR].reshape(-1, 3)
    world = world[np.isfinite(world).all(axis=1)]
    occluded = np.zeros((n, width), dtype=bool)
    for target in range(n):
        cols, phi = reproject(world, poses[target], width)
        seen = cam_h[target] / np.tan(truth[target, FLOOR])  # horizontal distance of the visible wall per column
        with np.errstate(divide="ignore", invalid="ignore"):
            beyond = cam_h[target] / np.tan(phi) > (1 + margin) * seen[cols]
        occluded[target, np.unique(cols[beyond & (cols >= 0)])] = True
    return occluded


def prediction_sets(work: Path, rooms: int, views: int):
    """Per set (``target``, ``nonconvex``) and seed: the rooms and the shipped model's predictions of them."""
    model = load_horizonnet(SHIPPED_CHECKPOINT)
    for domain in ("target", "nonconvex"):
        for seed in SEEDS:
            data = work / f"{domain}-s{seed}-{rooms}x{views}"
            if not (data / "scene_list__train.json").exists():
                generate_dataset(
                    data, SynthConfig(domain=domain, rooms=rooms, views=views, height=256, seed=seed, split="train")
                )
            split = load_split(data, "train").rooms
            yield domain, seed, split, room_predictions(model, split)


def labels_iou(split: dict, predictions: dict, aggregate: str, config: RayCastingConfig = RayCastingConfig()) -> float:
    """GT 2D IoU (%) of the pseudo-labels of ``predictions`` by ``aggregate``."""
    labels = {
        n: multiview_pseudo_labels(predictions[n], r.poses, r.cam_h, aggregate, ray_casting=config).phi
        for n, r in split.items()
    }
    return 100 * score_predictions(split, labels).iou_2d


def quality(work: Path, rooms: int, views: int) -> str:
    lines = [
        (
            "| set | seed | occluded columns | predictions (%) | median labels (%) | ray-cast from the predictions (%)"
            " | ray-cast from the median labels (the default, %) | default ray casting minus median (points) |"
        ),
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for domain, seed, split, predictions in prediction_sets(work, rooms, views):
        occluded = np.concatenate(
            [occluded_columns(read_room_labels(r), r.poses, r.cam_h).ravel() for r in split.values()]
        )
        iou = {
            "predictions": 100 * score_predictions(split, predictions).iou_2d,
            "median": labels_iou(split, predictions, "median"),
            "cast": labels_iou(split, predictions, "ray_casting", FROM_PREDICTIONS),
            "cast_median": labels_iou(split, predictions, "ray_casting"),
        }
        lines.append(
            f"| {domain} | {seed} | {occluded.mean():.1%} | {iou['predictions']:.1f} | {iou['median']:.1f} |"
            f" {iou['cast']:.1f} | {iou['cast_median']:.1f} | {iou['cast_median'] - iou['median']:+.1f} |"
        )
        print(lines[-1], file=sys.stderr, flush=True)
    return section(
        "quality",
        f"The shipped model's predictions on {rooms} rooms x {views} views (256 x 512) per set and seed (rooms of seeds"
        f" {', '.join(map(str, SEEDS))}); GT 2D IoU over the frames. Ray casting with the defaults of `mlc.ray_casting`"
        " (15 cycles, the published thresholds in camera heights, the closest surface of at least 3 points).",
        lines,
    )


CYCLES = (0, 1, 3, 15)


def cycles(work: Path, rooms: int, views: int) -> str:
    room = render_room_views(
        L_SHAPE, 16, 1024, np.random.default_rng(0)
    )  # the analytic L room of tests/test_ray_casting.py
    truth = room.phi_coords
    dragged = np.abs(multiview_pseudo_labels(truth, room.poses, room.cam_h, "median").phi - truth)[:, FLOOR] > 0.01
    exact = {}
    for count in CYCLES:
        error = np.abs(
            multiview_pseudo_labels(
                truth, room.poses, room.cam_h, "ray_casting", ray_casting=RayCastingConfig(cycles=count)
            ).phi
            - truth
        )
        exact[count] = (np.mean(error < 2e-3), np.mean(error[:, FLOOR][dragged] < 2e-3))
    gains: dict[int, list[float]] = {count: [] for count in CYCLES}
    for domain, seed, split, predictions in prediction_sets(work, rooms, views):
        median = labels_iou(split, predictions, "median")
        for count in CYCLES:
            gains[count].append(labels_iou(split, predictions, "ray_casting", RayCastingConfig(cycles=count)) - median)
        print(domain, seed, {count: round(g[-1], 2) for count, g in gains.items()}, file=sys.stderr, flush=True)
    sets = [f"{domain} {seed}" for domain in ("target", "nonconvex") for seed in SEEDS]
    lines = [
        (
            "| cycles | L room, exact input: columns within 2e-3 rad | ... where the median is dragged | ray casting"
            f" minus median on the predictions (points): {', '.join(sets)} | mean |"
        ),
        "|---:|---:|---:|---|---:|",
        *(
            f"| {count} | {exact[count][0]:.1%} | {exact[count][1]:.1%} |"
            f" {', '.join(f'{g:+.1f}' for g in gains[count])} | {np.mean(gains[count]):+.2f} |"
            for count in CYCLES
        ),
    ]
    return section(
        "cycles",
        "Ray casting from the median labels (the default start) with 0-15 cycles. Left: the analytic L-shaped room of"
        f" the tests (16 views at W = 1024, exact boundaries; {dragged.mean():.1%} of its floor columns have the median"
        f" dragged by more than 0.01 rad). Right: the shipped model's predictions on the {rooms} x {views} rooms of"
        " part `quality`, 2D IoU of the ray-cast labels minus the median's.",
        lines,
    )


DEPTH_CONDITIONS = ("exact, scattered", "doorways", "walk", "real-capture (all)")
PROJECTION = RayCastingConfig(member_depth="projection")
DEPTH_LABELS = {  # what is compared: an aggregate and its ray-casting settings
    "median": ("median", RayCastingConfig()),
    "projection": ("ray_casting", PROJECTION),
    "crossing": ("ray_casting", RayCastingConfig()),
}


def member_depth(work: Path) -> str:
    model = load_horizonnet(SHIPPED_CHECKPOINT)
    seeds = benchmark_seeds("dev", 3)
    scores: dict[str, dict[str, list[list[float]]]] = {c: {} for c in DEPTH_CONDITIONS}
    for seed in seeds:
        for condition in DEPTH_CONDITIONS:
            scenes, predictions = condition_rooms(work, condition, seed, model)
            for what, (aggregate, config) in DEPTH_LABELS.items():
                per_room = score_pseudo_labels(scenes, predictions, aggregate, config).per_room
                scores[condition].setdefault(what, []).append([m["iou_2d"] for m in per_room.values()])
            print(f"seed {seed}: {condition}", file=sys.stderr, flush=True)

    def difference(a: list[list[float]], b: list[list[float]]) -> str:
        d = paired_interval(a, b)
        return f"{points(d.mean)} [{points(d.low)}, {points(d.high)}]"

    lines = [
        "| condition | median (%) | projection: 2D IoU (%), minus median | crossing (the default): 2D IoU (%), minus"
        " median | crossing minus projection |",
        "|---|---:|---|---|---|",
    ]
    for condition, s in scores.items():
        mean = {what: 100 * mean_interval(rooms).mean for what, rooms in s.items()}
        lines.append(
            f"| {condition} | {mean['median']:.1f}"
            f" | {mean['projection']:.1f}, {difference(s['projection'], s['median'])}"
            f" | {mean['crossing']:.1f}, {difference(s['crossing'], s['median'])}"
            f" | {difference(s['crossing'], s['projection'])} |"
        )
    crossing, median = sparse_l_rooms_exactness()
    projection, _ = sparse_l_rooms_exactness(PROJECTION)
    return section(
        "member_depth",
        "Ray casting (the defaults of `mlc.ray_casting`, 15 cycles) with each member's depth where its own wall"
        " crosses the ray (the default) or its projection on the ray (the published depth). The shipped model's"
        f" predictions on the target rooms of dev seeds {', '.join(map(str, seeds))} ({ROOMS} rooms x {VIEWS} views,"
        f" {HEIGHT}x{2 * HEIGHT}) of `benchmarks.capture_conditions`, exact and under its costliest conditions; GT 2D"
        " IoU per room, paired room by room, 95% bootstrap intervals over seeds, then rooms. Exact input in"
        f" {EXACT_ROOMS} L rooms of 10 views at W = 512: {crossing:.1%} of the columns within 2e-3 rad with the"
        f" crossing, {projection:.1%} with the projection, {median:.1%} for the median.",
        lines,
    )


TITLES = {
    "speed": "speed",
    "quality": "quality on the model's predictions",
    "cycles": "consensus cycles",
    "member_depth": "member depth",
}


def section(part: str, description: str, lines: list[str]) -> str:
    """The experiments section of one part: title, what was measured and the command, the table."""
    command = f"Command: `.venv/bin/python -m benchmarks.ray_casting --part {part} --write`."
    return "\n".join([f"## Ray-cast pseudo-labels: {TITLES[part]}", "", f"{description} {command}", "", *lines])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=tuple(TITLES), default="speed")
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--work", type=Path, default=Path(".mlc/ray_casting"))
    parser.add_argument("--rooms", type=int, default=10)
    parser.add_argument("--views", type=int, default=6)
    args = parser.parse_args()
    if args.part == "speed":
        body = speed(args.repeats)
    elif args.part == "member_depth":
        body = member_depth(args.work)
    else:
        body = {"quality": quality, "cycles": cycles}[args.part](args.work, args.rooms, args.views)
    print(body)
    if args.write:
        write_section(f"ray_casting_{args.part}", body, page="models")


if __name__ == "__main__":
    main()
