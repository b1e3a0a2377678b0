"""The flow's cache across runs, folders and code (architecture section 8): capture folders that share room names
never share rows, a table changed behind the cache is written again, a library change recomputes exactly the
stages that can run it, and the winner's predictions are made once."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_flow import TINY, computed, rooms_of, run

from mlc.synth.generate import SynthConfig, generate_dataset

pytestmark = pytest.mark.slow


def test_two_capture_folders_with_the_same_room_names_share_a_work_directory_without_sharing_rows(harness, tmp_path):
    import cv2

    from mlc.tables import read_partition

    site_a, site_b, work = tmp_path / "site-a", tmp_path / "site-b", tmp_path / "work"
    generate_dataset(site_a, SynthConfig(rooms=1, seed=3, **TINY))
    shutil.copytree(site_a, site_b)
    for image in (site_b / "img").glob("*"):  # the same room names, other pictures
        cv2.imwrite(str(image), cv2.flip(cv2.imread(str(image)), 1))
    (room,) = rooms_of(site_a)

    first_a, first_b = run(site_a, work), run(site_b, work)
    assert computed(first_b)["ingest"] == 1 and first_a["tables"] != first_b["tables"]
    a_rows = read_partition(Path(first_a["tables"]), "frames", room).to_pydict()
    b_rows = read_partition(Path(first_b["tables"]), "frames", room).to_pydict()
    assert a_rows["img_sha256"] != b_rows["img_sha256"] and all(str(site_a) in path for path in a_rows["img_path"])
    # Site A's rows were left alone by site B's run: A's next run is answered from its own tables.
    again = run(site_a, work)
    assert {stage: c["computed"] for stage, c in again["stages"].items() if stage != "register"} == dict.fromkeys(
        ("ingest", "align", "infer", "pseudo_labels", "fine_tune", "score", "layouts"), 0
    )
    assert (
        Path(first_a["floor_plan"]["floor_plan_geojson"]).parent
        != Path(first_b["floor_plan"]["floor_plan_geojson"]).parent
    )


def test_a_table_replaced_or_removed_behind_the_cache_is_written_again(harness, tmp_path):
    from mlc.tables import partition_path, partition_provenance, read_partition, write_partition

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=4, **TINY))
    first = run(data, work)
    room_a, room_b = sorted(rooms_of(data))
    tables = Path(first["tables"])
    pseudo_b = read_partition(tables, "pseudo_labels", room_b)
    partition_path(tables, "boundaries", room_a).unlink()  # removed by hand
    write_partition(
        tables, "pseudo_labels", room_b, pseudo_b.slice(0, 1), provenance=["another run"]
    )  # replaced by another run

    second = run(data, work)
    assert computed(second)["infer"] == 1 and computed(second)["pseudo_labels"] == 1  # those two files, nothing else
    assert second["stages"]["ingest"]["cached"] == 2 and second["stages"]["fine_tune"]["cached"] == 1
    assert read_partition(tables, "boundaries", room_a).num_rows == 3
    assert read_partition(tables, "pseudo_labels", room_b).equals(pseudo_b)  # the same rows as the first run wrote
    assert partition_provenance(tables, "pseudo_labels", room_b) != ("another run",)
    assert second["h_mlc"] == first["h_mlc"]

    # Room b's boundaries broken behind the cache (rows without their arrays, still under the
    # right key) fail its pseudo-labelling with an error that is no validation failure, which
    # fails the task the two rooms share: that task is run again room by room, so room b alone
    # is set aside and room a's pseudo-labels are computed.
    import pyarrow as pa

    write_partition(
        tables,
        "boundaries",
        room_b,
        pa.table({"room": [room_b]}),
        provenance=partition_provenance(tables, "boundaries", room_b),
    )
    for room in (room_a, room_b):
        partition_path(tables, "pseudo_labels", room).unlink()
    third = run(data, work)
    assert third["stages"]["pseudo_labels"] == {"computed": 1, "cached": 0, "failed": 1}
    assert [entry["room"] for entry in third["failed_rooms"]] == [room_b] and "pseudo_labels: " in third[
        "failed_rooms"
    ][0]["reason"]
    assert (
        read_partition(tables, "pseudo_labels", room_a).num_rows == 3
        and not partition_path(tables, "pseudo_labels", room_b).exists()
    )


def test_a_library_change_recomputes_the_stages_that_run_it_and_no_other(harness, prefect_api, tmp_path):
    """A run here, then the library and the flows copied and one function of the library changed:
    in the copy, the stages whose code can run it compute again, the others come from the cache
    (flows.code; the keys name modules, not files, so the copy's unchanged code keys as ours)."""
    from flows.adapt import run_adapt

    repo = Path(__file__).resolve().parent.parent
    copy = tmp_path / "copy"
    for package in ("mlc", "flows"):  # with __pycache__ and its times: numba finds its compiled kernels
        shutil.copytree(repo / package, copy / package)
    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=8, **TINY))
    first = run_adapt(data_dir=str(data), workdir=str(work), epochs=1)
    selection = copy / "mlc" / "selection.py"
    source = selection.read_text()
    assert "def check_selection(" in source
    selection.write_text(
        source.replace("def check_selection(", "def _library_change() -> None:\n    pass\n\n\ndef check_selection(", 1)
    )
    env = {**os.environ, "PREFECT_API_URL": prefect_api, "PYTHONPATH": str(copy)}
    where = subprocess.run(
        [sys.executable, "-c", "import mlc.selection; print(mlc.selection.__file__)"],
        capture_output=True,
        text=True,
        env=env,
        cwd=copy,
    )
    assert where.stdout.strip() == str(selection)  # the run below uses the copy
    command = [sys.executable, "-m", "flows.cli", "adapt", str(data), "--epochs", "1", "--workdir", str(work), "--json"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env, cwd=copy)
    assert result.returncode == 0, result.stderr[-3000:]
    second = json.loads(result.stdout)
    # mlc.selection is run by the fine-tune (epoch scores) and by scoring, never by ingest, alignment, inference or
    # pseudo-labels.
    assert {
        stage: counts["cached"]
        for stage, counts in second["stages"].items()
        if stage in ("ingest", "align", "infer", "pseudo_labels")
    } == {"ingest": 2, "align": 2, "infer": 2, "pseudo_labels": 2}
    assert computed(second)["fine_tune"] == 1 and computed(second)["score"] == 2
    assert second["selection_score"] == first["selection_score"]  # the change does nothing: the same numbers again


