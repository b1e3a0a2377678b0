"""Noticing new rooms: the Prefect flow ``watch`` lists a capture folder and emits one event per
room that is new or changed, and the deployment ``adapt/on-arrival`` (``infra/prefect.yaml``) runs
``adapt`` on that folder when they come (docs/scheduling.md).

A room counts as arrived when the split's scene list names it and every frame it lists has its
image and its geometry on disk (a room still being copied waits for the next look). Each room is
known by its stamp (:func:`mlc.scenes.fingerprints.room_stamp`: its files' sizes and times), and two
records per folder and split live in its folder of the work directory (:func:`flows.keys.capture_folder`):

- ``announced``: the stamp each room was last announced with, and when, written after the events
  went out (a watcher killed in between announces them again: a duplicate event costs nothing, as
  the triggered run lists the folder itself and its stages are cached);
- ``adapted``: the stamp each room had when a run that included it completed
  (:func:`record_adapted`, written by the flow ``adapt``), or was set aside by validation.

A room is announced when its stamp is neither adapted nor announced, or announced more than
``announce_again_after`` seconds ago without a run completing on it (a run that failed or was
killed): frames added later, an image replaced or a half-copied image finished make a new stamp,
so the room is announced again. The trigger debounces: a burst of arrivals makes one run
(``within`` and ``schedule_after``), and runs over one work directory take turns
(:mod:`flows.work_turns`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from prefect import flow, get_run_logger
from prefect.events import emit_event

from flows.keys import capture_folder, capture_key
from mlc.atomic import write_text_atomic
from mlc.scenes.fingerprints import room_stamp
from mlc.scenes.mvl import IMAGE_SUFFIXES, DataDirError, read_scene_list

ARRIVED = "mlc.room.arrived"
RESOURCE_PREFIX = "mlc.captures."
ANNOUNCE_AGAIN_AFTER_S = 3600.0  # longer than a run and its wait in the queue: sooner only repeats the event
ANNOUNCE_AGAIN_AFTER_VARIABLE = "MLC_ANNOUNCE_AGAIN_AFTER_S"  # the worker's setting, when the flow is not given one


def capture_resource(data_dir: Path, split: str) -> dict[str, str]:
    """The Prefect resource of one capture folder's split: what the events name and the trigger keys its runs on."""
    return {
        "prefect.resource.id": f"{RESOURCE_PREFIX}{capture_key(data_dir, split)}",
        "prefect.resource.name": data_dir.name,
        "mlc.data_dir": str(data_dir),
        "mlc.split": split,
    }


def record_path(workdir: Path, data_dir: Path, split: str, kind: str) -> Path:
    """``<kind>.json`` (``announced`` or ``adapted``) in the capture's folder of the work directory
    (:func:`flows.keys.capture_folder`)."""
    return capture_folder(workdir, data_dir, split) / f"{kind}.json"


def read_record(path: Path) -> dict[str, dict]:
    """The rooms of a record, ``{room: {"stamp": ..., ...}}``; empty when it does not exist yet."""
    return json.loads(path.read_text())["rooms"] if path.is_file() else {}


def write_record(path: Path, data_dir: Path, split: str, rooms: dict[str, dict]) -> None:
    write_text_atomic(
        path, json.dumps({"data_dir": str(data_dir), "split": split, "rooms": rooms}, indent=1, sort_keys=True) + "\n"
    )


def record_adapted(workdir: Path, data_dir: Path, split: str, outcomes: dict[str, dict]) -> None:
    """Mark rooms done for the watcher: ``{room: {"stamp": the stamp the run read, "status": ..., ...}}``, merged
    into the folder's ``adapted`` record."""
    path = record_path(workdir, data_dir, split, "adapted")
    write_record(path, data_dir, split, read_record(path) | outcomes)


def complete_rooms(data_dir: Path, split: str) -> dict[str, list[str]]:
    """The rooms of the scene list whose every listed frame has an image and a geometry file, with their frames."""
    complete = {}
    for room, names in read_scene_list(data_dir, split).items():
        if (
            isinstance(names, list)
            and names
            and all(isinstance(name, str) and frame_files_present(data_dir, name) for name in names)
        ):
            complete[room] = names
    return complete


def frame_files_present(data_dir: Path, name: str) -> bool:
    return (data_dir / "geometry_info" / f"{name}.json").is_file() and any(
        (data_dir / "img" / f"{name}{suffix}").is_file() for suffix in IMAGE_SUFFIXES
    )


def rooms_to_announce(
    stamps: dict[str, str], announced: dict[str, dict], adapted: dict[str, dict], now: float, again_after: float
) -> list[str]:
    """The rooms whose stamp no completed run has read, and that were not announced with it in the last
    ``again_after`` seconds."""
    return sorted(
        room
        for room, stamp in stamps.items()
        if adapted.get(room, {}).get("stamp") != stamp
        and not (announced.get(room, {}).get("stamp") == stamp and now - announced[room]["at"] < again_after)
    )


@flow(name="watch", log_prints=True)
def watch(
    data_dir: str, split: str = "training", workdir: str = ".mlc", announce_again_after: float | None = None
) -> dict:
    """Emit ``mlc.room.arrived`` for every complete room of ``data_dir`` that is new or changed since a run read it;
    return the rooms announced. ``announce_again_after`` (seconds): when a room announced without a run completing on
    it is announced again; default ``MLC_ANNOUNCE_AGAIN_AFTER_S`` of the worker's environment, else an hour."""
    if announce_again_after is None:
        announce_again_after = float(os.environ.get(ANNOUNCE_AGAIN_AFTER_VARIABLE, ANNOUNCE_AGAIN_AFTER_S))
    folder = Path(data_dir).resolve()
    work = Path(workdir).expanduser().resolve()
    resource = capture_resource(folder, split)
    try:
        rooms = complete_rooms(folder, split)
    except DataDirError as error:  # nothing captured yet: the next look may find rooms
        get_run_logger().warning("nothing to watch yet: %s", error)
        return {"data_dir": str(folder), "split": split, "rooms": 0, "new_rooms": []}
    stamps = {room: room_stamp(folder, names) for room, names in rooms.items()}
    announced_path = record_path(work, folder, split, "announced")
    announced = read_record(announced_path)
    now = time.time()
    new = rooms_to_announce(
        stamps, announced, read_record(record_path(work, folder, split, "adapted")), now, announce_again_after
    )
    for room in new:
        emit_event(
            event=ARRIVED,
            resource={**resource, "mlc.room": room},
            payload={"frames": len(rooms[room]), "stamp": stamps[room]},
        )
    if new:
        write_record(
            announced_path, folder, split, announced | {room: {"stamp": stamps[room], "at": now} for room in new}
        )
    get_run_logger().info(
        "%s (%s): %d rooms, %d to adapt%s", folder, split, len(rooms), len(new), f": {', '.join(new)}" if new else ""
    )
    return {"data_dir": str(folder), "split": split, "rooms": len(rooms), "new_rooms": new}
