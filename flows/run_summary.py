"""The end of a run of the flow ``adapt``: its JSON summary completed, and its Prefect artifacts (a per-room table
and a markdown summary)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from prefect.artifacts import create_markdown_artifact, create_table_artifact

from flows import tracking
from flows.flow_run import FlowRun
from mlc.tables import read_partition


def rejected_frames(tables: str, room: str) -> list[dict]:
    """A room's rejected frames with path and reason, from its ``frames`` rows (ingest writes them even when the room
    fails)."""
    try:
        rows = read_partition(Path(tables), "frames", room).to_pylist()
    except FileNotFoundError:
        return []
    return [
        {"frame": r["frame"], "path": r["img_path"], "reason": r["reason"]} for r in rows if r["status"] == "rejected"
    ]


def picture_lines(summary: dict, work: Path) -> str:
    """The markdown list of the run's pictures: MLflow artifacts of the run, and files in the work directory."""
    if not summary.get("pictures"):
        return ""
    folder = work / "pictures"
    lines = "\n".join(f"- `{artifact}`" for artifact in summary["pictures"])
    return (
        "\n## Pictures\n\nIn the artifacts of MLflow run"
        f" {tracking.run_link(summary['tracking_uri'], summary['experiment_id'], summary['run_id'])} (and under"
        f" `{folder}`):\n\n{lines}\n"
    )


def champion_note(summary: dict) -> str:
    """Why the champion moved or stayed: the previous champion's score on these rooms."""
    if summary.get("previous_champion_score") is None:
        return ""
    return (
        f" ({'moved' if summary['champion_moved'] else 'stayed'}: the previous champion scores"
        f" {summary['previous_champion_score']} on these rooms)"
    )


def finish(summary: dict, run: FlowRun) -> dict:
    """Complete the summary and publish the Prefect artifacts (a per-room table and a markdown summary)."""
    progress, ingested, uri, work = run.progress, run.ingested, run.uri, run.work
    rooms = list(ingested) + [room for room in progress.failed_rooms if room not in ingested]
    rejected = {room: rejected_frames(run.tables, room) for room in rooms}
    summary.update(
        stages={stage: asdict(counts) for stage, counts in progress.stages.items()},
        failed_rooms=[{"room": room, "reason": reason} for room, reason in progress.failed_rooms.items()],
        failed_tasks=progress.failed_tasks,
        rejected=[entry for entries in rejected.values() for entry in entries],
        tracking_uri=uri,
        workdir=str(work),
        tables=run.tables,
    )
    room_rows = [
        {
            "room": room,
            "status": "failed" if room in progress.failed_rooms else "ok",
            "frames": len(ingested[room].frames) if room in ingested else 0,
            "rejected_frames": len(rejected[room]),
            "reason": progress.failed_rooms.get(room, ""),
            "computed": ", ".join(progress.computed_rooms.get(room, [])),
            "stamp": run.stamps.get(room, ""),
        }
        for room in rooms
    ]
    create_table_artifact(key="adapt-rooms", table=room_rows, description="Rooms of this adaptation run")
    stage_lines = "\n".join(
        f"| {stage} | {c['computed']} | {c['cached']} | {c['failed']} |" for stage, c in summary["stages"].items()
    )
    create_markdown_artifact(
        key="adapt-summary",
        markdown=(
            f"# Adaptation\n\nMLflow run {tracking.run_link(uri, summary['experiment_id'], summary['run_id'])},"
            f" selected epoch {summary['selected_epoch']}, selection score ({summary['selection']})"
            f" {summary['selection_score']}, H_MLC {summary['h_mlc']}, registered version"
            f" {summary['registered_version']}, champion {summary['champion_version']}{champion_note(summary)}.\n\n|"
            f" stage | computed | cached | failed |\n|---|---:|---:|---:|\n{stage_lines}\n"
            + picture_lines(summary, work)
        ),
    )
    return summary
