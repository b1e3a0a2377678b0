"""Can a selection score be fooled? Exact layouts against consistent-but-wrong ones (issue 25).

Analytic rooms (boxes, L, U and convex non-Manhattan footprints, random sizes) seen by 8 cameras
at W = 256 with exact boundaries. Each score (``mlc.selection.SELECTION_SCORES``) is computed for
the exact layout and for copies that are wrong but consistent across the views (drawn from another
footprint seen from the same cameras: the convex hull, the room grown or shrunk by 10%, rotated
by 3 degrees, its corners rounded), or wrong in other ways (every frame given frame 0's boundary;
most floor columns at the horizon). A score that cannot be fooled scores the exact layout no
worse than every copy, and rises with a realistic error (smooth per-view errors of growing size).

    .venv/bin/python -m benchmarks.adversarial            # print the table (about a minute)
    .venv/bin/python -m benchmarks.adversarial --write    # and write its section (docs/experiments), the rows
    # issue 25's target, once, on 5 test seeds (after dev chose the default score)
    .venv/bin/python -m benchmarks.adversarial --split test --seeds 5 --write
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path
from typing import Mapping

import numpy as np
import shapely
import shapely.affinity

from benchmarks.common import write_section
from benchmarks.protocol import benchmark_seeds
from mlc.geometry import FLOOR, pose_matrix, yaw_rotation
from mlc.selection import SELECTION_SCORES, RoomScore
from mlc.synth.layout import footprint_boundaries, sample_camera_positions

VIEWS, WIDTH, ROOM_HEIGHT = 8, 256, 2.8
SHAPES = ("box", "L", "U", "convex")
WRONG = ("convex hull", "grown 10%", "shrunk 10%", "rotated 3 deg", "rounded corners", "frame 0 everywhere", "horizon")
ERRORS = (0.0, 0.01, 0.02, 0.04, 0.08)  # radians: amplitude of the smooth per-view errors
TOLERANCE = 1e-3  # relative: "no worse up to discretisation"
RESULTS = Path(__file__).resolve().parent / "results"


def footprint(shape: str, rng: np.random.Generator) -> np.ndarray:
    """A random counter-clockwise footprint of ``shape``, metres."""
    width, depth = rng.uniform(4.0, 8.0), rng.uniform(4.0, 8.0)
    if shape == "box":
        return np.array([[0, 0], [width, 0], [width, depth], [0, depth]])
    if shape == "L":
        cut_w, cut_d = width * rng.uniform(0.35, 0.6), depth * rng.uniform(0.35, 0.6)
        return np.array(
            [
                [0, 0],
                [width, 0],
                [width, depth - cut_d],
                [width - cut_w, depth - cut_d],
                [width - cut_w, depth],
                [0, depth],
            ]
        )
    if shape == "U":
        notch_w, notch_d = width * rng.uniform(0.25, 0.4), depth * rng.uniform(0.3, 0.5)
        left = (width - notch_w) / 2
        return np.array(
            [[0, 0], [width, 0], [width, depth], [left + notch_w, depth], [left + notch_w, depth - notch_d],
             [left, depth - notch_d], [left, depth], [0, depth]]
        )  # fmt: skip
    angles = np.sort(rng.uniform(0, 2 * np.pi, 7))
    hull = shapely.MultiPoint(np.stack([width / 2 * np.cos(angles), depth / 2 * np.sin(angles)], axis=1)).convex_hull
    return ring(shapely.geometry.polygon.orient(hull))


def ring(polygon: shapely.Polygon) -> np.ndarray:
    return np.asarray(polygon.exterior.coords)[:-1]


def wrong_footprints(true: np.ndarray) -> dict[str, np.ndarray]:
    polygon = shapely.Polygon(true)
    centre = polygon.centroid
    return {
        "convex hull": ring(shapely.geometry.polygon.orient(polygon.convex_hull)),
        "grown 10%": ring(shapely.affinity.scale(polygon, 1.1, 1.1, origin=centre)),
        "shrunk 10%": ring(shapely.affinity.scale(polygon, 0.9, 0.9, origin=centre)),
        "rotated 3 deg": ring(shapely.affinity.rotate(polygon, 3, origin=centre)),
        "rounded corners": ring(shapely.geometry.polygon.orient(polygon.buffer(-0.6).buffer(0.6, quad_segs=4))),
    }


def views(outline: np.ndarray, poses: np.ndarray, cam_h: np.ndarray) -> np.ndarray:
    """Exact boundaries ``(N, 2, W)`` of ``outline`` from every camera."""
    return np.stack([footprint_boundaries(outline, pose, h, ROOM_HEIGHT, WIDTH) for pose, h in zip(poses, cam_h)])


def smooth_errors(phi: np.ndarray, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """Each view's boundaries plus a few low-frequency sinusoids of ``amplitude`` radians."""
    theta = np.linspace(0, 2 * np.pi, phi.shape[-1], endpoint=False)
    noisy = phi.astype(np.float64).copy()
    for view in noisy:
        for row in view:
            for frequency in (1, 2, 3):
                row += amplitude / 3 * np.sin(frequency * theta + rng.uniform(0, 2 * np.pi))
    noisy[:, FLOOR] = np.maximum(noisy[:, FLOOR], 1e-3)  # the floor stays below the horizon
    return noisy.astype(np.float32)


