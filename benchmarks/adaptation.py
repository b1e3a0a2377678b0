"""The domain-adaptation benchmark: 360-MLC against the pre-trained model, SSLayout360 and a supervised bound.

Data (generated, deterministic): unlabelled target-domain training rooms (their labels exist on
disk but only the supervised upper bound reads them), separate labelled target-domain test
rooms that nothing trains or selects on, and labelled source-domain rooms for Setting 1.
Every method starts from the shipped source-domain checkpoint and gets the same budget
(epochs, batch size); every epoch's checkpoint is scored with H_MLC on the training rooms and
with GT metrics on the test rooms. The reported model of a method is its lowest-H_MLC epoch
(the paper's official score, as in the paper; ``benchmarks/selection.py`` compares the
selection scores); the oracle is its best test 2D IoU epoch.

    .venv/bin/python -m benchmarks.adaptation --quick            # a few minutes, no tables written
    .venv/bin/python -m benchmarks.adaptation --write            # the full run, about an hour on 2 cores
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from benchmarks.common import peak_memory_added, run_again, spearman, write_section
from benchmarks.protocol import benchmark_seeds, data_seed
from mlc.entropy import h_mlc_scale_free
from mlc.evaluation import evaluate_rooms
from mlc.inference import best_device, room_predictions
from mlc.metrics import GT_METRICS
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
from mlc.scenes import load_split
from mlc.scenes.dataset import LayoutSample
from mlc.synth.generate import SynthConfig, generate_dataset
from mlc.training.mean_teacher import MeanTeacherConfig, mean_teacher_train
from mlc.training.self_training import SelfTrainingConfig, predicted_pseudo_labels, self_train, subsample_frames
from mlc.training.supervised import ground_truth_fine_tune
from mlc.training.tuning import Candidate, tune_without_labels


@dataclass(frozen=True)
class Scale:
    train_rooms: int
    test_rooms: int
    source_rooms: int
    views: int
    height: int
    epochs: int
    seeds: tuple[int, ...]


FULL = Scale(
    train_rooms=10, test_rooms=10, source_rooms=6, views=6, height=256, epochs=8, seeds=benchmark_seeds("dev", 3)
)
QUICK = Scale(train_rooms=2, test_rooms=2, source_rooms=1, views=3, height=256, epochs=1, seeds=(0,))

METHODS = ("360-MLC (Setting 2)", "360-MLC (Setting 1)", "SSLayout360-ST", "SSLayout360", "Supervised upper bound")
ABLATIONS = ("median (default)", "mean", "L1 instead of WBC", "10% of frames", "50% of frames")


def make_data(root: Path, scale: Scale, seed: int) -> dict:
    """Target training/test rooms and labelled source rooms for one seed."""
    data = root / f"seed{seed}"
    if not (data / "scene_list__test.json").exists():
        generate_dataset(
            data,
            SynthConfig(
                domain="target",
                rooms=scale.train_rooms,
                views=scale.views,
                height=scale.height,
                seed=data_seed("adapted", seed),
                split="train",
            ),
        )
        generate_dataset(
            data,
            SynthConfig(
                domain="source",
                rooms=scale.source_rooms,
                views=scale.views,
                height=scale.height,
                seed=data_seed("source", seed),
                split="source",
            ),
        )
        generate_dataset(
            data,
            SynthConfig(
                domain="target",
                rooms=scale.test_rooms,
                views=4,
                height=scale.height,
                seed=data_seed("held_out", seed),
                split="test",
            ),
        )
    source = load_split(data, "source").rooms
    return {
        "train": load_split(data, "train").rooms,
        "test": load_split(data, "test").rooms,
        "source_samples": [LayoutSample.with_ground_truth(f) for room in source.values() for f in room.frames],
    }


def fresh_model():
    return load_horizonnet(SHIPPED_CHECKPOINT).to(best_device())


def score_run(record, train_rooms, test_rooms) -> list[dict]:
    """Per epoch: H_MLC (official, and scale-free as a diagnostic) on the training rooms, GT metrics on the test
    rooms."""
    rows = []
    for entry in record.epochs:
        model = load_horizonnet(entry.checkpoint)
        predictions = room_predictions(model, train_rooms)
        scale_free = float(
            np.mean([h_mlc_scale_free(predictions[n], room.poses, room.cam_h) for n, room in train_rooms.items()])
        )
        metrics = evaluate_rooms(model, test_rooms).summary()
        rows.append(
            {
                "epoch": entry.epoch,
                "checkpoint": str(entry.checkpoint),
                "h_mlc_train": entry.h_mlc,
                "h_mlc_scale_free_train": scale_free,
                **{k: metrics[k] for k in (*GT_METRICS, "h_mlc")},
            }
        )
    return rows


def run_method(name: str, data: dict, out: Path, config: SelfTrainingConfig, mt_config: MeanTeacherConfig):
    model = fresh_model()
    rooms = data["train"]
    if name.startswith("360-MLC"):
        pseudo = predicted_pseudo_labels(model, rooms, config.aggregate)
        source = data["source_samples"] if "Setting 1" in name else None
        return self_train(model, rooms, pseudo, out, config, source_samples=source)
    if name.startswith("SSLayout360"):
        source = None if name.endswith("-ST") else data["source_samples"]
        return mean_teacher_train(model, rooms, out, mt_config, source_samples=source)
    if name == "Supervised upper bound":
        return ground_truth_fine_tune(model, rooms, out, config)
    # Ablations of 360-MLC (Setting 2)
    if name == "mean":
        return run_method("360-MLC (Setting 2)", data, out, replace(config, aggregate="mean"), mt_config)
    if name == "L1 instead of WBC":
        return run_method("360-MLC (Setting 2)", data, out, replace(config, loss="l1"), mt_config)
    if name.endswith("% of frames"):
        fraction = int(name.split("%")[0]) / 100
        subset = subsample_frames(rooms, fraction, seed=config.seed)
        pseudo = predicted_pseudo_labels(model, subset, config.aggregate)
        return self_train(model, rooms, pseudo, out, config)
    raise ValueError(name)


def peak_memory_probe(method: str, scale: Scale) -> float:
    """Peak resident MiB added by one epoch of fine-tuning, in a fresh process (``--memory-probe``)."""
    with tempfile.TemporaryDirectory() as root:
        data = make_data(Path(root), replace(scale, train_rooms=2, test_rooms=1, source_rooms=1), seed=0)
        model = fresh_model()
        if method == "360-MLC":
            pseudo = predicted_pseudo_labels(model, data["train"])
            _, added = peak_memory_added(
                lambda: self_train(model, data["train"], pseudo, Path(root) / "run", SelfTrainingConfig(epochs=1))
            )
        else:
            _, added = peak_memory_added(
                lambda: mean_teacher_train(model, data["train"], Path(root) / "run", MeanTeacherConfig(epochs=1))
            )
        return added


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--work", type=Path, default=Path(".mlc/adaptation"))
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--memory-probe", choices=["360-MLC", "mean-teacher"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    scale = QUICK if args.quick else FULL
    if args.memory_probe:
        print(json.dumps({"peak_added_mib": peak_memory_probe(args.memory_probe, scale)}))
        return
    work = args.work / ("quick" if args.quick else "full")
    start = time.perf_counter()
    results: dict[str, dict[int, list[dict]]] = {}
    for seed in scale.seeds:
        data = make_data(work / "data", scale, seed)
        config = SelfTrainingConfig(epochs=scale.epochs, seed=seed, selection="official")
        mt_config = MeanTeacherConfig(epochs=scale.epochs, seed=seed, selection="official")
        for method in METHODS + ABLATIONS[1:]:
            record = run_method(
                method,
                data,
                work / "runs" / f"seed{seed}" / method.replace(" ", "_").replace("%", "pct"),
                config,
                mt_config,
            )
            results.setdefault(method, {})[seed] = score_run(record, data["train"], data["test"])
            print(
                f"[{time.perf_counter() - start:6.0f} s] seed {seed} {method}: selected epoch {record.selected_epoch}",
                file=sys.stderr,
                flush=True,
            )
    summary = summarise(results)
    memory = {
        m: json.loads(
            run_again(
                __spec__.name, "--memory-probe", m, *(["--quick"] if args.quick else []), capture_output=True, text=True
            ).stdout
        )["peak_added_mib"]
        for m in ("360-MLC", "mean-teacher")
    }
    tuning = tuning_experiment(work, scale)
    std_floor = std_floor_experiment(work, scale)
    report = {
        "summary": summary,
        "memory_mib": memory,
        "tuning": tuning,
        "std_floor": std_floor,
        "seconds": time.perf_counter() - start,
        "raw": results,
    }
    (work / "report.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: report[k] for k in ("summary", "memory_mib", "tuning", "std_floor", "seconds")}, indent=1))
    if args.write and not args.quick:
        write_section("adaptation", render(report, scale), page="adaptation")


def summarise(results: dict[str, dict[int, list[dict]]]) -> dict:
    """Per method: selected and oracle metrics (mean, std over seeds) and the H_MLC-IoU rank correlation."""
    summary = {}
    for method, by_seed in results.items():
        selected, scale_free, oracle, pretrained, correlations, scale_free_correlations = [], [], [], [], [], []
        for rows in by_seed.values():
            selected.append(min(rows, key=lambda r: r["h_mlc_train"]))
            scale_free.append(min(rows, key=lambda r: r["h_mlc_scale_free_train"]))
            oracle.append(max(rows, key=lambda r: r["iou_2d"]))
            pretrained.append(rows[0])
            correlations.append(spearman([r["h_mlc_train"] for r in rows], [r["iou_2d"] for r in rows]))
            scale_free_correlations.append(
                spearman([r["h_mlc_scale_free_train"] for r in rows], [r["iou_2d"] for r in rows])
            )

        def stats(rows: list[dict]) -> dict:
            return {
                k: (float(np.mean([r[k] for r in rows])), float(np.std([r[k] for r in rows])))
                for k in (*GT_METRICS, "h_mlc")
            }

        summary[method] = {
            "selected": stats(selected),
            "selected_scale_free": stats(scale_free),
            "oracle": stats(oracle),
            "pretrained": stats(pretrained),
            "spearman": float(np.nanmean(correlations)),
            "spearman_scale_free": float(np.nanmean(scale_free_correlations)),
        }
    return summary


def label_free_choice(work: Path, scale: Scale, candidates: list[Candidate]) -> dict:
    """Run ``candidates`` and choose (candidate, epoch) by H_MLC; compare with the choice ground truth would make."""
    data = make_data(work / "data", scale, scale.seeds[0])
    result = tune_without_labels(fresh_model, data["train"], candidates, work / "tuning")
    scored = {
        (name, row["epoch"]): row
        for name, record in result.rounds[0].items()
        for row in score_run(record, data["train"], data["test"])
    }
    by_gt = max(scored, key=lambda key: scored[key]["iou_2d"])
    by_scale_free = min(scored, key=lambda key: scored[key]["h_mlc_scale_free_train"])
    picked = (result.best_name, result.best_epoch)
    return {
        "picked_by_h_mlc": list(picked),
        "picked_by_scale_free_h_mlc": list(by_scale_free),
        "picked_by_gt": list(by_gt),
        "iou_2d_of_h_mlc_pick": scored[picked]["iou_2d"],
        "iou_2d_of_scale_free_pick": scored[by_scale_free]["iou_2d"],
        "iou_2d_of_gt_pick": scored[by_gt]["iou_2d"],
        "points_lost": 100 * (scored[by_gt]["iou_2d"] - scored[picked]["iou_2d"]),
        "spearman": spearman([r["h_mlc_train"] for r in scored.values()], [r["iou_2d"] for r in scored.values()]),
        "spearman_scale_free": spearman(
            [r["h_mlc_scale_free_train"] for r in scored.values()], [r["iou_2d"] for r in scored.values()]
        ),
        "candidates": {
            name: {
                "selected_epoch": record.selected_epoch,
                "h_mlc": record.selected.h_mlc,
                "iou_2d": scored[name, record.selected_epoch]["iou_2d"],
            }
            for name, record in result.rounds[0].items()
        },
    }


def tuning_experiment(work: Path, scale: Scale) -> dict:
    """The paper's Fig. 6: learning rates x training-set sizes, chosen by H_MLC."""
    return label_free_choice(
        work,
        scale,
        [
            Candidate(
                f"lr{lr:g}_rooms{int(100 * fraction)}",
                SelfTrainingConfig(epochs=scale.epochs, lr=lr, seed=scale.seeds[0], selection="official"),
                room_fraction=fraction,
            )
            for lr in ((5e-5, 1e-4) if scale is QUICK else (1e-5, 5e-5, 1e-4))
            for fraction in ((1.0,) if scale is QUICK else (0.5, 1.0))
        ],
    )


