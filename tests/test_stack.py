"""Integration: the documented local stack (on SQLite and on PostgreSQL) runs deployments; per-room
tasks run on a Dask cluster."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import pytest

from conftest import postgres_major
from flows.servers import free_port
from mlc.selection import DEFAULT_SELECTION
from mlc.synth.generate import SynthConfig, generate_dataset

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
TINY = dict(domain="target", views=3, height=64, split="training")
STACK = [str(REPO / "infra" / "stack.sh")]
ARRIVAL_QUIET_S = 15


@dataclass
class Stack:
    """A running infra/stack.sh: the environment its commands need, and where the nightly run reads."""

    database: str
    env: dict[str, str]
    root: Path
    nightly_data: Path

    def mlflow(self):
        from mlflow import MlflowClient

        uri = self.env["MLFLOW_TRACKING_URI"]
        return MlflowClient(tracking_uri=uri, registry_uri=uri)


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def stack(request) -> Iterator[Stack]:
    """infra/stack.sh started and deployed on ``request.param``'s stores, stopped by its recorded PIDs."""
    database = request.param
    if database == "postgres" and postgres_major() is None:
        pytest.skip("no PostgreSQL server installed (apt-get install postgresql; make test installs it)")
    # Not under pytest's tmp_path: as root the stack runs PostgreSQL as the postgres user, who must reach its folder.
    root = Path(tempfile.mkdtemp(prefix=f"mlc-stack-{database}-"))
    root.chmod(0o755)
    nightly_data = root / "nightly"
    env = {
        **os.environ,
        "MLC_STACK_DIR": str(root / "stack"),
        "MLC_STACK_DB": database,
        "MLC_NIGHTLY_DATA_DIR": str(nightly_data),
        "MLC_BIN": str(BIN),
        "PREFECT_PORT": str(free_port()),
        "MLFLOW_PORT": str(free_port()),
        "POSTGRES_PORT": str(free_port()),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        # The production form, as docker-compose.yml: stores on PostgreSQL, artifacts in an S3 bucket (moto's server).
        "MLC_STACK_ARTIFACTS": "s3" if database == "postgres" else "files",
        "S3_PORT": str(free_port()),
        # The watcher's folder, apart from the nightly one; a burst's window and epochs kept short.
        "MLC_WATCH_DATA_DIR": str(root / "arrivals"),
        "MLC_ARRIVAL_QUIET": f"PT{ARRIVAL_QUIET_S}S",
        "MLC_ARRIVAL_EPOCHS": "1",
    }
    for name in ("PREFECT_API_URL", "MLFLOW_TRACKING_URI", "MLFLOW_S3_ENDPOINT_URL"):
        env.pop(name, None)
    try:
        started = subprocess.run(STACK + ["start"], env=env, capture_output=True, text=True, timeout=300)
        assert started.returncode == 0, started.stdout + started.stderr
        env.update(
            line.removeprefix("export ").split("=", 1)
            for line in subprocess.run(
                STACK + ["env"], env=env, capture_output=True, text=True, check=True
            ).stdout.splitlines()
        )
        deployed = subprocess.run(STACK + ["deploy"], env=env, capture_output=True, text=True, timeout=300, cwd=REPO)
        assert deployed.returncode == 0, deployed.stdout[-3000:] + deployed.stderr[-3000:]
        pause_schedules(env["PREFECT_API_URL"], "adapt/nightly")
        yield Stack(database, env, root, nightly_data)
    finally:
        stopped = subprocess.run(STACK + ["stop"], env=env, capture_output=True, text=True, timeout=120)
        assert stopped.returncode == 0, stopped.stderr
        assert not list((root / "stack" / "pids").glob("*.pid"))
        shutil.rmtree(root, ignore_errors=True)


