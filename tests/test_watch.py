"""What the watcher of a capture folder counts as an arrived room (flows.watch); its events and the trigger run on the
stack (tests/test_stack.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flows.watch import (
    RESOURCE_PREFIX,
    capture_resource,
    complete_rooms,
    read_record,
    record_adapted,
    record_path,
    rooms_to_announce,
)
from mlc.scenes import DataDirError
from mlc.scenes.fingerprints import room_stamp
from mlc.synth.generate import SynthConfig, generate_dataset


def test_a_room_arrives_once_every_frame_it_lists_has_its_image_and_geometry(tmp_path):
    generate_dataset(tmp_path, SynthConfig(rooms=3, views=2, height=32))
    scenes = json.loads((tmp_path / "scene_list__training.json").read_text())
    copied, copying, listed_early = sorted(scenes)
    (tmp_path / "geometry_info" / f"{scenes[copying][1]}.json").unlink()  # still being copied
    next((tmp_path / "img").glob(f"{scenes[listed_early][0]}.*")).unlink()
    assert complete_rooms(tmp_path, "training") == {copied: scenes[copied]}


def test_a_folder_without_a_scene_list_has_nothing_to_watch_yet(tmp_path):
    with pytest.raises(DataDirError):
        complete_rooms(tmp_path / "not-yet", "training")


def test_each_folder_and_split_is_its_own_resource():
    a, b = (
        capture_resource(Path("/captures/site-a"), "training"),
        capture_resource(Path("/captures/site-b"), "training"),
    )
    assert a["prefect.resource.id"].startswith(RESOURCE_PREFIX) and a["prefect.resource.id"] != b["prefect.resource.id"]
    assert capture_resource(Path("/captures/site-a"), "testing")["prefect.resource.id"] != a["prefect.resource.id"]
    assert a == capture_resource(Path("/captures/site-a"), "training") and a["mlc.data_dir"] == "/captures/site-a"


def test_a_room_is_announced_until_a_run_completes_on_it_and_again_when_it_changes(tmp_path):
    data, work = tmp_path / "captures", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, views=2, height=32))
    scenes = json.loads((data / "scene_list__training.json").read_text())
    first, second = sorted(scenes)

    def stamps() -> dict[str, str]:
        return {room: room_stamp(data, names) for room, names in complete_rooms(data, "training").items()}

    adapted = record_path(work, data, "training", "adapted")
    assert rooms_to_announce(stamps(), {}, {}, now=0.0, again_after=60) == [first, second]
    announced = {room: {"stamp": stamp, "at": 0.0} for room, stamp in stamps().items()}
    assert rooms_to_announce(stamps(), announced, {}, now=30.0, again_after=60) == []  # its run may be on its way
    assert rooms_to_announce(stamps(), announced, {}, now=61.0, again_after=60) == [first, second]  # it never came
    record_adapted(work, data, "training", {first: {"stamp": stamps()[first], "status": "adapted"}})
    assert rooms_to_announce(stamps(), announced, read_record(adapted), now=61.0, again_after=60) == [second]

    # An image replaced (a half-copied one finished, say) makes the room new again, without reading the images.
    image = next((data / "img").glob(f"{scenes[first][0]}.*"))
    image.write_bytes(image.read_bytes() + b"rest of the file")
    assert rooms_to_announce(stamps(), announced, read_record(adapted), now=61.0, again_after=60) == [first, second]


def test_frames_added_to_a_room_change_its_stamp(tmp_path):
    generate_dataset(tmp_path, SynthConfig(rooms=1, views=3, height=32))
    ((room, names),) = json.loads((tmp_path / "scene_list__training.json").read_text()).items()
    assert room_stamp(tmp_path, names[:2]) != room_stamp(tmp_path, names)
    assert room_stamp(tmp_path, names) == room_stamp(tmp_path, list(names))
