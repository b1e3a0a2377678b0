"""The checks on the flow's arguments, done once, before a Prefect server, a Dask cluster or the flow starts.

The command line calls them first so that a mistake is one line and exit 2, costing nothing;
the flow calls them again for callers that start it directly (deployments, tests).
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

from mlc.pseudo_labels import AGGREGATES
from mlc.scenes.mvl import POSE_KINDS, read_scene_list
from mlc.selection import DEFAULT_SELECTION, check_selection
from mlc.training.self_training import ADAPT_LEARNING_RATES, ADAPT_RECIPE, LOSSES

TASK_RUNNERS = ("thread", "dask")


def check_choice(name: str, value: str | None, allowed: tuple[str | None, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(a for a in allowed if a is not None)}, got {value!r}")


def check_arguments(
    data_dir: str,
    split: str,
    *,
    task_runner: str = "thread",
    poses: str | None = None,
    aggregate: str = ADAPT_RECIPE.aggregate,
    selection: str = DEFAULT_SELECTION,
    rounds: int = 1,
    loss: str = ADAPT_RECIPE.loss,
    learning_rates: list[float] | None = None,
    anchor_decay: float = ADAPT_RECIPE.anchor_decay,
    rooms_per_task: int = 1,
) -> dict:
    """Every check on the flow's arguments, cheap enough to run before a server starts (the CLI does).

    Returns the split's scene list; raises ValueError, or DataDirError when ``data_dir`` has no
    readable scene list for ``split``."""
    check_choice("task runner", task_runner, TASK_RUNNERS)
    check_choice("poses", poses, (None, *POSE_KINDS))
    check_choice("aggregate", aggregate, AGGREGATES)
    check_choice("loss", loss, LOSSES)
    check_selection(selection)
    # The fine-tune's settings check themselves: anchor_decay against each rate.
    for lr in learning_rates or ADAPT_LEARNING_RATES:
        replace(ADAPT_RECIPE, lr=lr, anchor_decay=anchor_decay)
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    if rooms_per_task < 1:
        raise ValueError(f"rooms per task must be at least 1, got {rooms_per_task}")
    return read_scene_list(Path(data_dir), split)


class UnusableWorkdir(Exception):
    """The work directory cannot be created or written (read-only, full, or not a folder)."""


def writable_workdir(workdir: str) -> Path:
    """The work directory, created if needed and proven writable, before any stage relies on it.

    The probe is an anonymous temporary file: two runs sharing a work directory start at once,
    and a probe with a fixed name would let one run delete the other's before it is removed."""
    work = Path(workdir).expanduser().resolve()
    try:
        work.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=work) as probe:
            probe.write(b"ok")
            probe.flush()
    except OSError as error:
        raise UnusableWorkdir(f"work directory {work} is not usable: {error.strerror or error}") from error
    return work
