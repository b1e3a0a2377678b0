"""Re-adaptation left running: rooms land in the watched folder in bursts while faults are injected, on a real local
stack (``infra/stack.sh``: Prefect server with its services, a process worker, an MLflow server), then what the
work directory, the registry and the Prefect server hold is checked (RELIABILITY.md, "Left running").

The arrivals: rooms in bursts of 1-3 at random moments, a room landing while a run is running, a room whose one image
lands half-copied and is completed later, frames added to a room already adapted. The faults: the worker killed
(SIGKILL, with the flow run it was running) in the middle of a run and started again, the MLflow server killed and
started again. The checks, once the stack is quiet (no adapt run waiting or running, every room's current stamp
adapted):

- every room in the floor plan (``coverage.json``) exactly once, and no room twice among its polygons;
- the champion chosen by the champion rule, by the last run, on all the rooms;
- never two adapt runs at once (their Running intervals in Prefect; the fine-tunes' MLflow runs);
- every room ingested once per content (the rooms' stamps in each completed run's ``adapt-rooms`` artifact);
- nothing half-written (no temporary file left, every table and JSON file reads whole);
- no flow run and no MLflow run left Running.

    .venv/bin/python -m benchmarks.soak --minutes 20 --rooms 12 --write     # the long one (RELIABILITY.md)
    tests/test_soak.py                                                      # the short one, in CI's slow lane
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import psutil

from benchmarks.common import REPO
from benchmarks.soak_checks import adapt_runs, checks
from mlc.atomic import write_text_atomic
from mlc.synth.generate import SynthConfig, generate_dataset

STACK_SCRIPT = REPO / "infra" / "stack.sh"
TINY = dict(domain="target", views=3, height=64, split="training")
SPLIT = "training"
RESULT = REPO / "benchmarks" / "results" / "soak.json"
# Short enough for a soak: a burst's window, how long a room announced without a completed run waits to be announced
# again, how long a flow run without a heartbeat lives (the heartbeat's least period is 30 s).
SETTINGS = {
    "MLC_ARRIVAL_QUIET": "PT10S",
    "MLC_ARRIVAL_EPOCHS": "3",  # a fine-tune long enough to be killed in
    "MLC_ANNOUNCE_AGAIN_AFTER_S": "150",
    "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": "30",
    "MLC_ZOMBIE_AFTER_S": "65",
}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class Stack:
    """A local stack started by ``infra/stack.sh`` in ``root``: the environment its clients need."""

    root: Path
    env: dict[str, str]

    @property
    def arrivals(self) -> Path:
        return Path(self.env["MLC_WATCH_DATA_DIR"])

    @property
    def workdir(self) -> Path:
        return Path(self.env["MLC_WORKDIR"])

    def script(self, *arguments: str, timeout: float = 300) -> str:
        done = subprocess.run(
            [str(STACK_SCRIPT), *arguments], env=self.env, cwd=REPO, capture_output=True, text=True, timeout=timeout
        )
        if done.returncode != 0:
            raise RuntimeError(f"stack.sh {' '.join(arguments)} failed:\n{done.stdout[-3000:]}{done.stderr[-3000:]}")
        return done.stdout

    def pid(self, service: str) -> int:
        return int((self.root / "stack" / "pids" / f"{service}.pid").read_text())

    def kill(self, service: str) -> list[int]:
        """SIGKILL a service with every process under it (for the worker: the flow runs it started); their pids."""
        leader = psutil.Process(self.pid(service))
        victims = [leader, *leader.children(recursive=True)]
        for process in victims:
            with_gone(process.send_signal, signal.SIGKILL)
        psutil.wait_procs(victims, timeout=30)
        (self.root / "stack" / "pids" / f"{service}.pid").unlink()
        return [process.pid for process in victims]

    @contextmanager
    def prefect(self) -> Iterator:
        from prefect.client.orchestration import get_client
        from prefect.settings import PREFECT_API_URL, temporary_settings

        with (
            temporary_settings(updates={PREFECT_API_URL: self.env["PREFECT_API_URL"]}),
            get_client(sync_client=True) as client,
        ):
            yield client

    def mlflow(self):
        from mlflow import MlflowClient

        return MlflowClient(tracking_uri=self.env["MLFLOW_TRACKING_URI"], registry_uri=self.env["MLFLOW_TRACKING_URI"])


def with_gone(call: Callable, *arguments) -> None:
    try:
        call(*arguments)
    except psutil.NoSuchProcess:
        pass


@contextmanager
def local_stack(root: Path) -> Iterator[Stack]:
    """``infra/stack.sh`` started and deployed on SQLite in ``root`` (ports chosen free), stopped by its PIDs."""
    env = {
        **{k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "MLFLOW_TRACKING_URI")},
        "MLC_STACK_DIR": str(root / "stack"),
        "MLC_BIN": str(Path(sys.executable).parent),
        "PREFECT_PORT": str(free_port()),
        "MLFLOW_PORT": str(free_port()),
        "MLC_WATCH_DATA_DIR": str(root / "arrivals"),
        "MLC_NIGHTLY_DATA_DIR": str(root / "arrivals"),
        "MLC_WORKDIR": str(root / "work"),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        **SETTINGS,
    }
    stack = Stack(root, env)
    try:
        stack.script("start")
        env.update(line.removeprefix("export ").split("=", 1) for line in stack.script("env").splitlines())
        stack.script("deploy")
        with stack.prefect() as client:  # the nightly cron is not part of the soak
            nightly = client.read_deployment_by_name("adapt/nightly")
            for schedule in nightly.schedules:
                client.update_deployment_schedule(nightly.id, schedule.id, active=False)
        yield stack
    finally:
        stack.script("stop", timeout=120)


class Arrivals:
    """Rooms generated in a staging folder and landed in the watched folder as a user's copy would land them:
    the frames' files first, the scene list last (written whole)."""

    def __init__(self, staging: Path, target: Path, seed: int) -> None:
        self.staging, self.target, self.seed = staging, target, seed
        self.landed: dict[str, list[str]] = {}
        self.contents: dict[str, int] = {}  # per room, how many different contents it has had in the folder
        self.held_back: dict[Path, bytes] = {}  # the rest of half-copied images
        self.next_seed = seed

    def generate(self, views: int = 3) -> tuple[str, list[str]]:
        folder = self.staging / str(self.next_seed)
        generate_dataset(folder, SynthConfig(rooms=1, seed=self.next_seed, **{**TINY, "views": views}))
        self.next_seed += 1
        ((room, names),) = json.loads((folder / f"scene_list__{SPLIT}.json").read_text()).items()
        return room, names

    def land(self, views: int = 3, listed: int | None = None, half_copied: bool = False) -> str:
        """A new room: ``listed`` of its ``views`` frames in the scene list (the others later, :meth:`list_more`);
        ``half_copied``: its first image lands cut in half (:meth:`complete` finishes it)."""
        room, names = self.generate(views)
        folder = self.staging / str(self.next_seed - 1)
        for kind in ("img", "geometry_info", "labels/gt"):
            for path in (folder / kind).glob("*"):
                (self.target / kind).mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, self.target / kind / path.name)
        if half_copied:
            image = next((self.target / "img").glob(f"{names[0]}.*"))
            whole = image.read_bytes()
            image.write_bytes(whole[: len(whole) // 2])
            self.held_back[image] = whole
        self.landed[room] = names
        self.write_scene_list({room: names[:listed]})
        self.contents[room] = 1
        return room

    def list_more(self, room: str, frames: list[str]) -> None:
        self.write_scene_list({room: frames})
        self.contents[room] += 1

    def complete(self, room: str) -> None:
        for image, whole in list(self.held_back.items()):
            if image.stem in self.landed[room]:
                image.write_bytes(whole)
                del self.held_back[image]
        self.contents[room] += 1

    def write_scene_list(self, rooms: dict[str, list[str]]) -> None:
        path = self.target / f"scene_list__{SPLIT}.json"
        listing = json.loads(path.read_text()) if path.is_file() else {}
        write_text_atomic(path, json.dumps(listing | rooms, indent=1) + "\n")

    def listing(self) -> dict[str, list[str]]:
        return json.loads((self.target / f"scene_list__{SPLIT}.json").read_text())


@dataclass
class Log:
    """What the soak did, with the time since it began."""

    started: float = field(default_factory=time.monotonic)
    events: list[dict] = field(default_factory=list)

    def __call__(self, kind: str, **details) -> None:
        entry = {"t": round(time.monotonic() - self.started, 1), "kind": kind, **details}
        self.events.append(entry)
        print(json.dumps(entry), file=sys.stderr, flush=True)


def wait_for(condition: Callable[[], bool], timeout: float, log: Log, what: str) -> bool:
    """Poll ``condition`` until it holds; False (logged) when it did not within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.5)
    log(f"no {what} came", waited_s=timeout)
    return False


def a_run_is_running(stack: Stack) -> bool:
    return any(run.state is not None and run.state.is_running() for run in adapt_runs(stack))


def a_fine_tune_is_running(stack: Stack) -> bool:
    experiment = stack.mlflow().get_experiment_by_name("adapt")
    return experiment is not None and bool(
        stack.mlflow().search_runs([experiment.experiment_id], "attributes.status = 'RUNNING'", max_results=1)
    )


def quiet(stack: Stack, arrivals: "Arrivals") -> bool:
    """No adapt run waiting or running, and every room's present stamp adapted."""
    from flows.watch import read_record, record_path
    from mlc.scenes.fingerprints import room_stamp

    if any(run.state is None or not run.state.is_final() for run in adapt_runs(stack)):
        return False
    adapted = read_record(record_path(stack.workdir, stack.arrivals.resolve(), SPLIT, "adapted"))
    return all(
        adapted.get(room, {}).get("stamp") == room_stamp(stack.arrivals, names) and adapted[room]["status"] == "adapted"
        for room, names in arrivals.listing().items()
    )


def scenario(minutes: float, rooms: int, seed: int) -> list[tuple[float, str]]:
    """The soak's actions in order, at their seconds from the start: bursts of new rooms at random moments, and, at
    random moments too, each arrival case and each fault. ``rooms`` counts the plain new rooms."""
    draw = random.Random(seed)
    span = minutes * 60
    plan = [(0.0, "burst 2")]
    left, moment = rooms - 2, 0.0
    while left > 0:
        size = min(left, draw.randint(1, 3))
        moment = draw.uniform(moment + 20, max(moment + 25, span * (1 - left / rooms)))
        plan.append((moment, f"burst {size}"))
        left -= size
    for action, share in (("during a run", 0.15), ("half-copied", 0.3), ("kill worker", 0.4), ("frames added", 0.55)):
        plan.append((span * draw.uniform(share, share + 0.1), action))
    plan.append((span * draw.uniform(0.65, 0.8), "restart mlflow"))
    return sorted(plan)


def soak(stack: Stack, minutes: float, rooms: int, seed: int, settle_timeout: float = 900) -> dict:
    """Run :func:`scenario` on ``stack``, wait for it to be quiet, check it; the report."""
    log = Log()
    arrivals = Arrivals(stack.root / "staging", stack.arrivals, seed * 100)
    half, grown = None, None
    for moment, action in scenario(minutes, rooms, seed):
        time.sleep(max(0.0, moment - (time.monotonic() - log.started)))
        kind, _, count = action.partition(" ")
        if kind == "burst":
            log("burst", rooms=[arrivals.land() for _ in range(int(count))])
        elif action == "during a run":  # a room lands to start a run, and another while it runs
            log("burst", rooms=[arrivals.land()])
            if wait_for(lambda: a_run_is_running(stack), 240, log, "run to land a room in"):
                log("landed during a run", room=arrivals.land())
        elif action == "half-copied":
            half = arrivals.land(half_copied=True)
            grown = arrivals.land(views=4, listed=3)
            log("half-copied", room=half, also_landed_with_a_frame_to_come=grown)
        elif action == "kill worker":  # a room lands, and the worker dies while its run fine-tunes
            log("burst", rooms=[arrivals.land()])
            if wait_for(lambda: a_fine_tune_is_running(stack), 240, log, "fine-tune to kill"):
                log("worker killed while fine-tuning", pids=stack.kill("prefect-worker"))
                time.sleep(5)
                stack.script("start")
                log("worker started again")
        elif action == "frames added":
            if half is not None:
                arrivals.complete(half)
                arrivals.list_more(grown, arrivals.landed[grown])
                log("half-copied image completed, frame added", room=half, grown=grown)
        elif action == "restart mlflow":
            log("mlflow killed", pids=stack.kill("mlflow"))
            time.sleep(5)
            stack.script("start")
            log("mlflow started again")
    log("arrivals over", rooms=len(arrivals.landed))
    deadline = time.monotonic() + settle_timeout
    calm = 0
    while calm < 2 and time.monotonic() < deadline:
        calm = calm + 1 if quiet(stack, arrivals) else 0
        time.sleep(15)
    log("quiet" if calm >= 2 else "never quiet", after_s=round(time.monotonic() - log.started))
    return {
        "settings": SETTINGS,
        "minutes": minutes,
        "seed": seed,
        "events": log.events,
        **checks(stack, arrivals, SPLIT),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=20.0, help="how long rooms keep arriving")
    parser.add_argument(
        "--rooms",
        type=int,
        default=12,
        help="rooms landing in bursts (the arrival cases and the worker kill add five more)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", action="store_true", help=f"write the report to {RESULT.relative_to(REPO)}")
    arguments = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="mlc-soak-"))
    try:
        with local_stack(root) as stack:
            report = soak(stack, arguments.minutes, arguments.rooms, arguments.seed)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    text = json.dumps(report, indent=1, default=str)
    print(text)
    if arguments.write:
        write_text_atomic(RESULT, text + "\n")
    sys.exit(0 if report["ok"] else 1)


if __name__ == "__main__":
    main()
