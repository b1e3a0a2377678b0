"""Floor plans and layouts: how close the rooms' walls, corners and heights come to the true rooms, and how fast
layouts come out.

Part ``quality``: labelled synthetic rooms of the source and the target domain, and of the target
domain under ``--preset real-capture`` (a walk, doorways, camera-height errors, drift and tilt), 3
test seeds each (10-12; the layout aggregate and the wall fit's tolerances were chosen on seeds 0-2,
``--dev``), each room on the origin, so that its footprint is the generator's (under drift, the
written poses move the fused room away from it, as a real capture's would). The flow ``adapt`` runs on each set's
rooms as a user runs it (the default recipe, labels only scored), and its ``layouts`` stage lays
them out with the registered winner, the champion; ``mlc.predict.predict_split`` lays them out with
the shipped pre-trained model. Per room and plan (the walls as written, and the raster evidence they
are fitted to, as plans were before): vertex count over true corners, corner precision, recall and
F1 within 10 and 15 cm, angle F1 within 5°, footprint IoU and height error (``mlc.plan_metrics``),
beside the mean per-frame 2D IoU of the same model's frames. Per-room rows go to
``benchmarks/results/floor_plan_rooms.csv`` (``_dev.csv`` for the dev seeds).

Part ``speed``: ``mlc predict``'s work (validation, decoding, the model, walls, fusion, tables, plan and
3D model) in frames per second on 16 rooms of 6 views at 256x512 with the shipped model (median of 3
runs, after one untimed run), beside decoding and the model alone in the same run; and the served
model's latency for one 256x512 panorama over HTTP on loopback (``mlflow models serve``, p50 and p95
of 40 requests after 3 untimed ones).

    .venv/bin/python -m benchmarks.floor_plan --write               # both parts, about 25 minutes on 2 cores
    .venv/bin/python -m benchmarks.floor_plan --part speed --write
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import shapely

from benchmarks.common import machine, write_section
from benchmarks.protocol import benchmark_seeds, seed_interval
from flows.servers import model_server
from mlc.footprints import LAYOUT_AGGREGATE, fused_region, simplified_ring, voting_boundaries
from mlc.inference import predict_boundaries
from mlc.layouts import read_layouts
from mlc.metrics import layout_metrics
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.plan_metrics import angle_matches, corner_matches, counter_clockwise, footprint_iou
from mlc.predict import PREDICT_BATCH, predict_split
from mlc.scenes import load_split
from mlc.scenes.files import read_label
from mlc.synth.generate import SynthConfig, generate_dataset, room_name, room_stream, room_with_cameras, with_preset

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
ROOMS, VIEWS, HEIGHT, EPOCHS = 8, 6, 256, 4
# The layout aggregate and the wall fit's tolerances were chosen on the dev seeds; the tables report the test seeds.
DEV_SEEDS, TEST_SEEDS = benchmark_seeds("dev", 3), benchmark_seeds("test", 3)
RESULTS = Path(__file__).resolve().parent / "results"
# True corners: the generator's footprint simplified to this (metres); corners match within these (metres), angles
# within 5 degrees at corners matched within the larger.
TRUE_CORNER_TOLERANCE = 0.02
CORNER_THRESHOLDS = (0.10, 0.15)
ANGLE_CORNER_THRESHOLD = 0.15


def true_rooms(config: SynthConfig) -> dict[str, tuple[np.ndarray, float]]:
    """Each generated room's true corners (its footprint (x, z) simplified to 2 cm, counter-clockwise) and height,
    drawn again from the generator's stream of that room."""
    rooms = {}
    for k in range(config.rooms):
        stream = room_stream(config.domain, config.seed, k)
        spec = room_with_cameras(config.domain, config.views, stream, config.placement, config.clutter)[0]
        corners = np.asarray(shapely.Polygon(spec.footprint_xz).simplify(TRUE_CORNER_TOLERANCE).exterior.coords)
        rooms[room_name(config, k)] = (counter_clockwise(corners), spec.room_height)
    return rooms


