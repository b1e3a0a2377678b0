"""Re-adaptation left running, the short soak (benchmarks/soak.py; the long one is its command line): on a real local
stack, rooms land in bursts, one while a run is running, one half-copied and completed later, one with a frame
added later, while the worker is killed mid-run and the MLflow server is restarted; then every check of the soak
holds."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest

from benchmarks.soak import local_stack, soak

pytestmark = pytest.mark.slow


def test_rooms_arriving_with_faults_end_in_one_plan_one_champion_and_no_run_left_behind():
    root = Path(tempfile.mkdtemp(prefix="mlc-soak-"))
    try:
        with local_stack(root) as stack:
            report = soak(stack, minutes=1.5, rooms=3, seed=0, settle_timeout=600)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    failed = {name: check for name, check in report["checks"].items() if not check["ok"]}
    assert not failed, json.dumps({"failed": failed, "events": report["events"]}, indent=1, default=str)
    kinds = [event["kind"] for event in report["events"]]
    for injected in ("landed during a run", "half-copied", "worker killed while fine-tuning", "mlflow killed"):
        assert injected in kinds, kinds
    assert report["rooms"] == 8 and report["checks"]["every room in the floor plan once"]["covered"] == 8
