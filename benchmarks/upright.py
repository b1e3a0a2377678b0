"""Upright panoramas: how close ``mlc.upright`` comes to the tilts the generator put in, and what is left of them.

Synthetic rooms: 8 rooms of 6 views at 256x512 per domain and seed, rendered with ``--tilt 2`` (each image's pitch
and roll drawn in [-2, 2] degrees while its pose says upright) and again without (the same rooms, cameras and
images otherwise); per frame the error of the pitch and of the roll found (the generator's draws are the truth),
the vertical segments they rest on, and the mean absolute pixel error against the upright rendering of the tilted
image, of the aligned one, and of the tilted image turned back by its true tilt (the resampling's own share).
The real photograph (``tests/fixtures/real/pano_bathroom.png``, at 256x512 and 512x1024): tilted by 8 known angles
of 1-3 degrees each way (``mlc.upright.rotate_panorama``), the tilt found beside the one found in the photograph
itself (it is upright to within a fraction of a degree, which the differences take out), and the shipped model's 2D
IoU against the photograph's annotation (``pano_bathroom.layout.json`` beside it) upright, tilted and aligned.
Per-frame rows: ``benchmarks/results/upright_frames.csv`` (``_dev`` for the dev seeds).

    .venv/bin/python -m benchmarks.upright --write          # test seeds 10-12, about 3 minutes on 2 cores
    .venv/bin/python -m benchmarks.upright --dev
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import seed_arguments, write_rows, write_section
from mlc.inference import predict_panoramas
from mlc.metrics import layout_metrics
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.scenes import load_split
from mlc.scenes.corner_annotations import corner_layout_boundaries, read_corner_layout
from mlc.scenes.images import read_rgb
from mlc.synth.generate import SynthConfig, condition_stream, generate_dataset
from mlc.upright import estimate_tilt, rotate_panorama, tilt_rotation, upright_panorama

ROOMS, VIEWS, HEIGHT, TILT_DEG = 8, 6, 256, 2.0
RESULTS = Path(__file__).resolve().parent / "results"
PHOTO = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "real" / "pano_bathroom.png"
# Its annotated layout (LGT-Net's format) lies in the team's shared fixtures, beside the repository.
ANNOTATION = PHOTO.with_name("pano_bathroom.layout.json")


def photo_truth(columns: int) -> tuple[np.ndarray, float]:
    """The photograph's annotated walls as boundaries ``(2, columns)`` and its camera height."""
    layout = read_corner_layout(ANNOTATION)
    return corner_layout_boundaries(layout, columns), layout.cam_h


def synthetic_rows(root: Path, domain: str, seed: int) -> list[dict]:
    """Per frame of one domain and seed: the tilt's truth, what was found, and the pixel errors."""
    tilted, upright = root / f"{domain}{seed}_tilted", root / f"{domain}{seed}_upright"
    base = SynthConfig(domain=domain, rooms=ROOMS, views=VIEWS, height=HEIGHT, seed=seed)
    generate_dataset(tilted, replace(base, tilt_deg=TILT_DEG))
    generate_dataset(upright, base)
    rows = []
    for name, room in load_split(tilted, "training").rooms.items():
        stream = condition_stream(domain, seed, int(name.rsplit("room", 1)[1]), "tilt")  # the generator's draws
        for frame in room.frames:
            pitch, roll = stream.uniform(-TILT_DEG, TILT_DEG, 2)
            image, truth = read_rgb(frame.image_path), read_rgb(upright / "img" / frame.image_path.name).astype(float)
            aligned, found = upright_panorama(image)
            undone = rotate_panorama(image, tilt_rotation(math.radians(pitch), math.radians(roll)).T, cv2.INTER_CUBIC)
            rows.append(
                {
                    "domain": domain,
                    "seed": seed,
                    "frame": frame.name,
                    "pitch_deg": pitch,
                    "roll_deg": roll,
                    "found_pitch_deg": found.pitch,
                    "found_roll_deg": found.roll,
                    "segments": found.segments,
                    "error_deg": max(abs(found.pitch - pitch), abs(found.roll - roll)),
                    "pixel_error_tilted": float(np.abs(image - truth).mean()),
                    "pixel_error_aligned": float(np.abs(aligned - truth).mean()),
                    "pixel_error_true_tilt_undone": float(np.abs(undone - truth).mean()),
                }
            )
    return rows


