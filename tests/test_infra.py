"""The deployment files agree with each other and with the code they name."""

import importlib
import re
import shlex
from pathlib import Path

import yaml
from doc_blocks import commands, marked_block

from conftest import postgres_major

INFRA = Path(__file__).resolve().parent.parent / "infra"


def test_prefect_yaml_names_the_flows_and_the_deployments():
    config = yaml.safe_load((INFRA / "prefect.yaml").read_text())
    deployments = {d["name"]: d for d in config["deployments"]}
    assert set(deployments) == {"on-demand", "nightly", "captures", "on-arrival"}
    for name, deployment in deployments.items():
        path, function = deployment["entrypoint"].split(":")
        flow = getattr(importlib.import_module(path.removesuffix(".py").replace("/", ".")), function)
        assert flow.name == ("watch" if name == "captures" else "adapt")
    assert deployments["nightly"]["schedules"][0]["cron"] == "0 2 * * *"
    assert "data_dir" in deployments["nightly"]["parameters"]
    # The watcher's events and the trigger agree: its resources, its event, and the labels the run's parameters read.
    from flows.watch import ARRIVED, RESOURCE_PREFIX, capture_resource

    (trigger,) = deployments["on-arrival"]["triggers"]
    assert trigger["expect"] == [ARRIVED] and trigger["match"]["prefect.resource.id"] == f"{RESOURCE_PREFIX}*"
    assert (
        trigger["posture"] == "Reactive"
        and trigger["threshold"] == 1
        and trigger["within"] == trigger["schedule_after"]
    )  # debounced
    labels = set(capture_resource(Path("/data"), "training"))
    assert {re.search(r"'([\w.]+)'", trigger["parameters"][key]).group(1) for key in ("data_dir", "split")} <= labels
    assert deployments["captures"]["schedules"][0]["interval"] == 30


def test_compose_and_stack_script_agree():
    compose = yaml.safe_load((INFRA / "docker-compose.yml").read_text())
    stack = (INFRA / "stack.sh").read_text()
    default_pool = re.search(r"MLC_WORK_POOL:-([\w-]+)", stack).group(1)
    worker = compose["services"]["worker"]
    assert f"--pool {default_pool}" in worker["command"] and worker["environment"]["MLC_WORK_POOL"] == default_pool
    assert "4200:4200" in compose["services"]["prefect-server"]["ports"] and "PREFECT_PORT:-4200" in stack
    assert "5000:5000" in compose["services"]["mlflow"]["ports"] and "MLFLOW_PORT:-5000" in stack
    assert worker["environment"]["MLFLOW_TRACKING_URI"].endswith(":5000")
    dockerfile = (INFRA / "Dockerfile").read_text()
    for copied in re.findall(r"^COPY (\S+)", dockerfile, re.MULTILINE):
        assert (INFRA.parent / copied).exists(), copied


def test_the_guide_s_compose_commands_deploy_as_the_stack_script_does():
    """docs/cluster-and-gpu.md's compose block (no Docker engine here runs it): its file and its service exist, and
    the worker deploys with the commands of ``infra/stack.sh deploy``, which tests/test_stack.py runs."""
    block = marked_block("checked-by", "tests/test_infra.py", "compose")
    compose = yaml.safe_load((INFRA / "docker-compose.yml").read_text())
    up, deploy = [shlex.split(command) for command in commands(block.code)]
    assert up == ["docker", "compose", "-f", "infra/docker-compose.yml", "up", "-d"]
    assert deploy[:7] == ["docker", "compose", "-f", "infra/docker-compose.yml", "run", "--rm", "worker"]
    assert "worker" in compose["services"] and deploy[7:9] == ["sh", "-c"]
    body = re.search(r"^deploy\(\) \{\n(.*?)\n\}", (INFRA / "stack.sh").read_text(), re.DOTALL | re.MULTILINE).group(1)
    stack_deploys = [re.sub(r'"\$BIN/(\w+)"', r"\1", line.strip()) for line in body.splitlines() if "$BIN/" in line]
    assert deploy[9:] == [" && ".join(stack_deploys)]


def test_the_compose_worker_gets_every_variable_the_deployments_read_and_the_stack_s_limits():
    compose = yaml.safe_load((INFRA / "docker-compose.yml").read_text())
    dockerfile = (INFRA / "Dockerfile").read_text()
    lines = [line for line in (INFRA / "prefect.yaml").read_text().splitlines() if not line.lstrip().startswith("#")]
    read_at_deploy = set(re.findall(r"\{\{ \$(\w+) \}\}", "\n".join(lines)))
    given = set(compose["services"]["worker"]["environment"]) | set(re.findall(r"^ENV (\w+)=", dockerfile, re.M))
    assert read_at_deploy and read_at_deploy <= given, read_at_deploy - given
    limits = re.compile(r"gcl create ([\w-]+) --limit")
    stack_limits = set(limits.findall((INFRA / "stack.sh").read_text()))
    assert stack_limits == {"mlc-fine-tune", "mlc-registry"}
    assert set(limits.findall(compose["services"]["prefect-limits"]["command"])) == stack_limits
    assert compose["services"]["worker"]["depends_on"]["prefect-limits"] == {
        "condition": "service_completed_successfully"
    }