def room_rows(shape: str, seed: int, index: int, scores: Mapping[str, RoomScore] = SELECTION_SCORES) -> list[dict]:
    """One room's scores: the exact layout, every wrong copy and every error size, by each of ``scores``."""
    rng = np.random.default_rng([seed, SHAPES.index(shape), index])
    true = footprint(shape, rng)
    inner = ring(shapely.affinity.scale(shapely.Polygon(true), 0.85, 0.85, origin=shapely.Polygon(true).centroid))
    positions = sample_camera_positions(inner, VIEWS, rng)  # inside the shrunk copy too
    cam_h = rng.uniform(1.2, 1.8, VIEWS)
    poses = np.stack(
        [pose_matrix(yaw_rotation(rng.uniform(-np.pi, np.pi)), (x, -h, z)) for (x, z), h in zip(positions, cam_h)]
    )
    exact = views(true, poses, cam_h)
    wrong = wrong_footprints(true)
    if shape in ("box", "convex"):  # its own hull: the same layout, not a wrong one
        del wrong["convex hull"]
    layouts = {"exact": exact} | {name: views(outline, poses, cam_h) for name, outline in wrong.items()}
    layouts["frame 0 everywhere"] = np.repeat(exact[:1], VIEWS, axis=0)
    horizon = exact.copy()
    far = rng.random(WIDTH) < 0.8
    horizon[:, FLOOR, far], horizon[:, 0, far] = 1e-3, -1e-3
    layouts["horizon"] = horizon
    for amplitude in ERRORS[1:]:
        layouts[f"error {amplitude:g}"] = smooth_errors(exact, amplitude, np.random.default_rng([seed, index, 7]))
    rows = []
    for score_name, score in scores.items():
        for layout, phi in layouts.items():
            start = time.perf_counter()
            try:
                value = float(score(phi, poses, cam_h))
            except ValueError:  # a score that refuses a layout (no two votes on a column) cannot pick it
                value = float("inf")
            rows.append(
                {
                    "shape": shape,
                    "seed": seed,
                    "room": index,
                    "score": score_name,
                    "layout": layout,
                    "value": value,
                    "seconds": time.perf_counter() - start,
                }
            )
    return rows


def suite(seeds: tuple[int, ...], rooms_per_shape: int) -> list[dict]:
    return [
        row for seed in seeds for shape in SHAPES for k in range(rooms_per_shape) for row in room_rows(shape, seed, k)
    ]


