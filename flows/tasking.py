"""How the flow's tasks run: their cache policy and retries, and per-room stages in chunks of rooms.

A task run costs Prefect about 25 ms even when it comes from the cache (docs/experiments/pipeline.md, building scale),
so a per-room stage runs ``ROOMS_PER_TASK`` rooms to a task and keeps per-room semantics inside
it: each room's rows carry that room's key (:func:`flows.keys.room_rows_key`), a task whose
rooms all still have their rows may come from the cache, and a task that runs computes only the
rooms whose rows are missing or stale and reuses the others' (:func:`each_room`).
"""

from __future__ import annotations

import errno
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

from prefect.cache_policies import TASK_SOURCE, CachePolicy
from prefect.context import TaskRunContext
from prefect.futures import wait
from prefect.states import State
from prefect.tasks import exponential_backoff

from flows import keys, tracking
from flows.records import RoomInputs, StageInputs
from mlc.scenes.files import InvalidInput
from mlc.tables import partition_path, partition_provenance


def _content_key(context: TaskRunContext, inputs: dict[str, Any]) -> str:
    return inputs["content_key"]


# The cache key is what the task reads (passed in as ``content_key``) plus the task's source;
# never the run id, so a new flow run hits the cache of the last one.
CONTENT = CachePolicy.from_cache_key_fn(_content_key) + TASK_SOURCE


# A full disk, a file-size limit, a read-only or forbidden place: retrying cannot help.
LASTING_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM}


def is_transient(task, task_run, state: State) -> bool:
    """Retry I/O errors and a tracking server that does not answer; a validation failure or a
    full disk would fail again, so they are not retried."""
    error = state.result(raise_on_failure=False)
    if isinstance(error, InvalidInput) or (isinstance(error, OSError) and error.errno in LASTING_ERRNOS):
        return False
    return isinstance(error, (OSError, TimeoutError)) or tracking.is_unreachable(error)


RETRIES = dict(
    retries=3,
    retry_delay_seconds=exponential_backoff(backoff_factor=2),
    retry_jitter_factor=0.5,
    retry_condition_fn=is_transient,
)


ROOMS_PER_TASK = 16  # 16 rooms keep the flow's 4 threads busy from 64 rooms on (the flow's ``rooms_per_task``)


@dataclass(frozen=True)
class RoomJob:
    """One room's share of a per-room stage: its inputs and its key (:mod:`flows.keys`, with the stage's code)."""

    room: str
    key: str
    inputs: RoomInputs


@dataclass(frozen=True)
class RoomOutcome:
    """What a per-room stage did for one room: its result, or why the room is set aside (it broke
    a rule of the format); ``reused`` when its rows already carried its key."""

    result: Any = None
    error: str | None = None
    reused: bool = False


def each_room(
    jobs: list[RoomJob],
    tables: str,
    table: str,
    compute: Callable[[RoomJob], Any],
    reuse: Callable[[RoomJob], RoomOutcome],
) -> dict[str, RoomOutcome]:
    """Run one chunk of a per-room stage: a room whose ``table`` rows carry its key is reused,
    the others are computed. A room that breaks a rule of the format is set aside with its
    reason; any other error fails the chunk (its retries then redo only the rooms not written,
    and the flow runs a chunk that still fails room by room)."""
    outcomes = {}
    for job in jobs:
        if carries_key(tables, table, job):
            outcomes[job.room] = reuse(job)
            continue
        try:
            outcomes[job.room] = RoomOutcome(result=compute(job))
        except InvalidInput as error:
            outcomes[job.room] = RoomOutcome(error=str(error))
    return outcomes


def carries_key(tables: str, table: str, job: RoomJob) -> bool:
    """Whether the room's rows in ``table`` were written under its key (not missing, not another run's)."""
    return job.key in partition_provenance(Path(tables), table, job.room)


def reuse_partition(tables: str, table: str) -> Callable[[RoomJob], RoomOutcome]:
    """For stages whose result is the path of the room's rows."""
    return lambda job: RoomOutcome(result=str(partition_path(Path(tables), table, job.room)), reused=True)