def photo_rows() -> list[dict]:
    """The real photograph tilted by 8 known angles, at two sizes: the tilt found, less the photograph's own, and the
    shipped model's 2D IoU against the annotation on it upright, tilted and turned upright again."""
    photo = cv2.cvtColor(cv2.imread(str(PHOTO)), cv2.COLOR_BGR2RGB)
    rng = np.random.default_rng(0)
    angles = rng.uniform(1.0, 3.0, (8, 2)) * rng.choice([-1.0, 1.0], (8, 2))
    model = load_horizonnet(SHIPPED_CHECKPOINT)
    rows = []
    for width in (512, 1024):
        image = cv2.resize(photo, (width, width // 2), interpolation=cv2.INTER_AREA)
        truth, cam_h = photo_truth(width)

        def iou(*images: np.ndarray) -> list[float]:
            return [layout_metrics(phi, truth, cam_h)["iou_2d"] for phi in predict_panoramas(model, images)]

        own = estimate_tilt(image)
        for pitch, roll in angles:
            tilted = rotate_panorama(image, tilt_rotation(math.radians(pitch), math.radians(roll)))
            found = estimate_tilt(tilted)
            upright_iou, tilted_iou, aligned_iou = iou(image, tilted, upright_panorama(tilted)[0])
            rows.append(
                {
                    "domain": "real photograph",
                    "seed": width,
                    "frame": PHOTO.stem,
                    "pitch_deg": pitch,
                    "roll_deg": roll,
                    "found_pitch_deg": found.pitch - own.pitch,
                    "found_roll_deg": found.roll - own.roll,
                    "segments": found.segments,
                    "error_deg": max(abs(found.pitch - own.pitch - pitch), abs(found.roll - own.roll - roll)),
                    "iou_2d_upright": upright_iou,
                    "iou_2d_tilted": tilted_iou,
                    "iou_2d_aligned": aligned_iou,
                }
            )
    return rows


def summary_lines(rows: list[dict]) -> list[str]:
    lines = [
        "| frames | n | pitch/roll error, median frame (largest of the two) | 90th percentile | segments, median |"
        " pixel error left, median frame: aligned / tilted | true tilt undone / tilted | shipped model's 2D IoU:"
        " upright / tilted / aligned, median |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    groups = sorted({(r["domain"], r["seed"] if r["domain"] == "real photograph" else None) for r in rows}, key=str)
    for domain, size in groups:
        chosen = [r for r in rows if r["domain"] == domain and (size is None or r["seed"] == size)]
        errors = [r["error_deg"] for r in chosen]
        label = f"{domain}, {size // 2}x{size}" if size else f"{domain}, --tilt {TILT_DEG:g}"
        left = [r["pixel_error_aligned"] / r["pixel_error_tilted"] for r in chosen if "pixel_error_aligned" in r]
        undone = [
            r["pixel_error_true_tilt_undone"] / r["pixel_error_tilted"] for r in chosen if "pixel_error_aligned" in r
        ]
        scored = [r for r in chosen if "iou_2d_aligned" in r]
        ious = (
            " / ".join(f"{np.median([r[f'iou_2d_{k}'] for r in scored]):.3f}" for k in ("upright", "tilted", "aligned"))
            if scored
            else ""
        )
        lines.append(
            f"| {label} | {len(chosen)} | {np.median(errors):.2f}° | {np.percentile(errors, 90):.2f}° |"
            f" {np.median([r['segments'] for r in chosen]):.0f} |"
            f" {f'{np.median(left):.0%}' if left else ''} | {f'{np.median(undone):.0%}' if undone else ''} |"
            f" {ious} |"
        )
    return lines


def main() -> None:
    args, seeds = seed_arguments(__doc__)
    with tempfile.TemporaryDirectory() as folder:
        rows = [
            row
            for domain in ("source", "target")
            for seed in seeds
            for row in synthetic_rows(Path(folder), domain, seed)
        ]
    rows += photo_rows()
    write_rows(RESULTS / f"upright_frames{'_dev' if args.dev else ''}.csv", rows)
    lines = summary_lines(rows)
    print("\n".join(lines))
    print(json.dumps({"seeds": seeds}))
    if args.write:
        write_section(
            "upright_dev" if args.dev else "upright",
            "\n".join(
                [
                    f"## Upright panoramas{' (dev seeds)' if args.dev else ''}: tilts found from vertical lines",
                    "",
                    f"{ROOMS} rooms of {VIEWS} views at {HEIGHT}x{2 * HEIGHT} per domain and seed"
                    f" ({', '.join(map(str, seeds))}: {'dev' if args.dev else 'test'} seeds), rendered with"
                    f" `--tilt {TILT_DEG:g}` and without; and the real photograph tilted by 8 known angles of 1-3"
                    " degrees each way. Errors: the larger of the pitch's and the roll's against the generator's"
                    " draws (the photograph: less the tilt found in it untouched). Pixel error: the mean absolute"
                    " difference from the upright rendering, as a share of the tilted image's; the last column is"
                    " what undoing the true tilt leaves (the resampling's own). Per-frame rows:"
                    f" `benchmarks/results/upright_frames{'_dev' if args.dev else ''}.csv`. Command:"
                    f" `.venv/bin/python -m benchmarks.upright{' --dev' if args.dev else ''} --write`.",
                    "",
                    *lines,
                ]
            ),
            page="capture",
        )


if __name__ == "__main__":
    main()