def plan_scores(ring: np.ndarray, corners: np.ndarray) -> dict:
    """One room's polygon ``ring`` against its true ``corners``: MonteFloor's scores in metres."""
    scores = {"vertex_ratio": len(ring) / len(corners), "footprint_iou_2d": footprint_iou(ring, corners)}
    for threshold in CORNER_THRESHOLDS:
        matches = corner_matches(ring, corners, threshold)
        centimetres = round(100 * threshold)
        scores |= {
            f"corner_precision_{centimetres}cm": matches.precision,
            f"corner_recall_{centimetres}cm": matches.recall,
            f"corner_f1_{centimetres}cm": matches.f1,
        }
    scores["angle_f1"] = angle_matches(ring, corners, ANGLE_CORNER_THRESHOLD).f1
    return scores


def raster_outline(laid_out, room) -> np.ndarray:
    """The room's outline as the layouts stage wrote it before walls: its fused raster region, simplified."""
    voting = voting_boundaries(laid_out.phi_coords, room.poses, room.cam_h, LAYOUT_AGGREGATE)
    return simplified_ring(fused_region(voting, room.poses, room.cam_h), float(np.median(room.cam_h)))


def room_rows(
    out: Path, scenes, truth: dict[str, tuple[np.ndarray, float]], model: str, domain: str, seed: int
) -> list[dict]:
    """Per room of a ``layouts`` table and plan (``walls``: the stored polygon; ``raster``: the simplified raster
    region it is fitted to): the plan's scores, its height error, and the mean of the frames' 2D IoU."""
    rows = []
    for name, room in scenes.rooms.items():
        laid_out = read_layouts(out, name)
        per_frame = [
            layout_metrics(phi, read_label(frame.label_path, frame.width), frame.cam_h)["iou_2d"]
            for phi, frame in zip(laid_out.phi_coords, room.frames)
        ]
        corners, height = truth[name]
        footprint = laid_out.footprint
        plans = {"walls": np.zeros((0, 2)), "raster": np.zeros((0, 2))}
        if footprint is not None:
            plans = {"walls": footprint.polygon, "raster": raster_outline(laid_out, room)}
        for plan, ring in plans.items():
            rows.append(
                {
                    "domain": domain,
                    "seed": seed,
                    "model": model,
                    "plan": plan,
                    "room": name,
                    "frames": len(room.frames),
                    "true_corners": len(corners),
                    "corners": len(ring),
                    **plan_scores(ring, corners),
                    "height_error_m": (footprint.height - height) if footprint is not None else float("nan"),
                    "mean_frame_iou_2d": float(np.mean(per_frame)),
                }
            )
    return rows


# The sets of rooms scored: a name, the domain and the capture conditions (mlc synth --preset).
ROOM_SETS = {"source": ("source", None), "target": ("target", None), "target real-capture": ("target", "real-capture")}


def quality(root: Path, seeds: tuple[int, ...]) -> list[dict]:
    from prefect.testing.utilities import prefect_test_harness

    from flows.adapt import run_adapt

    rows = []
    with prefect_test_harness(server_startup_timeout=120):
        for name, (domain, preset) in ROOM_SETS.items():
            for seed in seeds:
                conditions = with_preset({}, preset)
                config = SynthConfig(domain=domain, rooms=ROOMS, views=VIEWS, height=HEIGHT, seed=seed, **conditions)
                folder = root / f"{name.replace(' ', '_')}{seed}"
                data, work = folder / "data", folder / "work"
                generate_dataset(data, config)
                scenes, truth = load_split(data, "training"), true_rooms(config)
                model = load_horizonnet(SHIPPED_CHECKPOINT)
                predict_split(scenes, model, SHIPPED_CHECKPOINT, "shipped", LAYOUT_AGGREGATE, folder / "shipped")
                rows += room_rows(folder / "shipped", scenes, truth, "shipped", name, seed)
                start = time.perf_counter()
                summary = run_adapt(data_dir=str(data), workdir=str(work), epochs=EPOCHS)
                print(
                    f"{name} seed {seed}: adapted in {time.perf_counter() - start:.0f} s, epoch"
                    f" {summary['selected_epoch']}",
                    file=sys.stderr,
                )
                rows += room_rows(Path(summary["tables"]), scenes, truth, "champion", name, seed)
    return rows


