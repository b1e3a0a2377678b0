"""Build the shipped source-domain checkpoint and measure it, reproducibly.

Generates labelled source-domain rooms (training, validation), pre-trains the CPU HorizonNet
configuration on them, stores the best epoch in float16 as the package's default checkpoint,
then evaluates it on fresh source-domain and target-domain test rooms and writes the figures
into docs/experiments/models.md.

    .venv/bin/python -m benchmarks.shipped_checkpoint --write          # about 30 min on 2 cores
    .venv/bin/python -m benchmarks.shipped_checkpoint --evaluate-only --write
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from benchmarks.common import write_section
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, file_sha256

MLC = str(Path(sys.executable).with_name("mlc"))


def mlc(*args: str) -> dict:
    """Run an ``mlc`` command with ``--json`` and return its result (progress goes to our stderr)."""
    run = subprocess.run([MLC, *args, "--json"], stdout=subprocess.PIPE, text=True, check=True)
    return json.loads(run.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(".mlc/shipped"))
    parser.add_argument("--train-rooms", type=int, default=150)
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--test-rooms", type=int, default=20)
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--evaluate-only", action="store_true")
    parser.add_argument("--write", action="store_true", help="write the section in docs/experiments")
    args = parser.parse_args()
    source, tests = args.work / "source", args.work / "tests"
    synth = ["--views", str(args.views), "--height", "256"]
    shipped = (
        SHIPPED_CHECKPOINT.relative_to(Path.cwd())
        if SHIPPED_CHECKPOINT.is_relative_to(Path.cwd())
        else SHIPPED_CHECKPOINT
    )
    commands = [
        f"mlc synth {source} --domain source --rooms {args.train_rooms} {' '.join(synth)} --seed 100 --split training",
        (
            f"mlc synth {source} --domain source --rooms {max(2, args.train_rooms // 10)} {' '.join(synth)} --seed 101"
            " --split validation"
        ),
        (f"mlc pretrain {source} --out {shipped} --epochs {args.epochs} --val-split validation --half"),
        f"mlc synth {tests} --domain source --rooms {args.test_rooms} --views 4 --height 256 --seed 200 --split source",
        f"mlc synth {tests} --domain target --rooms {args.test_rooms} --views 4 --height 256 --seed 300 --split target",
    ]
    if not args.evaluate_only:
        for command in commands[:3]:
            result = mlc(*command.split()[1:])
        (args.work / "pretrain.json").write_text(json.dumps(result, indent=1))  # the pretrain record
    for command in commands[3:]:
        mlc(*command.split()[1:])
    results = {domain: mlc("evaluate", str(tests), "--split", domain) for domain in ("source", "target")}
    print(json.dumps(results, indent=1))
    if not args.write:
        return
    record = json.loads((args.work / "pretrain.json").read_text())
    epochs = record["epochs"]
    train_seconds = sum(e["seconds"] for e in epochs)
    speed = sorted(e["images_per_second"] for e in epochs)[len(epochs) // 2]
    gap = 100 * (results["source"]["iou_2d"] - results["target"]["iou_2d"])
    rows = [
        "| test rooms | frames | 2D IoU | 3D IoU | RMSE (m) | delta_1 | H_MLC (bits) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for domain, r in results.items():
        rows.append(
            f"| {domain} (seed {200 if domain == 'source' else 300}) | {r['frames']} | {100 * r['iou_2d']:.1f}% |"
            f" {100 * r['iou_3d']:.1f}% | {r['rmse']:.3f} | {100 * r['delta_1']:.1f}% | {r['h_mlc']:.2f} |"
        )
    body = "\n".join(
        [
            (
                f"Checkpoint `{SHIPPED_CHECKPOINT.name}` ({SHIPPED_CHECKPOINT.stat().st_size / 2**20:.1f} MiB, float16,"
                f" sha256 `{file_sha256(SHIPPED_CHECKPOINT)[:12]}`): HorizonNet resnet18 at 1/4 width, LSTM hidden 128,"
                f" input 256x512, pre-trained on {record['train_frames']} source-domain frames, best epoch"
                f" {record['best_epoch']} of {len(epochs)} by validation 3D IoU. Training took {train_seconds / 60:.1f}"
                f" min"
                f" (median {speed:.1f} images/s including augmentation and data loading)."
            ),
            "",
            "Made by `.venv/bin/python -m benchmarks.shipped_checkpoint --write`, which runs:",
            "",
            "```bash",
            *[c.replace("mlc ", ".venv/bin/mlc ", 1) for c in commands],
            f".venv/bin/mlc evaluate {tests} --split source --json   # and --split target",
            "```",
            "",
            *rows,
            "",
            (
                f"Domain gap (source minus target 2D IoU): **{gap:.1f} points** (target: at least 10). "
                f"Source 2D IoU {'meets' if results['source']['iou_2d'] >= 0.85 else 'MISSES'} the 85% target."
            ),
        ]
    )
    write_section("shipped_checkpoint", "## Shipped checkpoint (source-domain pre-training)\n\n" + body, page="models")


if __name__ == "__main__":
    main()