def no_worse(values: dict[str, float], wrong: str) -> bool:
    """Whether one room's exact layout scores no worse than its copy ``wrong`` (``values``: score by layout)."""
    return values["exact"] <= values[wrong] + TOLERANCE * abs(values[wrong])


def rises(values: dict[str, float]) -> bool:
    """Whether one room's score grows at every step of the smooth per-view errors."""
    chain = [values["exact"], *(values[f"error {a:g}"] for a in ERRORS[1:])]
    return all(later > earlier for earlier, later in zip(chain, chain[1:]))


def summary(rows: list[dict]) -> list[str]:
    """Per score: the share of rooms whose exact layout is no worse than each wrong copy, and whose score rises with
    the error at every step."""
    by_room: dict[tuple, dict[str, float]] = {}
    for row in rows:
        by_room.setdefault((row["score"], row["shape"], row["seed"], row["room"]), {})[row["layout"]] = row["value"]
    lines = [
        "| score | " + " | ".join(WRONG) + " | rises with error | all | ms per room, median |",
        "|---|" + "---:|" * (len(WRONG) + 3),
    ]
    for score in SELECTION_SCORES:
        rooms = [values for (name, *_), values in by_room.items() if name == score]

        shares = [np.mean([no_worse(v, wrong) for v in rooms if wrong in v]) for wrong in WRONG]
        rising = np.mean([rises(v) for v in rooms])
        every = np.mean([all(no_worse(v, w) for w in WRONG if w in v) and rises(v) for v in rooms])
        milliseconds = 1000 * np.median([row["seconds"] for row in rows if row["score"] == score])
        lines.append(
            f"| `{score}` | " + " | ".join(f"{share:.0%}" for share in shares)
            + f" | {rising:.0%} | {every:.0%} | {milliseconds:.1f} |"
        )  # fmt: skip
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rooms", type=int, default=10, help="rooms per shape and seed")
    parser.add_argument("--split", choices=("dev", "test"), default="dev", help="the seeds' split (test: report only)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds of the split")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    seeds = benchmark_seeds(args.split, args.seeds)
    rows = suite(seeds, args.rooms)
    lines = summary(rows)
    print("\n".join(lines))
    if args.write:
        suffix = "" if args.split == "dev" else f"_{args.split}"
        csv_path = RESULTS / f"adversarial_rooms{suffix}.csv"
        RESULTS.mkdir(parents=True, exist_ok=True)
        with csv_path.open("w", newline="") as out:
            writer = csv.DictWriter(out, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        rooms = len(seeds) * len(SHAPES) * args.rooms
        command = "python -m benchmarks.adversarial" + (
            "" if args.split == "dev" else f" --split test --seeds {args.seeds}"
        )
        write_section(
            f"adversarial{suffix}",
            f"{rooms} analytic rooms ({', '.join(SHAPES)}; {args.rooms} per shape and {args.split} seed"
            f" {', '.join(map(str, seeds))}), {VIEWS} views at W = {WIDTH}, exact boundaries. Each column: the share of"
            " rooms whose exact layout scores no worse (within 0.1%) than the copy (the convex hull: of the L and U"
            " rooms), which is consistent across the"
            " views but wrong (the first five: another footprint seen from the same cameras) or wrong otherwise"
            " (frame 0's boundary in every frame; 80% of the columns at the horizon). Rises with error: the score"
            f" grows at every step of smooth per-view errors of {', '.join(f'{a:g}' for a in ERRORS[1:])} rad. All:"
            " both, for every copy. ms per room: the median time of one score of one layout (8 views x 256 columns),"
            f" alone on the machine. Per-room scores: `benchmarks/results/{csv_path.name}`. Command:"
            f" `.venv/bin/{command} --write`.\n\n" + "\n".join(lines),
            page="selection-scores",
        )


if __name__ == "__main__":
    main()
