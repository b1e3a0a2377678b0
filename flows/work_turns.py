"""One ``adapt`` run per work directory at a time, however the runs were started (the command line,
any deployment, two workers): a run takes the work directory's turn before it lists the rooms and
keeps it until its building-level outputs are written, and a run that finds the turn taken waits
for it (docs/scheduling.md).

The turn is an exclusive ``flock`` on ``<workdir>/.adapt.lock``, so the kernel gives it back when its
holder's process dies (a killed worker leaves no stale lock). Who holds it is written beside it
(``.adapt.holder.json``), for the waiting runs' logs.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from mlc.atomic import write_text_atomic

LOCK_FILE = ".adapt.lock"
HOLDER_FILE = ".adapt.holder.json"
POLL_S = 2.0
REPORT_EVERY_S = 300.0


def holder(workdir: Path) -> dict:
    """Who holds the work directory's turn (as it wrote itself down); empty when no one says."""
    try:
        return json.loads((Path(workdir) / HOLDER_FILE).read_text())
    except (OSError, ValueError):
        return {}


@contextlib.contextmanager
def work_turn(
    workdir: Path, who: str, waiting: Callable[[dict, float], None] = lambda holder, waited: None
) -> Iterator[None]:
    """Hold ``workdir``'s turn for the ``with`` block, waiting for it as long as it takes; ``waiting(holder,
    seconds waited)`` is called when the wait starts and every :data:`REPORT_EVERY_S` seconds of it."""
    workdir = Path(workdir)
    with open(workdir / LOCK_FILE, "a") as handle:
        started, reported = time.monotonic(), None
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                waited = time.monotonic() - started
                if reported is None or waited - reported >= REPORT_EVERY_S:
                    waiting(holder(workdir), waited)
                    reported = waited
                time.sleep(POLL_S)
        try:
            write_text_atomic(
                workdir / HOLDER_FILE,
                json.dumps({"who": who, "pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}) + "\n",
            )
            yield
        finally:
            with contextlib.suppress(OSError):
                (workdir / HOLDER_FILE).unlink()
            fcntl.flock(handle, fcntl.LOCK_UN)
