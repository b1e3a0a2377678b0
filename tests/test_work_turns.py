"""Runs over one work directory take turns (flows.work_turns): a second run waits, is told who holds the turn,
and gets it when the holder ends or its process dies."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from flows.work_turns import holder, work_turn

HOLD = """
import sys, time
from pathlib import Path
from flows.work_turns import work_turn
with work_turn(Path(sys.argv[1]), "flow run first"):
    print("holding", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def holding(workdir, seconds: float) -> subprocess.Popen:
    process = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(workdir), str(seconds)], stdout=subprocess.PIPE, text=True
    )
    assert process.stdout.readline().strip() == "holding"
    return process


def test_a_second_run_waits_for_the_first_and_is_told_who_holds_the_turn(tmp_path):
    first = holding(tmp_path, 3.0)
    reports = []
    started = time.monotonic()
    with work_turn(tmp_path, "flow run second", lambda who, waited: reports.append((who, waited))):
        entered = time.monotonic() - started
        assert first.poll() is not None  # the first run had ended
        assert holder(tmp_path)["who"] == "flow run second"
    assert entered > 1.5
    assert reports and reports[0][0]["who"] == "flow run first" and reports[0][0]["pid"] == first.pid
    assert holder(tmp_path) == {}  # nobody holds it now
    first.wait()


def test_a_holder_killed_mid_run_leaves_no_stale_turn(tmp_path):
    first = holding(tmp_path, 600.0)
    first.send_signal(signal.SIGKILL)
    first.wait()
    started = time.monotonic()
    with work_turn(tmp_path, "flow run after the kill"):
        assert time.monotonic() - started < 5
