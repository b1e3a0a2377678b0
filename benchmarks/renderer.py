"""Frames per second of the synthetic renderer and of whole-frame generation, on this machine.

``render`` is ``render_panorama`` alone; ``generate`` is what ``mlc synth`` does per frame
(render, exact labels, JPEG encoding, atomic writes). Rooms are drawn from both domains, and
target rooms also under ``--preset real-capture`` (a walk, doorways, tilted images: the render
then includes the doorways and the tilt).

    .venv/bin/python -m benchmarks.renderer            # print the table
    .venv/bin/python -m benchmarks.renderer --write    # and write its section in docs/experiments
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from benchmarks.common import write_section
from mlc.geometry import pose_matrix, yaw_rotation
from mlc.synth.furnishings import add_doorways
from mlc.synth.generate import PRESETS, SynthConfig, generate_dataset, room_with_cameras
from mlc.synth.render import render_panorama
from mlc.upright import rotate_panorama, tilt_rotation

REAL_CAPTURE = PRESETS["real-capture"]

TARGETS_FPS = {256: 10.0, 512: 1.0}  # frames/s; issue 26: at least 10 at 256x512, with the real-capture conditions too


def render_fps(domain: str, height: int, frames: int, real_capture: bool = False) -> float:
    """Median frames per second of ``render_panorama`` over ``frames`` random views of random rooms (with the preset's
    doorways and tilt when ``real_capture``)."""
    rng = np.random.default_rng(0)
    times = []
    for i in range(frames):
        spec, ((x, z),), _ = room_with_cameras(domain, 1, rng)
        if real_capture:
            spec = add_doorways(spec, int(REAL_CAPTURE["doorways"]), rng)
        pose = pose_matrix(yaw_rotation(rng.uniform(-np.pi, np.pi)), (x, -1.5, z))
        tilt = tilt_rotation(*np.radians(rng.uniform(-2.0, 2.0, 2)))
        start = time.perf_counter()
        image = render_panorama(spec, pose, 1.5, height, noise_seed=i)
        if real_capture:
            rotate_panorama(image, tilt)
        times.append(time.perf_counter() - start)
    return 1.0 / float(np.median(times))


def generate_fps(domain: str, height: int, rooms: int, views: int, real_capture: bool = False) -> float:
    """Frames per second of ``generate_dataset`` (whole frames written to disk)."""
    conditions = REAL_CAPTURE if real_capture else {}
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        generate_dataset(out, SynthConfig(domain=domain, rooms=rooms, views=views, height=height, seed=0, **conditions))
        return rooms * views / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--write", action="store_true", help="write the section in docs/experiments")
    args = parser.parse_args()
    rows = ["| size | domain | render (median) | generate (whole frames) | target |", "|---|---|---:|---:|---:|"]
    for height, target in TARGETS_FPS.items():
        for domain, real_capture in (("source", False), ("target", False), ("target", True)):
            render = render_fps(domain, height, args.frames, real_capture)
            generate = generate_fps(domain, height, max(1, args.frames // 4), 4, real_capture)
            verdict = "met" if generate >= target else "MISSED"
            label = f"{domain}, real-capture" if real_capture else domain
            rows.append(
                f"| {height}x{2 * height} | {label} | {render:.1f} frames/s | {generate:.1f} frames/s | {target:g}"
                f" frames/s ({verdict}) |"
            )
            print(rows[-1], flush=True)
    if args.write:
        body = "\n".join(
            [
                (
                    f"One process, numpy on the CPU; {args.frames} random views of random rooms per row. "
                    "Command: `.venv/bin/python -m benchmarks.renderer --write`."
                ),
                "",
                *rows,
            ]
        )
        write_section("renderer", "## Synthetic renderer\n\n" + body, page="models")


if __name__ == "__main__":
    main()
