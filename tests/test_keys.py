"""The flow's cache keys (flows/keys.py): stable recipes, and every input they name matters."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from flows import keys

# Each key's arguments: a key must come out the same in every process (a recipe that changed with the interpreter's
# hash seed or the order of a set would miss every user's cache) and change with each of its inputs.
CASES = {
    "ingest_key": ("training", "room0", False, [], "fp"),
    "images_key": ([("f0", "sha0"), ("f1", "sha1")],),
    "poses_key": ([("f0", {"translation": [0, 0, 0]})],),
    "infer_key": ("images", "ckpt"),
    "scale_key": ("scale", "images", "poses", "ckpt"),
    "pseudo_labels_key": ("images", "poses", 1.0, "ckpt", "median"),
    "room_rows_key": ("stage key", "code"),
    "chunk_key": (["a", "b"],),
    "data_key": ([("room0", "images", "poses", 1.0)], "ckpt", "median"),
    "round_key": ("data", 2, "ckpt"),
    "fine_tune_key": ("data", {"epochs": 1, "lr": 5e-05}, "code"),
    "run_folder": ("data", {"epochs": 1, "lr": 5e-05}, "code"),
    "checkpoints_key": (["a", "b"],),
    "score_key": ("files", "checkpoints"),
    "pictures_key": ("data", "checkpoints", "run", "code"),
}


def changed(value: object) -> object:
    """A different value of the same kind."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value * 2 + 1
    if isinstance(value, str):
        return value + "'"
    if isinstance(value, dict):
        return {**value, "changed": True}
    return [*value, ("another", "entry")]


@pytest.mark.parametrize("name", CASES)
def test_a_key_is_stable_and_depends_on_each_of_its_inputs(name):
    key = getattr(keys, name)
    arguments = CASES[name]
    assert key(*(tuple(a) if isinstance(a, list) else a for a in arguments)) == key(*arguments)  # iterables: any kind
    for position in range(len(arguments)):
        other = list(arguments)
        other[position] = changed(other[position])
        assert key(*other) != key(*arguments), (name, position)


def test_every_key_is_the_same_in_another_process():
    program = (
        "import json, sys\nfrom flows import keys\nfrom test_keys import CASES\n"
        "print(json.dumps({name: getattr(keys, name)(*arguments) for name, arguments in CASES.items()}))"
    )
    tests = Path(__file__).resolve().parent
    environment = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": f"{tests.parent}{os.pathsep}{tests}"}
    run = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, env=environment, check=True)
    assert json.loads(run.stdout) == {name: getattr(keys, name)(*arguments) for name, arguments in CASES.items()}


def test_stage_keys_differ_for_the_same_inputs():
    """Two stages reading the same things still get different keys (their names are part of them)."""
    assert keys.pseudo_labels_key("images", "poses", 1.0, "ckpt", "mode") != keys.layouts_key(
        "images", "poses", 1.0, "ckpt", "mode"
    )
    assert keys.fine_tune_key("data", {"lr": 1e-4}, "code") != keys.run_folder("data", {"lr": 1e-4}, "code")


def test_a_stage_code_reaches_the_library_it_can_run_and_no_more():
    """What each stage's code key covers (flows.code): the library modules its task can run,
    the flows functions it calls and the constants it reads; inference cannot run the pseudo-label
    kernels, so a change there leaves it cached."""
    from flows.code import code_sources
    from flows.stages import STAGE

    reach = {
        name: code_sources(STAGE[name].task)
        for name in ("ingest", "infer", "pseudo_labels", "fine_tune", "score", "pictures")
    }
    runs_pseudo_labels = {name for name, sources in reach.items() if "module:mlc.pseudo_labels" in sources}
    assert runs_pseudo_labels == {"pseudo_labels", "fine_tune", "score", "pictures"}
    assert (
        "module:mlc.models.horizonnet" in reach["infer"] and "module:mlc.models.resnet" in reach["infer"]
    )  # imported by what it runs
    assert "module:mlc.losses" in reach["fine_tune"] and "module:mlc.losses" not in reach["infer"]
    assert (
        "flows.room_stages:reload_room" in reach["infer"] and "flows.tasking:each_room" in reach["infer"]
    )  # the flows helpers it calls
    assert "flows.room_stages:ingest_room" in reach["ingest"] and "flows.room_stages.INGEST_NOTE" in reach["ingest"]
    assert "flows.stages.PICTURED_ROOMS" in reach["pictures"]  # a constant, by value
    assert all(f"version:{package}" in sources for sources in reach.values() for package in ("torch", "numpy"))
    assert len({STAGE[name].code for name in reach}) == len(reach)
