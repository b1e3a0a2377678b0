"""The checks of the soak (:mod:`benchmarks.soak`): what the work directory, the registry and the Prefect server hold
once the stack is quiet, each check's verdict beside what it saw."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from benchmarks.soak import Arrivals, Stack


def adapt_runs(stack: Stack) -> list:
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName

    with stack.prefect() as client:
        return sorted(
            client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["adapt"]))),
            key=lambda run: run.created,
        )


def checks(stack: Stack, arrivals: Arrivals, split: str) -> dict:
    """Each check's verdict and what it saw, once the stack is quiet."""
    from flows.keys import capture_folder

    capture = capture_folder(stack.workdir, stack.arrivals.resolve(), split)
    runs = adapt_runs(stack)
    everyone = sorted(arrivals.listing())
    report = {"rooms": len(everyone), "runs": {}, "checks": {}}
    for run in runs:
        report["runs"][run.state.name] = report["runs"].get(run.state.name, 0) + 1

    coverage = json.loads((capture / "floor_plan" / "coverage.json").read_text())
    plan = json.loads((capture / "floor_plan" / "floor_plan.geojson").read_text())
    polygons = [f["properties"]["room"] for f in plan["features"] if f["geometry"]["type"] == "Polygon"]
    report["checks"]["every room in the floor plan once"] = {
        "ok": coverage["rooms"] == everyone and len(polygons) == len(set(polygons)) and set(polygons) <= set(everyone),
        "covered": len(coverage["rooms"]),
        "polygons": len(polygons),
    }
    report["checks"]["champion by the rule on all rooms"] = champion_check(stack, runs, everyone, coverage)
    report["checks"]["never two adapt runs at once"] = overlap_check(stack, runs)
    report["checks"]["every room ingested once per content"] = ingest_check(stack, runs, arrivals)
    report["checks"]["nothing half-written"] = half_written_check(stack.workdir)
    # The watcher runs every 30 s for a few seconds: only a run Running for minutes is left behind.
    with stack.prefect() as client:
        left = [
            run.name
            for run in client.read_flow_runs()
            if run.state is not None
            and (run.state.is_running() or run.state.is_pending())
            and (run.flow_id in {r.flow_id for r in runs} or time.time() - run.state.timestamp.timestamp() > 300)
        ]
    running = stack.mlflow().search_runs(
        [e.experiment_id for e in stack.mlflow().search_experiments()], "attributes.status = 'RUNNING'"
    )
    report["checks"]["no run left running"] = {
        "ok": not running and not left,
        "prefect_running": left,
        "mlflow_running": [run.info.run_id for run in running],
    }
    report["ok"] = all(check["ok"] for check in report["checks"].values())
    return report


def summary_of(stack: Stack, run) -> dict | None:
    """The flow run's ``adapt-summary`` markdown and ``adapt-rooms`` rows; None when it wrote none (crashed)."""
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    with stack.prefect() as client:
        artifacts = client.read_artifacts(
            artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[run.id]))
        )
    found = {artifact.key: artifact.data for artifact in artifacts}
    if "adapt-rooms" not in found:
        return None
    rows = found["adapt-rooms"]
    return {"markdown": found.get("adapt-summary", ""), "rooms": json.loads(rows) if isinstance(rows, str) else rows}


def champion_check(stack: Stack, runs: list, everyone: list[str], coverage: dict) -> dict:
    import re

    completed = [run for run in runs if run.state.is_completed() and summary_of(stack, run)]
    last = summary_of(stack, completed[-1])["markdown"]
    found = re.search(
        r"selection score \(\w+\) (\S+), H_MLC \S+, registered version (\d+), champion (\d+)(?: \((moved|stayed): the"
        r" previous champion scores (\S+) on these rooms\))?",
        last,
    )
    if found is None:
        return {"ok": False, "last_summary": last}
    score, registered, champion, moved, previous = found.groups()
    version = stack.mlflow().get_model_version("room-layout", registered)
    alias = str(stack.mlflow().get_model_version_by_alias("room-layout", "champion").version)
    by_rule = alias == champion and (
        champion == registered if previous is None else (moved == "moved") == (float(score) < float(previous))
    )
    return {
        "ok": by_rule
        and sorted(version.tags["rooms"].split(",")) == everyone
        and version.tags["data_key"] == coverage["data_key"],
        "registered": registered,
        "champion": champion,
        "moved": moved,
        "score": score,
        "previous_champion_score": previous,
    }


