"""Speed and memory of ``multiview_pseudo_labels`` against the official algorithm's cost structure.

The baseline follows the official 360-MLC pseudo-labelling per reference frame: re-project
every frame's boundaries into it, build a 512 x 1024 vote image with ``np.unique`` over the
pixel pairs, take the per-column mode of each half (ceiling, floor), blur each half with a
30 x 10 Gaussian (sigma 5) and read the spread off the blurred histogram. It reuses our
lifting (computed once), so only the per-frame voting is compared.

    .venv/bin/python -m benchmarks.pseudo_labels            # print the table
    .venv/bin/python -m benchmarks.pseudo_labels --write    # and write its section in docs/experiments
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from benchmarks.common import median_seconds, peak_memory_added, resident_mib, run_again, write_section
from mlc.geometry import boundaries_to_world, invert_pose
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.synth.layout import RoomViews, render_room_views

FOOTPRINT = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0]])
VOTE_IMAGE_SHAPE = (512, 1024)
BLUR_ROWS, BLUR_COLS, BLUR_SIGMA = 30, 10, 5


def noisy_room(n_frames: int, width: int, seed: int = 0) -> RoomViews:
    """A room whose boundaries carry the errors of a model (2e-2 rad noise)."""
    rng = np.random.default_rng(seed)
    views = render_room_views(FOOTPRINT, n_frames, width, rng)
    noisy = views.phi_coords + rng.normal(0.0, 0.02, views.phi_coords.shape).astype(np.float32)
    return RoomViews(phi_coords=noisy, poses=views.poses, cam_h=views.cam_h)


def official_cost_structure(views: RoomViews) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per reference frame: vote image by ``np.unique``, per-column mode, blurred spread."""
    height, width = VOTE_IMAGE_SHAPE
    world = boundaries_to_world(views.phi_coords, views.poses, views.cam_h).reshape(-1, 3)
    world = world[np.isfinite(world).all(axis=1)]
    kernel_rows = cv2.getGaussianKernel(BLUR_ROWS, BLUR_SIGMA)
    kernel_cols = cv2.getGaussianKernel(BLUR_COLS, BLUR_SIGMA)
    results = []
    for pose in views.poses:
        world_to_cam = invert_pose(pose)
        cam = world @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        theta = np.arctan2(cam[:, 0], cam[:, 2])
        phi = np.arctan2(cam[:, 1], np.sqrt(cam[:, 0] ** 2 + cam[:, 2] ** 2))
        u = np.clip(np.floor((theta / (2 * np.pi) + 0.5) * width), 0, width - 1).astype(int)
        v = np.clip(np.floor((phi / np.pi + 0.5) * height), 0, height - 1).astype(int)
        pixels, counts = np.unique(np.stack([u, v]), axis=1, return_counts=True)
        votes = np.zeros(VOTE_IMAGE_SHAPE)
        votes[pixels[1], pixels[0]] = counts
        rows = np.arange(height // 2)[:, None] + 0.5
        for half, offset in ((votes[: height // 2], 0), (votes[height // 2 :], height // 2)):
            peak = half.argmax(axis=0)
            blurred = cv2.sepFilter2D(half, -1, kernel_cols, kernel_rows)
            spread = np.sqrt((blurred * (rows - peak) ** 2).sum(axis=0) / blurred.sum(axis=0)) / half.shape[0]
            results.append((peak + offset, spread))
    return results


def memory_probe(n_frames: int, width: int) -> dict:
    """Peak resident memory added by one call at ``n_frames`` (run in a fresh process)."""
    small = noisy_room(4, width)
    multiview_pseudo_labels(small.phi_coords, small.poses, small.cam_h)  # compile before measuring
    views = noisy_room(n_frames, width)
    start = time.perf_counter()
    _, added = peak_memory_added(lambda: multiview_pseudo_labels(views.phi_coords, views.poses, views.cam_h))
    return {
        "frames": n_frames,
        "seconds": time.perf_counter() - start,
        "peak_added_mib": added,
        "peak_rss_mib": resident_mib(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, nargs="+", default=[10, 40, 100])
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--memory-frames", type=int, default=400)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--write", action="store_true", help="write the section in docs/experiments")
    parser.add_argument("--memory-probe", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_probe:
        print(json.dumps(memory_probe(args.memory_probe, args.width)))
        return

    warm = noisy_room(4, args.width)
    multiview_pseudo_labels(warm.phi_coords, warm.poses, warm.cam_h)  # numba compiles (or loads its cache) once
    rows = [
        "| frames N | votes per room | ours (median) | official cost structure (median) | speed-up |",
        "|---:|---:|---:|---:|---:|",
    ]
    for n in args.frames:
        views = noisy_room(n, args.width)
        ours = median_seconds(lambda: multiview_pseudo_labels(views.phi_coords, views.poses, views.cam_h), args.repeats)
        baseline = median_seconds(
            lambda: official_cost_structure(views), max(1, args.repeats // 2 if n > 40 else 3), warmup=0
        )
        rows.append(
            f"| {n} | {2 * n * n * args.width:,} | {ours * 1e3:.1f} ms | {baseline * 1e3:.0f} ms |"
            f" {baseline / ours:.0f}x |"
        )
        print(rows[-1], flush=True)

    probe = run_again(
        __spec__.name,
        "--memory-probe",
        str(args.memory_frames),
        "--width",
        str(args.width),
        capture_output=True,
        text=True,
    )
    memory = json.loads(probe.stdout)
    memory_line = (
        f"Room of {memory['frames']} frames at W = {args.width}: {memory['seconds']:.2f} s, peak resident memory"
        f" {memory['peak_rss_mib']:.0f} MiB for the whole process, of which {memory['peak_added_mib']:.0f} MiB added by"
        " the call."
    )
    print(memory_line)
    if args.write:
        command = "`.venv/bin/python -m benchmarks.pseudo_labels --write` (or `make bench`)"
        body = "\n".join(
            [
                f"W = {args.width}, boundaries of a model (2e-2 rad noise) in an 8 x 6 m room; medians of"
                f" {args.repeats}"
                " runs after a warm-up (ours) and of 1-3 runs (baseline), both in the same process. Command: "
                + command
                + ".",
                "",
                *rows,
                "",
                memory_line,
            ]
        )
        write_section("pseudo_labels", "## Multi-view pseudo-labels\n\n" + body, page="models")


if __name__ == "__main__":
    main()
