"""Integration: the documented local stack (on SQLite and on PostgreSQL) runs deployments; per-room
tasks run on a Dask cluster."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import pytest
from doc_blocks import exercised_script, run_exercised

from conftest import postgres_major
from flows.servers import free_port, stop_group
from mlc.selection import DEFAULT_SELECTION
from mlc.synth.generate import SynthConfig, generate_dataset

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
TINY = dict(domain="target", views=3, height=64, split="training")
TEST = "tests/test_stack.py"  # the guides' blocks marked exercised-by this file


@dataclass
class Stack:
    """A running infra/stack.sh: the environment its commands need, the folder standing in for the repository
    root, and the guide's data/mine in it (where the nightly and the on-demand runs read)."""

    database: str
    env: dict[str, str]
    root: Path
    data: Path

    def mlflow(self):
        from mlflow import MlflowClient

        uri = self.env["MLFLOW_TRACKING_URI"]
        return MlflowClient(tracking_uri=uri, registry_uri=uri)


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def stack(request) -> Iterator[Stack]:
    """The stack of docs/scheduling.md, started and deployed by the guide's blocks (on ``request.param``'s
    stores) in a folder that stands in for the repository root, and stopped by its block."""
    database = request.param
    if database == "postgres" and postgres_major() is None:
        pytest.skip("no PostgreSQL server installed (apt-get install postgresql; make test installs it)")
    # Not under pytest's tmp_path: as root the stack runs PostgreSQL as the postgres user, who must reach its folder.
    root = Path(tempfile.mkdtemp(prefix=f"mlc-stack-{database}-"))
    root.chmod(0o755)
    drop = ("PREFECT_API_URL", "MLFLOW_TRACKING_URI", "MLFLOW_S3_ENDPOINT_URL", "MLC_STACK_DB", "MLC_STACK_ARTIFACTS")
    env = {name: value for name, value in os.environ.items() if name not in drop} | {
        # What the guide leaves at its defaults, moved out of the way of other stacks on this machine.
        "MLC_STACK_DIR": str(root / "stack"),
        "MLC_BIN": str(BIN),
        "PREFECT_PORT": str(free_port()),
        "MLFLOW_PORT": str(free_port()),
        "POSTGRES_PORT": str(free_port()),
        "S3_PORT": str(free_port()),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    }
    started = env
    try:
        for block in (["stack-on-postgres"] if database == "postgres" else []) + ["stack-start", "arrivals"]:
            started = run_exercised(TEST, block, started, root, timeout=300).env
        # The tests run adapt/nightly themselves (its cron firing during one would register a version of its own),
        # and the watcher (tests/test_soak.py tests it) would adapt the rooms they write into data/mine: neither runs
        # on a schedule here.
        pause_schedules(started["PREFECT_API_URL"], "adapt/nightly", "watch/captures")
        yield Stack(database, started, root, root / "data" / "mine")
    finally:
        run_exercised(TEST, "stack-stop", started, root, timeout=120)
        assert not list((root / "stack" / "pids").glob("*.pid"))
        shutil.rmtree(root, ignore_errors=True)


def pause_schedules(api_url: str, *deployments: str) -> None:
    """Pause the deployments' schedules (which deletes their scheduled runs)."""
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: api_url}), get_client(sync_client=True) as client:
        for deployment in deployments:
            found = client.read_deployment_by_name(deployment)
            for schedule in found.schedules:
                client.update_deployment_schedule(found.id, schedule.id, active=False)
            assert not any(s.active for s in client.read_deployment_schedules(found.id))


