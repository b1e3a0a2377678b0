"""The adaptation benchmark's --quick mode runs end to end (real training, tiny scale)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mlc.models.checkpoints import SHIPPED_CHECKPOINT

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "adaptation.py"


@pytest.mark.skipif(not SHIPPED_CHECKPOINT.is_file(), reason="the shipped checkpoint is missing")
def test_quick_adaptation_benchmark(tmp_path):
    run = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--work", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads((tmp_path / "quick" / "report.json").read_text())
    methods = set(report["summary"])
    assert {"360-MLC (Setting 2)", "360-MLC (Setting 1)", "SSLayout360-ST", "SSLayout360", "Supervised upper bound", "mean", "L1 instead of WBC"} <= methods
    for method, stats in report["summary"].items():
        for which in ("selected", "oracle", "pretrained"):
            iou, _ = stats[which]["iou_2d"]
            assert 0 <= iou <= 1, (method, which)
        assert stats["oracle"]["iou_2d"][0] >= stats["selected"]["iou_2d"][0]
    assert report["memory_mib"]["360-MLC"] >= 0 and report["tuning"]["picked_by_h_mlc"]
    assert report["std_floor"]["picked_by_h_mlc"][0].startswith("std_floor")
    for stats in report["summary"].values():
        assert stats["selected_scale_free"]["iou_2d"][0] <= stats["oracle"]["iou_2d"][0]

    spec = importlib.util.spec_from_file_location("adaptation_benchmark", SCRIPT)
    benchmark = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = benchmark  # dataclasses look their module up there
    spec.loader.exec_module(benchmark)
    tables = benchmark.render(report, benchmark.QUICK)
    assert "| 360-MLC (Setting 2) |" in tables and "| std floor (rad) |" in tables