def test_adapt_runs_of_a_deployment_queue_one_at_a_time():
    config = yaml.safe_load((INFRA / "prefect.yaml").read_text())
    for deployment in config["deployments"]:
        if deployment["entrypoint"].endswith(":adapt"):
            assert deployment["concurrency_limit"] == {"limit": 1, "collision_strategy": "ENQUEUE"}, deployment["name"]


def locked_version(package: str) -> str:
    lock = (INFRA.parent / "constraints.txt").read_text()
    return re.search(rf"^{re.escape(package)}==(\S+)$", lock, re.MULTILINE).group(1)


def test_compose_runs_what_the_stack_test_runs():
    """docker-compose.yml's images are the versions CI runs: the locked Prefect and MLflow, and the
    PostgreSQL major version of the server that tests/test_stack.py starts, with the same role,
    databases and drivers as infra/stack.sh, and the same artifact bucket (MinIO there, moto's S3
    server in the test)."""
    compose = yaml.safe_load((INFRA / "docker-compose.yml").read_text())
    services = compose["services"]
    stack = (INFRA / "stack.sh").read_text()
    assert services["prefect-server"]["image"] == f"prefecthq/prefect:{locked_version('prefect')}-python3.11"
    assert services["mlflow"]["image"] == f"ghcr.io/mlflow/mlflow:v{locked_version('mlflow')}"
    assert f"prefect-version: {locked_version('prefect')}" in (INFRA / "prefect.yaml").read_text()
    if major := postgres_major():
        assert services["postgres"]["image"] == f"postgres:{major}"
    assert "POSTGRES_USER:-mlc" in stack and "${POSTGRES_USER:-mlc}" in compose["x-secrets"]["POSTGRES_USER"]
    assert (
        "POSTGRES_PASSWORD:-change-me}" in stack
        and "${POSTGRES_PASSWORD:-change-me}" in compose["x-secrets"]["POSTGRES_PASSWORD"]
    )
    assert (
        services["postgres"]["environment"]["POSTGRES_DB"] == "prefect"
        and "CREATE DATABASE mlflow" in (INFRA / "postgres-init.sql").read_text()
    )
    assert (
        "postgresql+asyncpg://" in services["prefect-server"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"]
        and "postgresql+asyncpg://" in stack
    )
    assert "postgresql+psycopg://" in services["mlflow"]["command"] and "postgresql+psycopg://" in stack
    assert f"psycopg[binary]=={locked_version('psycopg')}" in services["mlflow"]["command"]
    # MLflow's artifacts: the same bucket, endpoint variable, keys and S3 client as MLC_STACK_ARTIFACTS=s3.
    assert (
        "--artifacts-destination s3://mlflow/" in services["mlflow"]["command"]
        and 'S3_BUCKET="${S3_BUCKET:-mlflow}"' in stack
        and 'artifacts="s3://$S3_BUCKET/"' in stack
    )
    assert f"boto3=={locked_version('boto3')}" in services["mlflow"]["command"]
    environment = services["mlflow"]["environment"]
    assert (
        "MLFLOW_S3_ENDPOINT_URL" in environment
        and "MINIO_ROOT_USER:-mlc" in environment["AWS_ACCESS_KEY_ID"]
        and "AWS_ACCESS_KEY_ID:-mlc}" in stack
    )
    assert (
        "MINIO_ROOT_PASSWORD:-change-me-too" in environment["AWS_SECRET_ACCESS_KEY"]
        and "AWS_SECRET_ACCESS_KEY:-change-me-too}" in stack
    )


def test_a_flow_run_silent_after_running_or_a_heartbeat_is_marked_crashed():
    from prefect.client.schemas.objects import StateType

    from flows.zombies import zombie_automation

    automation = zombie_automation(75)
    trigger = automation.trigger
    assert trigger.after == {"prefect.flow-run.Running", "prefect.flow-run.heartbeat"}
    assert {"prefect.flow-run.heartbeat", "prefect.flow-run.Completed", "prefect.flow-run.Crashed"} <= trigger.expect
    assert trigger.posture == "Proactive" and trigger.within.total_seconds() == 75
    assert [action.state for action in automation.actions] == [StateType.CRASHED]
    stack = (INFRA / "stack.sh").read_text()
    heartbeat = int(re.search(r"PREFECT_FLOWS_HEARTBEAT_FREQUENCY:-(\d+)", stack).group(1))
    assert int(re.search(r"MLC_ZOMBIE_AFTER_S:-(\d+)", stack).group(1)) > 2 * heartbeat