def std_floor_experiment(work: Path, scale: Scale) -> dict:
    """The WBC weight bound: the std floor chosen by H_MLC on the training rooms (never by ground truth)."""
    floors = (0.03, 0.1) if scale is QUICK else (0.01, 0.03, 0.1)
    return label_free_choice(
        work,
        scale,
        [
            Candidate(
                f"std_floor{floor:g}",
                SelfTrainingConfig(epochs=scale.epochs, std_floor=floor, seed=scale.seeds[0], selection="official"),
            )
            for floor in floors
        ],
    )


def render(report: dict, scale: Scale) -> str:
    summary = report["summary"]

    def cell(stats: dict, key: str, percent: bool = True) -> str:
        mean, std = stats[key]
        return f"{100 * mean:.1f} ± {100 * std:.1f}" if percent else f"{mean:.3f} ± {std:.3f}"

    header = (
        "| method | 2D IoU (%) | 3D IoU (%) | RMSE (m) | delta_1 (%) | H_MLC test (bits)"
        " |\n|---|---:|---:|---:|---:|---:|"
    )
    pre = summary["360-MLC (Setting 2)"]["pretrained"]
    rows = [
        f"| pre-trained (source only) | {cell(pre, 'iou_2d')} | {cell(pre, 'iou_3d')} | {cell(pre, 'rmse', False)} |"
        f" {cell(pre, 'delta_1')} | {cell(pre, 'h_mlc', False)} |"
    ]
    for method in METHODS:
        s = summary[method]["selected"]
        rows.append(
            f"| {method} | {cell(s, 'iou_2d')} | {cell(s, 'iou_3d')} | {cell(s, 'rmse', False)} | {cell(s, 'delta_1')}"
            f" | {cell(s, 'h_mlc', False)} |"
        )
    ablation_rows = []
    for method in ABLATIONS:
        key = "360-MLC (Setting 2)" if method.startswith("median") else method
        s = summary[key]["selected"]
        ablation_rows.append(f"| {method} | {cell(s, 'iou_2d')} | {cell(s, 'iou_3d')} | {cell(s, 'rmse', False)} |")
    oracle_rows = [
        f"| {m} | {cell(summary[m]['selected'], 'iou_2d')} | {cell(summary[m]['oracle'], 'iou_2d')} |"
        f" {summary[m]['spearman']:.2f} | {cell(summary[m]['selected_scale_free'], 'iou_2d')} |"
        f" {summary[m]['spearman_scale_free']:.2f} |"
        for m in METHODS
    ]
    tuning, std_floor = report["tuning"], report["std_floor"]
    floor_rows = [
        f"| {name.removeprefix('std_floor')} | {c['selected_epoch']} | {c['h_mlc']:.3f} | {100 * c['iou_2d']:.1f} |"
        for name, c in std_floor["candidates"].items()
    ]
    return "\n".join(
        [
            "## Domain adaptation (360-MLC, SSLayout360, supervised bound)",
            "",
            (
                f"Target-domain rooms: {scale.train_rooms} unlabelled training rooms of {scale.views} views and"
                f" {scale.test_rooms} labelled test rooms of 4 views per seed, {scale.height}x{2 * scale.height}"
                f" images,"
                f" {scale.epochs} epochs per method from the shipped checkpoint, seeds"
                f" {', '.join(map(str, scale.seeds))}"
                " (mean ± std over seeds). Each method's model is its lowest-H_MLC epoch on the training rooms. Run"
                " time"
                f" {report['seconds'] / 60:.0f} min. Command: `.venv/bin/python -m benchmarks.adaptation --write`."
            ),
            "",
            header,
            *rows,
            "",
            "Ablations of 360-MLC (Setting 2):",
            "",
            "| variant | 2D IoU (%) | 3D IoU (%) | RMSE (m) |\n|---|---:|---:|---:|",
            *ablation_rows,
            "",
            (
                "H_MLC selection against the oracle (best test 2D IoU epoch), and the Spearman rank correlation of"
                " H_MLC"
                " and test 2D IoU across a run's checkpoints:"
            ),
            "",
            (
                "| method | 2D IoU, H_MLC pick (%) | 2D IoU, oracle (%) | Spearman | 2D IoU, scale-free H_MLC pick (%)"
                " |"
                " Spearman, scale-free |\n|---|---:|---:|---:|---:|---:|"
            ),
            *oracle_rows,
            "",
            (
                f"Hyper-parameter tuning without labels (learning rate x share of training rooms, seed"
                f" {scale.seeds[0]}):"
                f" H_MLC picks `{tuning['picked_by_h_mlc']}`, ground truth would pick `{tuning['picked_by_gt']}`; the"
                f" H_MLC"
                f" pick is {tuning['points_lost']:.1f} points of 2D IoU below. Spearman over all candidate checkpoints:"
                f" {tuning['spearman']:.2f} (scale-free H_MLC: {tuning['spearman_scale_free']:.2f}, whose pick"
                f" `{tuning['picked_by_scale_free_h_mlc']}` scores {100 * tuning['iou_2d_of_scale_free_pick']:.1f}%"
                f" against"
                f" {100 * tuning['iou_2d_of_gt_pick']:.1f}% for the ground-truth pick)."
            ),
            "",
            (
                f"The WBC std floor, chosen by H_MLC on the training rooms (seed {scale.seeds[0]}): H_MLC picks"
                f" `{std_floor['picked_by_h_mlc']}`, ground truth would pick `{std_floor['picked_by_gt']}`"
                f" ({std_floor['points_lost']:.1f} points apart); scale-free H_MLC picks"
                f" `{std_floor['picked_by_scale_free_h_mlc']}` ({100 * std_floor['iou_2d_of_scale_free_pick']:.1f}%"
                f" against"
                f" {100 * std_floor['iou_2d_of_gt_pick']:.1f}%)."
            ),
            "",
            "| std floor (rad) | H_MLC-selected epoch | H_MLC train (bits) | 2D IoU test (%) |\n|---|---:|---:|---:|",
            *floor_rows,
            "",
            (
                f"Peak memory added by one epoch of fine-tuning: 360-MLC {report['memory_mib']['360-MLC']:.0f} MiB,"
                f" mean"
                f" teacher {report['memory_mib']['mean-teacher']:.0f} MiB (ratio"
                f" {report['memory_mib']['360-MLC'] / max(report['memory_mib']['mean-teacher'], 1e-9):.2f})."
            ),
        ]
    )


if __name__ == "__main__":
    main()
