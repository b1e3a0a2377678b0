"""Integration: the documented local stack runs a deployment; per-room tasks run on a Dask cluster."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import free_port

from mlc.selection import DEFAULT_SELECTION
from mlc.synth.generate import SynthConfig, generate_dataset

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
TINY = dict(domain="target", views=3, height=64, split="training")


def test_deployment_runs_on_the_local_stack(tmp_path):
    from mlflow import MlflowClient

    data = tmp_path / "data"
    generate_dataset(data, SynthConfig(rooms=2, seed=11, **TINY))
    env = {**os.environ, "MLC_STACK_DIR": str(tmp_path / "stack"), "PREFECT_PORT": str(free_port()), "MLFLOW_PORT": str(free_port()), "MLC_BIN": str(BIN)}
    env.pop("PREFECT_API_URL", None)
    env.pop("MLFLOW_TRACKING_URI", None)
    stack = [str(REPO / "infra" / "stack.sh")]
    try:
        started = subprocess.run(stack + ["start"], env=env, capture_output=True, text=True, timeout=300)
        assert started.returncode == 0, started.stdout + started.stderr
        stack_env = dict(line.removeprefix("export ").split("=", 1) for line in subprocess.run(stack + ["env"], env=env, capture_output=True, text=True, check=True).stdout.splitlines())
        for name in ("mlc-fine-tune", "mlc-registry"):
            limit = subprocess.run([str(BIN / "prefect"), "gcl", "inspect", name], env={**env, **stack_env}, capture_output=True, text=True, timeout=60)
            assert limit.returncode == 0 and "limit" in limit.stdout, limit.stdout + limit.stderr
        deployed = subprocess.run(stack + ["deploy"], env=env, capture_output=True, text=True, timeout=300, cwd=REPO)
        assert deployed.returncode == 0, deployed.stdout[-3000:] + deployed.stderr[-3000:]
        run_env = {**env, **stack_env, "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
        ran = subprocess.run(
            [str(BIN / "prefect"), "deployment", "run", "adapt/on-demand", "-p", f"data_dir={data}", "-p", "epochs=1", "--watch", "--watch-timeout", "400"],
            env=run_env, capture_output=True, text=True, timeout=450,
        )
        assert ran.returncode == 0 and "Completed" in ran.stdout, ran.stdout[-3000:] + ran.stderr[-3000:]
        client = MlflowClient(tracking_uri=stack_env["MLFLOW_TRACKING_URI"], registry_uri=stack_env["MLFLOW_TRACKING_URI"])
        champion = client.get_model_version_by_alias("room-layout", "champion")
        assert champion.version in ("1", 1) and float(champion.tags["h_mlc"]) > 0 and champion.tags["selection"] == DEFAULT_SELECTION
        assert "model.pth" in {Path(a.path).name for a in client.list_artifacts(champion.run_id, "model")}

        # Two runs at once that share only the stack (own work directories, so no common file
        # lock): the Prefect limit `mlc-registry` makes their compare-and-set atomic, and the
        # champion ends on the lowest selection score of all versions scored on these rooms.
        runs = [
            subprocess.Popen(
                [str(BIN / "mlc"), "adapt", str(data), "--epochs", str(epochs), "--lr", lr, "--workdir", str(tmp_path / f"work{epochs}"), "--json"],
                env=run_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )
            for epochs, lr in ((1, "1e-4"), (2, "2e-4"))
        ]
        outputs = [run.communicate(timeout=600) for run in runs]
        assert [run.returncode for run in runs] == [0, 0], [err[-3000:] for _, err in outputs]
        versions = client.search_model_versions("name = 'room-layout'")
        assert len(versions) >= 2
        best = min(versions, key=lambda v: float(v.tags["selection_score"]))
        assert client.get_model_version_by_alias("room-layout", "champion").version == best.version
    finally:
        stopped = subprocess.run(stack + ["stop"], env=env, capture_output=True, text=True, timeout=120)
        assert stopped.returncode == 0, stopped.stderr
    assert not list((tmp_path / "stack" / "pids").glob("*.pid"))


def test_per_room_tasks_run_on_a_dask_cluster(harness, tmp_path):
    from distributed import Client, LocalCluster

    from flows.adapt import run_adapt

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=12, **TINY))
    with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None, processes=True) as cluster, Client(cluster) as client:
        summary = run_adapt("dask", cluster.scheduler_address, data_dir=str(data), workdir=str(work), epochs=1)
        assert summary["registered_version"] == "1"
        assert summary["stages"]["infer"] == {"computed": 2, "cached": 0, "failed": 0}
        tasks_seen = client.run_on_scheduler(lambda dask_scheduler: sorted({str(key) for key in dask_scheduler.task_prefixes}))
    assert any("infer" in prefix for prefix in tasks_seen), tasks_seen