def pause_schedules(api_url: str, deployment: str) -> None:
    """Pause ``deployment``'s schedules (which deletes its scheduled runs): the tests run adapt/nightly
    themselves, and its cron (02:00 UTC) firing during a test would register a version of its own."""
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: api_url}), get_client(sync_client=True) as client:
        found = client.read_deployment_by_name(deployment)
        for schedule in found.schedules:
            client.update_deployment_schedule(found.id, schedule.id, active=False)
        assert not any(s.active for s in client.read_deployment_schedules(found.id))


def test_deployment_runs_on_the_local_stack(stack):
    data = stack.root / "data"
    generate_dataset(data, SynthConfig(rooms=2, seed=11, **TINY))
    for name in ("mlc-fine-tune", "mlc-registry"):
        limit = subprocess.run(
            [str(BIN / "prefect"), "gcl", "inspect", name], env=stack.env, capture_output=True, text=True, timeout=60
        )
        assert limit.returncode == 0 and "limit" in limit.stdout, limit.stdout + limit.stderr
    ran = subprocess.run(
        [
            str(BIN / "prefect"),
            "deployment",
            "run",
            "adapt/on-demand",
            "-p",
            f"data_dir={data}",
            "-p",
            "epochs=1",
            "--watch",
            "--watch-timeout",
            "400",
        ],
        env=stack.env,
        capture_output=True,
        text=True,
        timeout=450,
    )
    assert ran.returncode == 0 and "Completed" in ran.stdout, ran.stdout[-3000:] + ran.stderr[-3000:]
    client = stack.mlflow()
    champion = client.get_model_version_by_alias("room-layout", "champion")
    assert (
        champion.version in ("1", 1)
        and float(champion.tags["h_mlc"]) > 0
        and champion.tags["selection"] == DEFAULT_SELECTION
    )
    assert {"MLmodel", "artifacts"} <= {
        Path(a.path).name for a in client.list_artifacts(champion.run_id, "model")
    }  # an MLflow model

    # Two runs at once that share only the stack (own work directories, so no common file
    # lock): the Prefect limit `mlc-registry` makes their compare-and-set atomic, and the
    # champion ends on the lowest selection score of all versions scored on these rooms.
    runs = [
        subprocess.Popen(
            [
                str(BIN / "mlc"),
                "adapt",
                str(data),
                "--epochs",
                str(epochs),
                "--lr",
                lr,
                "--workdir",
                str(stack.root / f"work{epochs}"),
                "--json",
            ],
            env=stack.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for epochs, lr in ((1, "1e-4"), (2, "2e-4"))
    ]
    outputs = [run.communicate(timeout=600) for run in runs]
    assert [run.returncode for run in runs] == [0, 0], [err[-3000:] for _, err in outputs]
    versions = client.search_model_versions("name = 'room-layout'")
    assert len(versions) >= 2
    best = min(versions, key=lambda v: float(v.tags["selection_score"]))
    assert client.get_model_version_by_alias("room-layout", "champion").version == best.version
    if stack.database == "postgres":  # the stores really are the database's and the bucket's, not files beside them
        assert (
            not (stack.root / "stack" / "mlflow.db").exists()
            and (stack.root / "stack" / "postgres" / "PG_VERSION").exists()
        )
        assert not (stack.root / "stack" / "mlartifacts").exists()
        assert any(key.endswith("/model/artifacts/model.pth") for key in bucket_keys(stack)), bucket_keys(stack)


def bucket_keys(stack: Stack) -> list[str]:
    """The keys in the stack's S3 bucket of MLflow artifacts."""
    import boto3

    s3 = boto3.client(
        "s3",
        endpoint_url=f"http://127.0.0.1:{stack.env['S3_PORT']}",
        region_name="us-east-1",
        aws_access_key_id="mlc",
        aws_secret_access_key="change-me-too",
    )
    return [
        entry["Key"]
        for page in s3.get_paginator("list_objects_v2").paginate(Bucket="mlflow")
        for entry in page.get("Contents", [])
    ]


def nightly_run(stack: Stack) -> tuple[dict[str, tuple[int, int]], re.Match]:
    """One run of the deployment adapt/nightly: (computed, cached) per stage and the champion line of its summary
    artifact."""
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: stack.env["PREFECT_API_URL"]}):
        flow_run = run_deployment("adapt/nightly", parameters={"epochs": 1}, timeout=400)
    assert flow_run.state.is_completed(), flow_run.state
    return run_summary(stack, flow_run.id)