def test_the_winners_layouts_are_read_from_the_predictions_that_scored_it(harness, tmp_path):
    """The fine-tune keeps its selected checkpoint's predictions of every room beside its checkpoints; they are what
    that checkpoint predicts, and the layouts stage reads them instead of predicting again (rows of that model only)."""
    import pandas as pd

    from flows.records import RoomInputs, StageInputs
    from flows.room_stages import layout_rooms
    from flows.tasking import RoomJob
    from mlc.inference import predict_boundaries
    from mlc.models.checkpoints import file_sha256, load_horizonnet
    from mlc.scenes import load_split
    from mlc.tables import boundaries_table, predictions_of, read_partition, write_partition

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=1, seed=5, **TINY))
    summary = run(data, work, align=False)
    (room,) = rooms_of(data)
    scores = pd.read_parquet(Path(summary["tables"]) / "scores")
    chosen = scores[(scores["run_id"] == summary["run_id"]) & (scores["epoch"] == summary["selected_epoch"])]
    (checkpoint,) = {Path(path) for path in chosen["checkpoint"]}
    kept, sha = checkpoint.parent / "tables", file_sha256(checkpoint)
    frames = load_split(data, "training").rooms[room].frames
    names = [frame.name for frame in frames]
    predicted = np.stack(predict_boundaries(load_horizonnet(checkpoint), frames))
    np.testing.assert_allclose(predictions_of(kept, room, names, sha), predicted, atol=1e-5)

    def floor_of_layouts(known: Path, model_sha: str) -> np.ndarray:
        out = tmp_path / f"layouts-{model_sha[:6]}"
        inputs = StageInputs(str(data), "training", str(checkpoint), model_sha, "median", known_boundaries=str(known))
        layout_rooms.fn(inputs, str(out), [RoomJob(room, "key", RoomInputs(tuple(names)))], room, "key")
        rows = read_partition(out, "layouts", room).to_pandas()
        return np.stack(rows[rows["kind"] == "frame"]["phi_floor"].to_numpy())

    shifted = predicted.copy()
    shifted[:, 1] += 0.05  # rows changed by hand: the stage shows whether it read them
    write_partition(kept, "boundaries", room, boundaries_table(room, names, shifted, sha))
    np.testing.assert_allclose(floor_of_layouts(kept, sha), shifted[:, 1], atol=1e-6)
    # Rows that another model wrote are not this model's predictions: it predicts.
    np.testing.assert_allclose(floor_of_layouts(kept, "another model"), predicted[:, 1], atol=1e-5)