def chunk_label(jobs: list[RoomJob]) -> str:
    return jobs[0].room if len(jobs) == 1 else f"{jobs[0].room}..{jobs[-1].room}"


def run_room_stage(
    task: Any,
    table: str,
    code: str,
    tables: str,
    inputs: StageInputs,
    jobs: dict[str, tuple[RoomInputs, str]],
    rooms_per_task: int,
) -> tuple[dict[str, RoomOutcome], dict[str, str]]:
    """Run a per-room stage's ``task`` on ``jobs``, ``{room: (its inputs, its key)}``,
    ``rooms_per_task`` rooms to a task (``inputs``: what every task reads besides its rooms;
    ``code``: the stage's, part of every room's key). Returns per room its outcome, and the rooms whose
    task failed, with the failure.

    A task whose rooms' rows (in ``table``) all carry their keys may come from the cache; one with
    a room whose rows were replaced (by a run with another checkpoint, say) or removed runs again,
    computing that room and reusing the others' rows. A task that still fails after its retries
    is run again room by room, so that its error sets aside only the room that caused it."""
    room_jobs = [
        RoomJob(room, keys.room_rows_key(key, code), room_inputs) for room, (room_inputs, key) in sorted(jobs.items())
    ]
    stale = {job.room for job in room_jobs if not carries_key(tables, table, job)}
    chunks = [room_jobs[start : start + rooms_per_task] for start in range(0, len(room_jobs), rooms_per_task)]
    return with_fall_back(chunks, stale, lambda batch: run_chunks(task, tables, inputs, batch, stale))


ChunkRuns = tuple[dict[str, RoomOutcome], list[tuple[list[RoomJob], str]]]


def with_fall_back(
    chunks: list[list[RoomJob]], stale: set[str], run: Callable[[list[list[RoomJob]]], ChunkRuns]
) -> tuple[dict[str, RoomOutcome], dict[str, str]]:
    """Run ``chunks`` (``run``: :func:`run_chunks`), then every room of a failed chunk of several
    rooms alone; per room its outcome, and the rooms that failed alone or in a chunk of one, with
    the failure. A room ``stale`` when the stage began counts as computed even where its rows
    were reused: an earlier try of this stage wrote them."""
    outcomes, failed = run(chunks)
    if one_by_one := [[job] for chunk, _ in failed if len(chunk) > 1 for job in chunk]:
        more, still_failed = run(one_by_one)
        outcomes |= more
        failed = [(chunk, reason) for chunk, reason in failed if len(chunk) == 1] + still_failed
    outcomes = {
        room: replace(outcome, reused=False) if room in stale else outcome for room, outcome in outcomes.items()
    }
    return outcomes, {job.room: reason for chunk, reason in failed for job in chunk}


def run_chunks(task: Any, tables: str, inputs: StageInputs, chunks: list[list[RoomJob]], stale: set[str]) -> ChunkRuns:
    """Submit one task per chunk (computed again, not from the cache, when it has a ``stale``
    room) and wait: per room its outcome (``reused`` when its task came from the cache), and
    the chunks whose task failed, with the failure."""
    submitted = []
    for chunk in chunks:
        chosen = task.with_options(refresh_cache=True) if any(job.room in stale for job in chunk) else task
        submitted.append(
            (
                chunk,
                chosen.submit(
                    inputs, tables, chunk, chunk_label(chunk), content_key=keys.chunk_key(job.key for job in chunk)
                ),
            )
        )
    wait([future for _, future in submitted])
    outcomes: dict[str, RoomOutcome] = {}
    failed = []
    for chunk, future in submitted:
        if not future.state.is_completed():
            failed.append((chunk, str(future.result(raise_on_failure=False))))
            continue
        cached = future.state.name == "Cached"
        outcomes |= {
            room: replace(outcome, reused=True) if cached else outcome for room, outcome in future.result().items()
        }
    return outcomes, failed