# On the production backend only: the caching it checks is the flow's own (tests/test_flow.py checks it on SQLite).
@pytest.mark.parametrize("stack", [pytest.param("postgres", marks=pytest.mark.postgres)], indirect=True)
def test_nightly_deployment_computes_only_the_new_rooms(stack):
    """Rooms arrive between two nights: only they are ingested, inferred and pseudo-labelled on the
    second, and the champion moves only if the new model scores lower on the same (grown) rooms."""
    generate_dataset(stack.nightly_data, SynthConfig(rooms=2, seed=13, **TINY))
    first, _ = nightly_run(stack)
    assert {stage: first[stage] for stage in ("ingest", "infer", "pseudo_labels")} == {
        "ingest": (2, 0),
        "infer": (2, 0),
        "pseudo_labels": (2, 0),
    }
    before = stack.mlflow().get_model_version_by_alias("room-layout", "champion").version

    generate_dataset(stack.nightly_data, SynthConfig(rooms=1, seed=14, **TINY))
    second, champion = nightly_run(stack)
    assert {stage: second[stage] for stage in ("ingest", "infer", "pseudo_labels")} == {
        "ingest": (1, 2),
        "infer": (1, 2),
        "pseudo_labels": (1, 2),
    }
    assert second["fine_tune"] == (1, 0)  # the data changed
    score, registered, now, moved, previous = champion.groups()
    assert previous is not None, "the first night registered a champion, so the second compares against it"
    assert (moved == "moved") == (float(score) < float(previous))
    assert now == (registered if moved == "moved" else str(before))
    assert stack.mlflow().get_model_version_by_alias("room-layout", "champion").version == now


def run_summary(stack: Stack, flow_run_id) -> tuple[dict[str, tuple[int, int]], re.Match]:
    """(computed, cached) per stage and the champion line of a flow run's summary artifact."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId, ArtifactFilterKey
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with (
        temporary_settings(updates={PREFECT_API_URL: stack.env["PREFECT_API_URL"]}),
        get_client(sync_client=True) as client,
    ):
        (summary,) = client.read_artifacts(
            artifact_filter=ArtifactFilter(
                key=ArtifactFilterKey(any_=["adapt-summary"]), flow_run_id=ArtifactFilterFlowRunId(any_=[flow_run_id])
            )
        )
    stages = {
        stage: (int(computed), int(cached))
        for stage, computed, cached in re.findall(r"^\| (\w+) \| (\d+) \| (\d+) \| \d+ \|$", summary.data, re.MULTILINE)
    }
    champion = re.search(
        r"selection score \(\w+\) (\S+), H_MLC \S+, registered version (\d+), champion (\d+)(?: \((moved|stayed): the"
        r" previous champion scores (\S+) on these rooms\))?",
        summary.data,
    )
    assert champion, summary.data
    return stages, champion


def test_per_room_tasks_run_on_a_dask_cluster(harness, tmp_path):
    from distributed import Client, LocalCluster

    from flows.adapt import run_adapt

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=12, **TINY))
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None, processes=True
        ) as cluster,
        Client(cluster) as client,
    ):
        summary = run_adapt("dask", cluster.scheduler_address, data_dir=str(data), workdir=str(work), epochs=1)
        assert summary["registered_version"] == "1"
        assert summary["stages"]["infer"] == {"computed": 2, "cached": 0, "failed": 0}
        tasks_seen = client.run_on_scheduler(
            lambda dask_scheduler: sorted({str(key) for key in dask_scheduler.task_prefixes})
        )
    assert any("infer" in prefix for prefix in tasks_seen), tasks_seen
