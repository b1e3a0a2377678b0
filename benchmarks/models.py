"""Training and inference throughput of the layout models on this machine.

Training: the CPU configuration (the embedded default) on random 256x512 batches, forward,
L1 loss, backward and an Adam step. Inference: the CPU configuration and the official-size
HorizonNet (resnet50, 512x1024). Medians over repeated batches after a warm-up.

    .venv/bin/python -m benchmarks.models --write
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.common import median_seconds, write_section
from mlc.losses import l1_loss
from mlc.models import CPU_CONFIG, OFFICIAL_CONFIG, HorizonNet


def training_images_per_second(batch_size: int, repeats: int) -> float:
    model = HorizonNet(CPU_CONFIG).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    images = torch.rand(batch_size, 3, CPU_CONFIG.input_height, CPU_CONFIG.input_width)
    target = torch.rand(batch_size, 2, CPU_CONFIG.input_width) - 0.5

    def step() -> None:
        bon, _ = model(images)
        loss = l1_loss(bon, target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return batch_size / median_seconds(step, repeats)


@torch.no_grad()
def inference_images_per_second(config, batch_size: int, repeats: int) -> float:
    model = HorizonNet(config).eval()
    images = torch.rand(batch_size, 3, config.input_height, config.input_width)
    return batch_size / median_seconds(lambda: model(images), repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    rows = ["| model | input | task | batch | images/s (median) |", "|---|---|---|---:|---:|"]
    train = training_images_per_second(8, args.repeats)
    rows.append(
        f"| CPU config (resnet18 1/4 width, LSTM 128) | 256x512 | training step | 8 | {train:.1f} (target 10:"
        f" {'met' if train >= 10 else 'MISSED'}) |"
    )
    rows.append(
        f"| CPU config | 256x512 | inference | 8 | {inference_images_per_second(CPU_CONFIG, 8, args.repeats):.1f} |"
    )
    rows.append(
        "| official HorizonNet (resnet50, LSTM 512) | 512x1024 | inference | 2 |"
        f" {inference_images_per_second(OFFICIAL_CONFIG, 2, args.repeats):.2f} |"
    )
    print("\n".join(rows))
    if args.write:
        body = (
            f"torch {torch.__version__}, {torch.get_num_threads()} threads. Command: `.venv/bin/python"
            " -m benchmarks.models --write`.\n\n" + "\n".join(rows)
        )
        write_section("models", "## Layout model throughput\n\n" + body, page="models")


if __name__ == "__main__":
    main()
