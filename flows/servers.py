"""Servers on 127.0.0.1 for the tests and the benchmarks: a Prefect API server, an MLflow tracking
server and an MLflow model server. Each runs in a process group of its own, is waited for until
it answers, and is stopped by its PID with everything it started."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Iterator

BIN = Path(sys.executable).parent
START_TIMEOUT_S = 240  # a loaded 2-core machine has taken over 120 s to start a Prefect server


def free_port() -> int:
    """A port of 127.0.0.1 that is free now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def stop_group(process: subprocess.Popen, grace: float = 30) -> None:
    """Stop a process started with ``start_new_session=True`` and everything in its group: SIGTERM,
    then SIGKILL after ``grace`` seconds."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def wait_until_up(url: str, process: subprocess.Popen, log: Path, timeout: float = START_TIMEOUT_S) -> None:
    """Return once ``url`` answers; a ``RuntimeError`` with the end of ``log`` if ``process`` exits
    first or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=5):
                return
        except OSError:
            if process.poll() is not None:
                break
            time.sleep(0.5)
    state = f"exited with {process.returncode}" if process.poll() is not None else f"no answer in {timeout:.0f} s"
    raise RuntimeError(f"{url}: {state}; {log}:\n{log.read_text()[-3000:]}")


@contextlib.contextmanager
def running(
    command: list[str], health_url: str, log: Path, env: dict[str, str] | None = None, cwd: Path | None = None
) -> Iterator[subprocess.Popen]:
    """``command`` in a process group of its own, its output in ``log``, once ``health_url`` answers;
    stopped with its group on leaving."""
    with log.open("w") as output:  # a file, not a pipe: a chatty server never blocks on it
        process = subprocess.Popen(
            command, env=env, cwd=cwd, stdout=output, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        wait_until_up(health_url, process, log)
        yield process
    finally:
        stop_group(process)


@contextlib.contextmanager
def prefect_server(home: Path, services: bool = True) -> Iterator[str]:
    """``prefect server start`` on a free port, its database and log (``server.log``) under
    ``home``, without the UI (and without its background services unless ``services``); yields its
    API URL."""
    port = free_port()
    env = {key: value for key, value in os.environ.items() if key != "PREFECT_API_URL"} | {"PREFECT_HOME": str(home)}
    start = [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port), "--no-ui"]
    url = f"http://127.0.0.1:{port}/api"
    with running(start + ([] if services else ["--no-services"]), f"{url}/health", home / "server.log", env):
        yield url


@contextlib.contextmanager
def model_server(model_uri: str, env: dict[str, str], log: Path) -> Iterator[str]:
    """``mlflow models serve`` of ``model_uri`` in this environment (``--env-manager local``) on a
    free port, with the registry ``env`` names; yields its URL (``/invocations`` answers)."""
    port = free_port()
    serve = [str(BIN / "mlflow"), "models", "serve", "-m", model_uri, "--env-manager", "local"]
    url = f"http://127.0.0.1:{port}"
    with running(serve + ["--host", "127.0.0.1", "--port", str(port)], f"{url}/ping", log, env):
        yield url


@contextlib.contextmanager
def tracking_server(store: Path, port: int) -> Iterator[subprocess.Popen]:
    """``mlflow server`` on ``port`` (one worker), its database and artifacts under ``store``;
    yields the process, for a test that kills it on purpose."""
    server = [str(BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    store.mkdir(parents=True, exist_ok=True)
    where = [
        "--backend-store-uri",
        f"sqlite:///{store / 'mlflow.db'}",
        "--artifacts-destination",
        str(store / "artifacts"),
    ]
    with running(server + where, f"http://127.0.0.1:{port}/health", store / "server.log") as process:
        yield process
