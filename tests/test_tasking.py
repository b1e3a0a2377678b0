"""The per-room semantics of a per-room stage, without a Prefect server: inside one task
(flows.tasking.each_room, with real Parquet partitions) a room whose rows carry its key is reused,
the others are computed, a room that breaks a rule of the format is set aside with its reason, and
any other error fails the chunk; across the tasks (flows.tasking.with_fall_back) a failed chunk runs
again room by room. tests/test_flow.py runs both through Prefect."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from flows.records import RoomInputs
from flows.tasking import RoomJob, RoomOutcome, carries_key, chunk_label, each_room, reuse_partition, with_fall_back
from mlc.scenes.files import InvalidInput
from mlc.tables import partition_path, write_partition

TABLE = "boundaries"


def test_a_chunk_reuses_the_rooms_whose_rows_carry_their_key_and_computes_the_others(tmp_path):
    tables = str(tmp_path / "tables")
    write_partition(tmp_path / "tables", TABLE, "kept", pa.table({"x": [1]}), provenance=("key-kept",))
    write_partition(tmp_path / "tables", TABLE, "stale", pa.table({"x": [1]}), provenance=("key-of-another-run",))
    jobs = [
        RoomJob(room, f"key-{room}", RoomInputs((f"{room}_0", f"{room}_1"))) for room in ("bad", "kept", "new", "stale")
    ]
    computed = []

    def compute(job: RoomJob) -> str:
        if job.room == "bad":
            raise InvalidInput(f"{job.room}/img/0.jpg: not an image")
        computed.append(job.room)
        return f"rows of {job.inputs.frames[-1]}"

    outcomes = each_room(jobs, tables, TABLE, compute, reuse_partition(tables, TABLE))
    assert computed == ["new", "stale"]  # a room whose rows another run wrote is computed again
    assert outcomes["kept"] == RoomOutcome(result=str(partition_path(tmp_path / "tables", TABLE, "kept")), reused=True)
    assert outcomes["new"] == RoomOutcome(result="rows of new_1")
    assert outcomes["stale"] == RoomOutcome(result="rows of stale_1")
    assert outcomes["bad"] == RoomOutcome(error="bad/img/0.jpg: not an image")
    assert chunk_label(jobs) == "bad..stale" and chunk_label(jobs[:1]) == "bad"


def test_an_error_that_is_not_the_rooms_fault_fails_the_whole_chunk(tmp_path):
    """A full disk or a lost server is not a bad room: the task fails, its retries redo the rooms
    not written, and the flow then runs the chunk room by room (tests/test_flow.py)."""

    def compute(job: RoomJob) -> str:
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        each_room(
            [RoomJob("a", "key-a", RoomInputs(("a_0",)))],
            str(tmp_path),
            TABLE,
            compute,
            reuse_partition(str(tmp_path), TABLE),
        )


def jobs_of(*rooms: str) -> list[RoomJob]:
    return [RoomJob(room, f"key-{room}", RoomInputs((f"{room}_0",))) for room in rooms]


def test_a_failed_chunk_runs_again_room_by_room_so_that_only_the_guilty_room_is_set_aside():
    batches = []

    def run(chunks: list[list[RoomJob]]):
        """Tasks of the chunks: one with room b fails (b's fault), so does the chunk of room d alone."""
        batches.append([[job.room for job in chunk] for chunk in chunks])
        outcomes, failed = {}, []
        for chunk in chunks:
            if guilty := [job.room for job in chunk if job.room in ("b", "d")]:
                failed.append((chunk, f"{guilty[0]} broke the task"))
            else:
                outcomes |= {job.room: RoomOutcome(result=job.room, reused=job.room in ("a", "e")) for job in chunk}
        return outcomes, failed

    a, b, c, d, e = jobs_of("a", "b", "c", "d", "e")
    outcomes, failed = with_fall_back([[a, b, c], [d], [e]], {"a", "c"}, run)
    assert batches == [[["a", "b", "c"], ["d"], ["e"]], [["a"], ["b"], ["c"]]]  # a chunk of one is not run again
    assert failed == {"b": "b broke the task", "d": "d broke the task"}
    # a was stale when the stage began: rows it reuses now were written by this stage's first try.
    assert outcomes == {
        "a": RoomOutcome(result="a"),
        "c": RoomOutcome(result="c"),
        "e": RoomOutcome(result="e", reused=True),
    }


def test_a_room_is_stale_when_its_rows_are_missing_or_carry_another_key(tmp_path):
    tables = str(tmp_path / "tables")
    kept, replaced, missing = jobs_of("kept", "replaced", "missing")
    write_partition(tmp_path / "tables", TABLE, "kept", pa.table({"x": [1]}), provenance=("key-kept", "other"))
    write_partition(tmp_path / "tables", TABLE, "replaced", pa.table({"x": [1]}), provenance=("key-kept",))
    assert [carries_key(tables, TABLE, job) for job in (kept, replaced, missing)] == [True, False, False]


def test_a_room_scaled_under_checkpoint_a_then_b_gets_a_s_scale_back_under_a(tmp_path, monkeypatch):
    """Keys of the scale stage accumulate in a room's ``frames`` provenance (A, then B): reusing A must answer
    with A's scale, not the last one written (B's)."""
    from prefect.logging import disable_run_logger

    from flows import room_stages
    from flows.records import StageInputs
    from mlc.scale import ScaleEstimate
    from mlc.scenes.mvl import load_room
    from mlc.synth.generate import SynthConfig, generate_dataset
    from mlc.tables import boundaries_table, frames_table, read_partition

    generate_dataset(tmp_path / "data", SynthConfig(rooms=1, views=2, height=32))
    scenes = json.loads((tmp_path / "data" / "scene_list__training.json").read_text())
    ((room, names),) = scenes.items()
    loaded, _ = load_room(tmp_path / "data", "training", room, names, {name: room for name in names})
    tables = tmp_path / "tables"
    write_partition(tables, "frames", room, frames_table(room, list(loaded.frames), [], {}, scale=None), ("ingest",))
    write_partition(tables, "boundaries", room, boundaries_table(room, names, np.zeros((2, 2, 64)), "sha"))
    recovered = {"A": 1.25, "B": 0.8}
    checkpoint = "A"
    monkeypatch.setattr(
        room_stages, "recover_scale", lambda *_: ScaleEstimate(recovered[checkpoint], "ok", "", np.ones(1), np.ones(1))
    )
    inputs = StageInputs(str(tmp_path / "data"), "training")
    with disable_run_logger():
        for checkpoint in ("A", "B"):
            room_stages.scale_room(inputs, str(tables), RoomJob(room, f"scale-{checkpoint}", RoomInputs(tuple(names))))
    again = room_stages.reuse_scale(str(tables), RoomJob(room, "scale-A", RoomInputs(tuple(names))))
    assert again == RoomOutcome(result=1.25, reused=True)
    assert set(read_partition(tables, "frames", room).column("scale").to_pylist()) == {1.25}
    assert room_stages.reuse_scale(str(tables), RoomJob(room, "scale-B", RoomInputs(tuple(names)))).result == 0.8