def predict_speed(root: Path, repeats: int = 3) -> dict:
    """Frames per second of ``predict_split`` (what ``mlc predict`` does after loading the model) on 16 rooms x 6 views
    at 256x512."""
    data = root / "speed"
    generate_dataset(data, SynthConfig(domain="target", rooms=16, views=VIEWS, height=HEIGHT, seed=7, building=True))
    model = load_horizonnet(SHIPPED_CHECKPOINT)
    seconds, baseline = [], []
    for repeat in range(repeats + 1):  # the first, untimed: numba compiles or loads its cache
        start = time.perf_counter()
        scenes = load_split(data, "training")  # validation decodes every image, as mlc predict's does
        predict_split(scenes, model, SHIPPED_CHECKPOINT, "shipped", LAYOUT_AGGREGATE, root / f"out{repeat}")
        middle = time.perf_counter()
        predict_boundaries(
            model, [frame for room in scenes.rooms.values() for frame in room.frames], batch_size=PREDICT_BATCH
        )  # the baseline: decoding and the model alone
        if repeat:
            seconds.append(middle - start)
            baseline.append(time.perf_counter() - middle)
    frames = sum(len(room.frames) for room in scenes.rooms.values())
    return {
        "frames": frames,
        "seconds": seconds,
        "frames_per_second": frames / statistics.median(seconds),
        "model_frames_per_second": frames / statistics.median(baseline),
    }