def overlap_check(stack: Stack, runs: list) -> dict:
    """Running intervals of the adapt flow runs (Prefect) and of the fine-tunes (MLflow) never overlap."""
    intervals = []
    with stack.prefect() as client:
        for run in runs:
            states = sorted(client.read_flow_run_states(run.id), key=lambda state: state.timestamp)
            start = next((s.timestamp.timestamp() for s in states if s.is_running()), None)
            end = next((s.timestamp.timestamp() for s in states if s.is_final()), None)
            if start is not None:
                intervals.append((start, end or time.time(), run.name))
    fine_tunes = [
        (run.info.start_time / 1000, (run.info.end_time or time.time() * 1000) / 1000, run.info.run_id)
        for run in stack.mlflow().search_runs(
            [stack.mlflow().get_experiment_by_name("adapt").experiment_id], "tags.fine_tune_key != ''"
        )
    ]

    def overlapping(spans: list[tuple[float, float, str]]) -> list[tuple[str, str]]:
        spans = sorted(spans)
        return [(a[2], b[2]) for a, b in zip(spans, spans[1:]) if b[0] < a[1]]

    flows_at_once, fine_tunes_at_once = overlapping(intervals), overlapping(fine_tunes)
    return {
        "ok": not flows_at_once and not fine_tunes_at_once,
        "flow_runs": len(intervals),
        "fine_tunes": len(fine_tunes),
        "flow_runs_at_once": flows_at_once,
        "fine_tunes_at_once": fine_tunes_at_once,
    }


def ingest_check(stack: Stack, runs: list, arrivals: Arrivals) -> dict:
    """No room ingested twice with the same stamp, nor more often than it had contents."""
    ingested: dict[str, list[str]] = {}
    for run in runs:
        summary = summary_of(stack, run)
        for row in (summary or {}).get("rooms", []):
            if "ingest" in row.get("computed", ""):
                ingested.setdefault(row["room"], []).append(row["stamp"])
    twice = {room: stamps for room, stamps in ingested.items() if len(stamps) != len(set(stamps))}
    too_often = {room: len(stamps) for room, stamps in ingested.items() if len(stamps) > arrivals.contents.get(room, 1)}
    return {
        "ok": not twice and not too_often,
        "ingests": sum(map(len, ingested.values())),
        "contents": sum(arrivals.contents.values()),
        "same_stamp_twice": twice,
        "more_than_its_contents": too_often,
        # Ingested only by a run that was killed, whose cached rows the next run reused: no completed run computed it.
        "ingested_only_by_a_killed_run": sorted(set(arrivals.listing()) - set(ingested)),
    }


def half_written_check(workdir: Path) -> dict:
    """No temporary file of an atomic write left anywhere, and every Parquet and JSON file reads whole."""
    import pyarrow.parquet as pq

    leftovers = [str(p) for p in workdir.rglob("*.tmp") if "prefect" not in p.parts]
    broken = []
    for path in workdir.rglob("*.parquet"):
        try:
            pq.read_table(path)
        except Exception as error:  # a report, not a crash: every broken file is listed
            broken.append(f"{path}: {error}")
    for path in workdir.rglob("*.json"):
        if "prefect" in path.parts:
            continue
        try:
            json.loads(path.read_text())
        except ValueError as error:
            broken.append(f"{path}: {error}")
    return {"ok": not leftovers and not broken, "temporary_files": leftovers, "unreadable": broken}
