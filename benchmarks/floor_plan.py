"""Floor plans and layouts: how good the fused room footprints are, and how fast layouts come out.

Part ``quality``: labelled synthetic rooms of the source and the target domain, 3 test seeds each
(10-12; the layout aggregate was chosen on seeds 0-2, ``--dev``), each room on the origin, so that its
footprint is the generator's. The flow ``adapt`` runs on each set's
rooms as a user runs it (the default recipe, labels only scored), and its ``layouts`` stage lays
them out with the registered winner, the champion; ``mlc.predict.predict_split`` lays them out with
the shipped pre-trained model. Per room: the 2D IoU of its fused footprint against the true one,
beside the mean per-frame 2D IoU of the same model's frames (each frame's outline against its own
label, the standard layout metric). Per-room rows go to ``benchmarks/results/floor_plan_rooms.csv``.

Part ``speed``: ``mlc predict``'s work (validation, decoding, the model, corners, fusion, tables and plan) in
frames per second on 16 rooms of 6 views at 256x512 with the shipped model (median of 3 runs, after
one untimed run); and the served model's latency for one 256x512 panorama over HTTP on loopback
(``mlflow models serve``, p50 and p95 of 40 requests after 3 untimed ones).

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
from benchmarks.protocol import benchmark_seeds
from flows.servers import model_server
from mlc.footprints import LAYOUT_AGGREGATE
from mlc.inference import predict_boundaries
from mlc.layouts import read_layouts
from mlc.metrics import layout_metrics
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.predict import PREDICT_BATCH, predict_split
from mlc.scenes import load_split
from mlc.scenes.files import read_label
from mlc.synth.generate import SynthConfig, generate_dataset, room_name, room_stream, room_with_cameras

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
ROOMS, VIEWS, HEIGHT, EPOCHS = 8, 6, 256, 4
# The layout aggregate was chosen on the dev seeds; the table reports the test seeds.
DEV_SEEDS, TEST_SEEDS = benchmark_seeds("dev", 3), benchmark_seeds("test", 3)
RESULTS = Path(__file__).resolve().parent / "results"


def true_footprints(config: SynthConfig) -> dict[str, np.ndarray]:
    """Each generated room's footprint (x, z), drawn again from the generator's stream of that room."""
    return {
        room_name(config, k): (
            room_with_cameras(config.domain, config.views, room_stream(config.domain, config.seed, k))[0].footprint_xz
        )
        for k in range(config.rooms)
    }


def iou(ring: np.ndarray, footprint: np.ndarray) -> float:
    ours, truth = shapely.Polygon(ring).buffer(0), shapely.Polygon(footprint)
    return ours.intersection(truth).area / ours.union(truth).area


def room_rows(out: Path, scenes, footprints: dict[str, np.ndarray], model: str, domain: str, seed: int) -> list[dict]:
    """Per room of a ``layouts`` table: the footprint's 2D IoU and the mean of its frames' 2D IoU against their
    labels."""
    rows = []
    for name, room in scenes.rooms.items():
        laid_out = read_layouts(out, name)
        per_frame = [
            layout_metrics(phi, read_label(frame.label_path, frame.width), frame.cam_h)["iou_2d"]
            for phi, frame in zip(laid_out.phi_coords, room.frames)
        ]
        footprint = laid_out.footprint
        rows.append(
            {
                "domain": domain,
                "seed": seed,
                "model": model,
                "room": name,
                "frames": len(room.frames),
                "footprint_iou_2d": 0.0 if footprint is None else iou(footprint.polygon, footprints[name]),
                "mean_frame_iou_2d": float(np.mean(per_frame)),
            }
        )
    return rows


def quality(root: Path, seeds: tuple[int, ...]) -> list[dict]:
    from prefect.testing.utilities import prefect_test_harness

    from flows.adapt import run_adapt

    rows = []
    with prefect_test_harness(server_startup_timeout=120):
        for domain in ("source", "target"):
            for seed in seeds:
                config = SynthConfig(domain=domain, rooms=ROOMS, views=VIEWS, height=HEIGHT, seed=seed)
                data, work = root / f"{domain}{seed}" / "data", root / f"{domain}{seed}" / "work"
                generate_dataset(data, config)
                scenes, footprints = load_split(data, "training"), true_footprints(config)
                predict_split(
                    scenes,
                    load_horizonnet(SHIPPED_CHECKPOINT),
                    SHIPPED_CHECKPOINT,
                    "shipped",
                    LAYOUT_AGGREGATE,
                    root / f"{domain}{seed}" / "shipped",
                )
                rows += room_rows(root / f"{domain}{seed}" / "shipped", scenes, footprints, "shipped", domain, seed)
                start = time.perf_counter()
                summary = run_adapt(data_dir=str(data), workdir=str(work), epochs=EPOCHS)
                print(
                    f"{domain} seed {seed}: adapted in {time.perf_counter() - start:.0f} s, epoch"
                    f" {summary['selected_epoch']}",
                    file=sys.stderr,
                )
                rows += room_rows(work / "tables", scenes, footprints, "champion", domain, seed)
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


def summary_rows(rows: list[dict]) -> list[str]:
    """Per domain, model and seed: the median and mean footprint IoU, the mean frame IoU, and their paired difference
    with a 95% interval."""
    lines = [
        (
            "| domain | model | seed | rooms | footprint 2D IoU, median | footprint, mean | frames, mean | footprint -"
            " frames (95% interval) |"
        ),
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for domain in ("source", "target"):
        for model in ("shipped", "champion"):
            for seed in [*sorted({r["seed"] for r in rows}), "all"]:
                chosen = [
                    r
                    for r in rows
                    if r["domain"] == domain and r["model"] == model and (seed == "all" or r["seed"] == seed)
                ]
                if not chosen:
                    continue
                fused, frames = (
                    np.array([r["footprint_iou_2d"] for r in chosen]),
                    np.array([r["mean_frame_iou_2d"] for r in chosen]),
                )
                difference = fused - frames
                half = 1.96 * difference.std(ddof=1) / np.sqrt(len(difference)) if len(difference) > 1 else float("nan")
                label = "**all**" if seed == "all" else str(seed)
                lines.append(
                    f"| {domain} | {model} | {label} | {len(chosen)} | {100 * np.median(fused):.1f}% |"
                    f" {100 * fused.mean():.1f}% | {100 * frames.mean():.1f}% | {100 * difference.mean():+.1f}"
                    f" ({100 * (difference.mean() - half):+.1f} to {100 * (difference.mean() + half):+.1f}) |"
                )
    return lines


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
            with open(RESULTS / "floor_plan_rooms.csv", "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
            lines = summary_rows(rows)
            print("\n".join(lines))
            if args.write and not args.dev:
                write_section(
                    "floor_plan_quality",
                    "\n".join(
                        [
                            "## Floor plans: fused room footprints against the true ones",
                            "",
                            (
                                f"{ROOMS} labelled rooms of {VIEWS} views at {HEIGHT}x{2 * HEIGHT} per domain and test"
                                f" seed"
                                f" ({', '.join(map(str, TEST_SEEDS))}: the layout aggregate, {LAYOUT_AGGREGATE}, was"
                                f" chosen"
                                f" on seeds {', '.join(map(str, DEV_SEEDS))}); `shipped`: the pre-trained model, laid"
                                f" out"
                                " by `mlc.predict.predict_split`; `champion`: the registered winner of the flow `adapt`"
                                " on"
                                f" the same rooms (default recipe, {EPOCHS} epochs), laid out by its `layouts` stage."
                                " Footprint: the room's fused polygon against the generator's footprint; frames: each"
                                " frame's own outline against its label (the usual per-frame 2D IoU), averaged over the"
                                " room's frames; the difference is paired per room. Per-room rows:"
                                " `benchmarks/results/floor_plan_rooms.csv`. Command: `.venv/bin/python"
                                " -m benchmarks.floor_plan --part quality --write`."
                            ),
                            "",
                            *lines,
                        ]
                    ),
                )
        if args.part in ("speed", "all"):
            speed = {"predict": predict_speed(root / "speed"), "served": served_latency(root / "serve")}
            print(json.dumps(speed, indent=1))
            if args.write:
                p, s = speed["predict"], speed["served"]
                write_section(
                    "floor_plan_speed",
                    "\n".join(
                        [
                            "## Layouts: `mlc predict` throughput and the served model's latency",
                            "",
                            (
                                f"Run alone on {machine()}. Command: `.venv/bin/python -m benchmarks.floor_plan --part"
                                " speed --write`."
                            ),
                            "",
                            "| what | measured | target |",
                            "|---|---:|---:|",
                            (
                                f"| `mlc predict`'s work, shipped model, 256x512, {p['frames']} frames in 16 rooms"
                                f" (decode,"
                                f" model, corners, fusion, tables, plan), median of {len(p['seconds'])} |"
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
                    ),
                )


if __name__ == "__main__":
    main()