def served_latency(root: Path, requests: int = 40) -> dict:
    """p50 and p95 seconds of one 256x512 panorama posted to ``mlflow models serve`` of the shipped model registered as
    a version."""
    import cv2

    from flows import tracking

    uri = tracking.tracking_uri(root)
    run_id = tracking.client(uri).create_run(tracking.experiment_id(uri, root)).info.run_id
    tracking.register_winner(uri, run_id, SHIPPED_CHECKPOINT, {}, "vote_spread", 0.0, None)
    photo = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "real" / "pano_bathroom.png"
    pixels = cv2.cvtColor(
        cv2.resize(cv2.imread(str(photo)), (512, 256), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB
    )
    body = json.dumps({"inputs": [pixels.tolist()], "params": {"cam_h": 1.6}}).encode()
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    with model_server("models:/room-layout@champion", env, root / "serve.log") as url:
        times = []
        for index in range(requests + 3):
            start = time.perf_counter()
            request = urllib.request.Request(
                f"{url}/invocations", data=body, headers={"Content-Type": "application/json"}
            )
            json.loads(urllib.request.urlopen(request, timeout=120).read())
            if index >= 3:
                times.append(time.perf_counter() - start)
    return {
        "requests": requests,
        "request_mb": len(body) / 2**20,
        "p50": float(np.percentile(times, 50)),
        "p95": float(np.percentile(times, 95)),
    }


def seed_text(values_by_seed: list[float]) -> str:
    """The mean over seeds with its 95% t interval (the seed is the unit)."""
    interval = seed_interval(values_by_seed)
    if len(values_by_seed) < 2:
        return f"{interval.mean:.2f}"
    return f"{interval.mean:.2f} ({interval.low:.2f} to {interval.high:.2f})"


def summary_rows(rows: list[dict]) -> list[str]:
    """Per domain, model and plan: the median room's vertex ratio, footprint IoU and height error; corner and angle
    scores as MonteFloor's evaluator gives them (the mean over rooms), corner F1 within 15 cm also per seed with its
    95% interval over seeds; room F1 (IoU > 0.5: each room has one prediction or none, so precision and recall are
    the share of rooms matched)."""
    lines = [
        (
            "| domain | model | plan | rooms | vertices / true corners | corner P / R / F1, 10 cm | corner F1, 15 cm"
            " (95% interval over seeds) | angle F1, 5° | room F1 | footprint IoU | height error, m | abs height error,"
            " m |"
        ),
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for domain in ROOM_SETS:
        for model in ("shipped", "champion"):
            for plan in ("walls", "raster"):
                chosen = [r for r in rows if (r["domain"], r["model"], r["plan"]) == (domain, model, plan)]
                if not chosen:
                    continue
                errors = np.array([r["height_error_m"] for r in chosen])
                per_seed = [
                    float(np.mean([r["corner_f1_15cm"] for r in chosen if r["seed"] == seed]))
                    for seed in sorted({r["seed"] for r in chosen})
                ]
                lines.append(
                    f"| {domain} | {model} | {plan} | {len(chosen)} | {median_of(chosen, 'vertex_ratio'):.2f}x |"
                    f" {mean_of(chosen, 'corner_precision_10cm'):.2f} / {mean_of(chosen, 'corner_recall_10cm'):.2f} /"
                    f" {mean_of(chosen, 'corner_f1_10cm'):.2f} | {seed_text(per_seed)} |"
                    f" {mean_of(chosen, 'angle_f1'):.2f} | {room_f1(chosen):.2f} |"
                    f" {median_of(chosen, 'footprint_iou_2d'):.3f} | {np.nanmedian(errors):+.3f} |"
                    f" {np.nanmedian(np.abs(errors)):.3f} |"
                )
    return lines


def room_f1(rows: list[dict]) -> float:
    return float(np.mean([r["footprint_iou_2d"] > 0.5 for r in rows]))


def median_of(rows: list[dict], key: str) -> float:
    return float(np.nanmedian([r[key] for r in rows]))


def mean_of(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


# The targets (test seeds): per set (domain, model) and measure, the bound and whether higher is better.
TARGETS = {
    ("source", "shipped"): [
        ("vertices / true corners, median room", "vertex_ratio", median_of, 1.2, False),
        ("corner F1 within 15 cm", "corner_f1_15cm", mean_of, 0.90, True),
        ("angle F1 within 5°", "angle_f1", mean_of, 0.85, True),
        ("footprint IoU, median room", "footprint_iou_2d", median_of, 0.97, True),
        ("abs height error, median room (m)", "abs_height_error_m", median_of, 0.03, False),
    ],
    ("target", "champion"): [
        ("corner F1 within 15 cm", "corner_f1_15cm", mean_of, 0.70, True),
        ("angle F1 within 5°", "angle_f1", mean_of, 0.60, True),
        ("footprint IoU, median room", "footprint_iou_2d", median_of, 0.85, True),
        ("abs height error, median room (m)", "abs_height_error_m", median_of, 0.10, False),
    ],
}


def target_lines(rows: list[dict]) -> list[str]:
    """Each target of the issue, measured on the walls, met or missed."""
    lines = ["| rooms | measure | measured | target | |", "|---|---|---:|---:|---|"]
    walls = [{**r, "abs_height_error_m": abs(r["height_error_m"])} for r in rows if r["plan"] == "walls"]
    for (domain, model), targets in TARGETS.items():
        chosen = [r for r in walls if (r["domain"], r["model"]) == (domain, model)]
        if not chosen:
            continue
        for label, key, statistic, bound, higher in targets:
            value = statistic(chosen, key)
            met = value >= bound if higher else value <= bound
            sign = "≥" if higher else "≤"
            lines.append(
                f"| {domain}, {model} | {label} | {value:.3f} | {sign} {bound} | {'met' if met else 'MISSED'} |"
            )
    shipped = [r for r in walls if (r["domain"], r["model"]) == ("target", "shipped")]
    champion = [r for r in walls if (r["domain"], r["model"]) == ("target", "champion")]
    if shipped and champion:
        before, after = median_of(shipped, "abs_height_error_m"), median_of(champion, "abs_height_error_m")
        lines.append(
            f"| target, champion | abs height error no worse than the shipped model's ({before:.3f} m) | {after:.3f} |"
            f" ≤ {before:.3f} | {'met' if after <= before else 'MISSED'} |"
        )
    return lines


def quality_section(dev: bool, lines: list[str], targets: list[str]) -> str:
    seeds = DEV_SEEDS if dev else TEST_SEEDS
    what = (
        "the dev seeds, on which the wall fit's tolerances (`mlc.walls.WallFit`), the frames' votes"
        " (`mlc.footprints.voting_boundaries`) and the ceiling edges' smoothing and prominence (`mlc.ceiling_edges`)"
        " were chosen"
        if dev
        else f"test seeds; the layout aggregate ({LAYOUT_AGGREGATE}), the frames' votes, the wall fit's tolerances and"
        f" the ceiling edges' smoothing and prominence were chosen on the dev seeds {', '.join(map(str, DEV_SEEDS))}"
    )
    return "\n".join(
        [
            f"## Floor plans{' (dev seeds)' if dev else ''}: walls, corners and heights against the true rooms",
            "",
            f"{ROOMS} labelled rooms of {VIEWS} views at {HEIGHT}x{2 * HEIGHT} per domain and seed"
            f" ({', '.join(map(str, seeds))}: {what}). `shipped`: the pre-trained model, laid out by"
            " `mlc.predict.predict_split`; `champion`: the registered winner of the flow `adapt` on the same rooms"
            f" (default recipe, {EPOCHS} epochs), laid out by its `layouts` stage. Plans: `walls`, the room's polygon"
            " as written (straight walls fitted to the fused evidence, `mlc.walls.fit_walls`); `raster`, the fused"
            " raster region the walls are fitted to, simplified to 3% of the camera height (the plan before walls)."
            " True corners: the generator's footprint simplified to 2 cm; scores as MonteFloor's evaluator in metres"
            " (`mlc.plan_metrics`: one-to-one corner matches within 10 or 15 cm, angles within 5° at corners matched"
            " within 15 cm, means over rooms); heights: the room's height (from the images' ceiling edges along the"
            " walls, `mlc.ceiling_edges`) against the generator's (both plans carry the same). Per-room rows:"
            " `benchmarks/results/floor_plan_rooms"
            f"{'_dev' if dev else ''}.csv`. Command: `.venv/bin/python -m benchmarks.floor_plan --part quality"
            f"{' --dev' if dev else ''} --write`.",
            "",
            *lines,
            "",
            "The issue's targets, on the walls:",
            "",
            *targets,
        ]
    )


def speed_section(speed: dict) -> str:
    p, s = speed["predict"], speed["served"]
    return "\n".join(
        [
            "## Layouts: `mlc predict` throughput and the served model's latency",
            "",
            (f"Run alone on {machine()}. Command: `.venv/bin/python -m benchmarks.floor_plan --part speed --write`."),
            "",
            "| what | measured | target |",
            "|---|---:|---:|",
            (
                f"| `mlc predict`'s work, shipped model, 256x512, {p['frames']} frames in 16 rooms"
                f" (decode,"
                f" model, walls, fusion, tables, plan, 3D model), median of {len(p['seconds'])} |"
                f" {p['frames_per_second']:.1f} frames/s | 30"
                f" ({'met' if p['frames_per_second'] >= 30 else 'MISSED'}) |"
            ),
            (
                "| baseline in the same run: decoding and the model alone on the same frames, batches"
                " of"
                f" {PREDICT_BATCH} | {p['model_frames_per_second']:.1f} frames/s | |"
            ),
            (
                f"| served model, one 256x512 panorama over HTTP on loopback ({s['request_mb']:.1f} MB"
                f" of"
                f" JSON), p50 / p95 of {s['requests']} | {1000 * s['p50']:.0f} / {1000 * s['p95']:.0f}"
                " ms | |"
            ),
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=("quality", "speed", "all"), default="all")
    parser.add_argument(
        "--dev",
        action="store_true",
        help=(
            "the dev seeds (0-2), on which the layout aggregate was chosen; the default reports the test seeds (10-12)"
        ),
    )
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        if args.part in ("quality", "all"):
            rows = quality(root / "quality", DEV_SEEDS if args.dev else TEST_SEEDS)
            RESULTS.mkdir(exist_ok=True)
            with open(RESULTS / f"floor_plan_rooms{'_dev' if args.dev else ''}.csv", "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
            lines, targets = summary_rows(rows), target_lines(rows)
            print("\n".join([*lines, "", *targets]))
            if args.write:
                write_section(
                    "floor_plan_quality_dev" if args.dev else "floor_plan_quality",
                    quality_section(args.dev, lines, targets),
                    page="floor-plans",
                )
        if args.part in ("speed", "all"):
            speed = {"predict": predict_speed(root / "speed"), "served": served_latency(root / "serve")}
            print(json.dumps(speed, indent=1))
            if args.write:
                write_section("floor_plan_speed", speed_section(speed), page="pipeline")


if __name__ == "__main__":
    main()
