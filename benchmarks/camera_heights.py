"""Camera heights by multi-view consistency: how close the heights the layouts use come to the truth when the written
ones are 5% off, and what that does to the footprints.

Per domain and seed, 8 rooms of 6 views at 256x512 written with ``--cam-h-error 0.05`` and the same rooms with exact
heights (the images are the same); the shipped model lays out both (``mlc.predict.predict_split``): the exact rooms,
the written heights as they are (the default), and re-estimated (``refine_heights``). Per frame the height error of the
written and of the used height; per room the footprint's IoU with the true room (``mlc.plan_metrics``). Per-frame
rows: ``benchmarks/results/camera_heights_frames.csv`` (``_dev`` for the dev seeds); the weight of the pull toward
the written heights (``mlc.camera_heights.WRITTEN_PULL``) was chosen on the dev seeds.

    .venv/bin/python -m benchmarks.camera_heights --write     # test seeds 10-12, about 4 minutes on 2 cores
    .venv/bin/python -m benchmarks.camera_heights --dev --write
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.common import seed_arguments, write_rows, write_section
from benchmarks.floor_plan import true_rooms
from benchmarks.protocol import seed_interval
from mlc.footprints import LAYOUT_AGGREGATE
from mlc.layouts import read_layouts
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.plan_metrics import footprint_iou
from mlc.predict import predict_split
from mlc.scenes import load_split
from mlc.synth.generate import SynthConfig, generate_dataset

ROOMS, VIEWS, HEIGHT, CAM_H_ERROR = 8, 6, 256, 0.05
RESULTS = Path(__file__).resolve().parent / "results"
PLANS = ("exact heights", "written heights", "re-estimated")


def seed_rows(root: Path, domain: str, seed: int, model) -> list[dict]:
    """Per frame of one domain and seed: its true, written and used heights, and its room's footprint IoU per plan."""
    exact_config = SynthConfig(domain=domain, rooms=ROOMS, views=VIEWS, height=HEIGHT, seed=seed)
    exact, written = root / f"{domain}{seed}_exact", root / f"{domain}{seed}_written"
    generate_dataset(exact, exact_config)
    generate_dataset(written, replace(exact_config, cam_h_error=CAM_H_ERROR))
    truth = true_rooms(exact_config)
    runs = {
        "exact heights": (load_split(exact, "training"), False),
        "written heights": (load_split(written, "training"), False),
        "re-estimated": (load_split(written, "training"), True),
    }
    laid_out = {}
    for plan, (scenes, refine) in runs.items():
        out = root / f"{domain}{seed}_{plan.replace(' ', '_')}"
        predict_split(scenes, model, SHIPPED_CHECKPOINT, "shipped", LAYOUT_AGGREGATE, out, refine_heights=refine)
        laid_out[plan] = {name: read_layouts(out, name) for name in scenes.rooms}
    rows = []
    exact_rooms = runs["exact heights"][0].rooms
    for name, room in runs["written heights"][0].rooms.items():
        ious = {
            plan: footprint_iou(rooms[name].footprint.polygon, truth[name][0]) if rooms[name].footprint else 0.0
            for plan, rooms in laid_out.items()
        }
        used = laid_out["re-estimated"][name].frames
        for frame, true_frame in zip(room.frames, exact_rooms[name].frames):
            rows.append(
                {
                    "domain": domain,
                    "seed": seed,
                    "room": name,
                    "frame": frame.name,
                    "true_cam_h": true_frame.cam_h,
                    "written_cam_h": frame.cam_h,
                    "used_cam_h": used[frame.name].cam_h,
                    **{f"iou_{plan.replace(' ', '_').replace('-', '_')}": iou for plan, iou in ious.items()},
                }
            )
    return rows


def interval(values: list[float]) -> str:
    """Mean over seeds with its 95% t interval (the seed is the unit)."""
    over_seeds = seed_interval(values)
    return f"{over_seeds.mean:+.1f} [{over_seeds.low:+.1f}, {over_seeds.high:+.1f}]"


def summary_lines(rows: list[dict]) -> list[str]:
    lines = [
        "| domain | frames | height error, median frame: written / used | 90th percentile: written / used |"
        " footprint IoU, median room: exact / written / re-estimated | re-estimated - written, points (seeds' mean,"
        " 95% interval) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for domain in sorted({r["domain"] for r in rows}):
        chosen = [r for r in rows if r["domain"] == domain]
        written = np.array([abs(r["written_cam_h"] / r["true_cam_h"] - 1) for r in chosen])
        used = np.array([abs(r["used_cam_h"] / r["true_cam_h"] - 1) for r in chosen])
        rooms = list({(r["seed"], r["room"]): r for r in chosen}.values())
        medians = [
            np.median([r[f"iou_{key}"] for r in rooms]) for key in ("exact_heights", "written_heights", "re_estimated")
        ]
        gains = [
            100 * np.mean([r["iou_re_estimated"] - r["iou_written_heights"] for r in rooms if r["seed"] == seed])
            for seed in sorted({r["seed"] for r in rooms})
        ]
        lines.append(
            f"| {domain} | {len(chosen)} | {np.median(written):.2%} / {np.median(used):.2%} |"
            f" {np.percentile(written, 90):.2%} / {np.percentile(used, 90):.2%} |"
            f" {medians[0]:.3f} / {medians[1]:.3f} / {medians[2]:.3f} | {interval(gains)} |"
        )
    return lines


def main() -> None:
    args, seeds = seed_arguments(__doc__)
    model = load_horizonnet(SHIPPED_CHECKPOINT)
    with tempfile.TemporaryDirectory() as folder:
        rows = [
            row
            for domain in ("source", "target")
            for seed in seeds
            for row in seed_rows(Path(folder), domain, seed, model)
        ]
    suffix = "_dev" if args.dev else ""
    write_rows(RESULTS / f"camera_heights_frames{suffix}.csv", rows)
    lines = summary_lines(rows)
    print("\n".join(lines))
    if args.write:
        write_section(
            f"camera_heights{suffix}",
            "\n".join(
                [
                    f"## Camera heights{' (dev seeds)' if args.dev else ''}: re-estimated by multi-view consistency",
                    "",
                    f"{ROOMS} rooms of {VIEWS} views at {HEIGHT}x{2 * HEIGHT} per domain and seed"
                    f" ({', '.join(map(str, seeds))}: {'dev' if args.dev else 'test'} seeds) written with"
                    f" `--cam-h-error {CAM_H_ERROR}`, and the same rooms with exact heights, laid out by the shipped"
                    " model (`mlc.predict.predict_split`): with the exact heights, the written ones as they are"
                    " (the default) and re-estimated (`mlc.camera_heights`, `mlc predict --refine-heights`)."
                    f" Per-frame rows: `benchmarks/results/camera_heights_frames{suffix}.csv`. Command:"
                    f" `.venv/bin/python -m benchmarks.camera_heights{' --dev' if args.dev else ''} --write`.",
                    "",
                    *lines,
                ]
            ),
            page="capture",
        )


if __name__ == "__main__":
    main()
