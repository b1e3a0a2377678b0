"""The deployment files agree with each other and with the code they name."""

import importlib
import re
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.slow

INFRA = Path(__file__).resolve().parent.parent / "infra"


def test_prefect_yaml_names_the_adapt_flow_and_both_deployments():
    config = yaml.safe_load((INFRA / "prefect.yaml").read_text())
    deployments = {d["name"]: d for d in config["deployments"]}
    assert set(deployments) == {"on-demand", "nightly"}
    for deployment in deployments.values():
        path, name = deployment["entrypoint"].split(":")
        flow = getattr(importlib.import_module(path.removesuffix(".py").replace("/", ".")), name)
        assert flow.name == "adapt"
    assert deployments["nightly"]["schedules"][0]["cron"] == "0 2 * * *"
    assert "data_dir" in deployments["nightly"]["parameters"]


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