def test_deployment_runs_on_the_local_stack(stack):
    generate_dataset(stack.data, SynthConfig(rooms=2, seed=11, **TINY))
    for name in ("mlc-fine-tune", "mlc-registry"):
        limit = subprocess.run(
            [str(BIN / "prefect"), "gcl", "inspect", name], env=stack.env, capture_output=True, text=True, timeout=60
        )
        assert limit.returncode == 0 and "limit" in limit.stdout, limit.stdout + limit.stderr
    ran = run_exercised(TEST, "on-demand", stack.env, stack.root, timeout=450)
    assert "Completed" in ran.stdout, ran.stdout[-3000:] + ran.stderr[-3000:]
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
                str(stack.data),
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
    second, and the champion moves only if the new model scores lower on the same (grown) rooms. The rooms
    already in data/mine were adapted by the on-demand run in the same work directory (the guide's
    MLC_WORKDIR), when it ran first: they are cached on the first night too."""
    adapted = len(listed_rooms(stack.data))
    generate_dataset(stack.data, SynthConfig(rooms=2, seed=13, **TINY))
    first, _ = nightly_run(stack)
    assert {stage: first[stage] for stage in ("ingest", "infer", "pseudo_labels")} == {
        stage: (2, adapted) for stage in ("ingest", "infer", "pseudo_labels")
    }
    before = stack.mlflow().get_model_version_by_alias("room-layout", "champion").version

    generate_dataset(stack.data, SynthConfig(rooms=1, seed=14, **TINY))
    second, champion = nightly_run(stack)
    assert {stage: second[stage] for stage in ("ingest", "infer", "pseudo_labels")} == {
        stage: (1, adapted + 2) for stage in ("ingest", "infer", "pseudo_labels")
    }
    assert second["fine_tune"] == (1, 0)  # the data changed
    score, registered, now, moved, previous = champion.groups()
    assert previous is not None, "the first night registered a champion, so the second compares against it"
    assert (moved == "moved") == (float(score) < float(previous))
    assert now == (registered if moved == "moved" else str(before))
    assert stack.mlflow().get_model_version_by_alias("room-layout", "champion").version == now


def listed_rooms(data: Path) -> list[str]:
    """The rooms of a data directory's training scene list (none before it has one)."""
    scene_list = data / "scene_list__training.json"
    return (
        [room for room in json.loads(scene_list.read_text()) if not room.startswith("_")] if scene_list.exists() else []
    )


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


@pytest.mark.parametrize("stack", ["sqlite"], indirect=True)
def test_per_room_tasks_run_on_a_dask_cluster(stack):
    """docs/cluster-and-gpu.md's ``mlc adapt`` on a Dask cluster, with its tracking server: the stack's."""
    from distributed import Client, LocalCluster

    data, work = stack.root / "site-a", stack.root / "work" / "dask"
    generate_dataset(data, SynthConfig(rooms=2, seed=12, **TINY))
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None, processes=True
        ) as cluster,
        Client(cluster) as client,
    ):
        here = {
            "http://mlflow.example.com:5000": stack.env["MLFLOW_TRACKING_URI"],
            "/shared/captures/site-a": str(data),
            "/shared/mlc/work": str(work),
            "tcp://HOST:8786": cluster.scheduler_address,
        }
        summary = json.loads(run_exercised(TEST, "dask", stack.env, stack.root, here).stdout)
        tasks_seen = client.run_on_scheduler(
            lambda dask_scheduler: sorted({str(key) for key in dask_scheduler.task_prefixes})
        )
    assert any("infer" in prefix for prefix in tasks_seen), tasks_seen
    assert summary["stages"]["infer"] == {"computed": 2, "cached": 0, "failed": 0}
    registered = stack.mlflow().get_model_version("room-layout", summary["registered_version"])
    assert registered.tags["data_key"] == summary["data_key"]  # in the tracking server the guide named


@pytest.mark.parametrize("stack", ["sqlite"], indirect=True)
def test_a_worker_on_another_machine_joins_the_stack_s_pool(stack):
    """docs/cluster-and-gpu.md's worker for a stack that runs elsewhere (STACK_HOST: here, 127.0.0.1), started
    without the stack's environment, joins the pool that the deployments run on."""
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    def workers() -> set[str]:
        with (
            temporary_settings(updates={PREFECT_API_URL: stack.env["PREFECT_API_URL"]}),
            get_client(sync_client=True) as client,
        ):
            return {worker.name for worker in client.read_workers_for_work_pool("mlc-process")}

    here = {
        "http://STACK_HOST:4200/api": stack.env["PREFECT_API_URL"],
        "http://STACK_HOST:5000": stack.env["MLFLOW_TRACKING_URI"],
    }
    elsewhere = {name: value for name, value in os.environ.items() if not name.startswith(("PREFECT_", "MLFLOW_"))}
    elsewhere["PREFECT_HOME"] = str(stack.root / "elsewhere")
    before, log = workers(), stack.root / "worker-elsewhere.log"
    with log.open("w") as output:
        worker = subprocess.Popen(
            ["bash", "-c", exercised_script(TEST, "worker", here)],
            cwd=stack.root,
            env=elsewhere,
            stdout=output,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 180
        while not workers() - before and worker.poll() is None and time.monotonic() < deadline:
            time.sleep(1)
        assert workers() - before, log.read_text()[-3000:]
    finally:
        stop_group(worker)
