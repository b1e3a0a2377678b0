"""The Prefect flow `adapt` end to end: a real Prefect engine (test harness), real MLflow store, real training."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from flows.watch import read_record, record_path
from mlc.scenes.fingerprints import room_stamp
from mlc.synth.generate import SynthConfig, generate_dataset

if TYPE_CHECKING:
    import pandas as pd

pytestmark = pytest.mark.slow


TINY = dict(domain="target", views=3, height=64, split="training")


def run(data: Path, work: Path, **parameters) -> dict:
    from flows.adapt import run_adapt

    # The recipe these tests' rooms were chosen at, the official one (some need two scores to
    # disagree on them); the default recipe runs in test_mlc_adapt_prints_the_summary_and_loads_the_champion_back.
    return run_adapt(
        data_dir=str(data),
        workdir=str(work),
        **{"epochs": 1, "learning_rates": [5e-5], "aggregate": "median", "loss": "wbc", **parameters},
    )


def computed(summary: dict) -> dict[str, int]:
    return {stage: counts["computed"] for stage, counts in summary["stages"].items()}


def test_reruns_are_cached_and_a_new_room_is_the_only_one_computed(harness, tmp_path):
    from mlflow import MlflowClient

    from flows import tracking

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=0, **TINY))

    first = run(data, work)
    assert computed(first) == {
        "ingest": 2,
        "align": 2,
        "infer": 2,
        "pseudo_labels": 2,
        "fine_tune": 1,
        "score": 2,
        "register": 1,
        "layouts": 2,
    }
    assert first["registered_version"] == "1" and first["champion_version"] == "1" and first["failed_rooms"] == []
    plan = json.loads(Path(first["floor_plan"]["floor_plan_geojson"]).read_text())
    room_features = [feature for feature in plan["features"] if feature["geometry"]["type"] == "Polygon"]
    assert sorted(feature["properties"]["room"] for feature in room_features) == sorted(rooms_of(data))
    assert {feature["properties"]["model"] for feature in room_features} == {"room-layout version 1"}
    assert Path(first["floor_plan"]["building_glb"]).is_file()
    plan_folder = Path(first["floor_plan"]["floor_plan_geojson"]).parent
    assert plan_folder == Path(first["tables"]).parent / "floor_plan"
    coverage = json.loads((plan_folder / "coverage.json").read_text())
    assert coverage["rooms"] == sorted(rooms_of(data)) and coverage["data_key"] == first["data_key"]
    assert coverage["model"] == "room-layout version 1" and (plan_folder).is_symlink()
    adapted = read_record(record_path(work, data.resolve(), "training", "adapted"))
    assert {room: entry["status"] for room, entry in adapted.items()} == dict.fromkeys(rooms_of(data), "adapted")
    scenes = json.loads((data / "scene_list__training.json").read_text())
    assert {room: entry["stamp"] for room, entry in adapted.items()} == {
        room: room_stamp(data, scenes[room]) for room in rooms_of(data)
    }
    published = os.readlink(plan_folder)

    second = run(data, work)
    assert {stage: c["cached"] for stage, c in second["stages"].items() if stage != "register"} == {
        "ingest": 2,
        "align": 2,
        "infer": 2,
        "pseudo_labels": 2,
        "fine_tune": 1,
        "score": 2,
        "layouts": 2,
    }
    assert (
        computed(second)["register"] == 1 and second["registered_version"] == "1" and second["champion_moved"] is False
    )
    assert os.readlink(plan_folder) == published  # the same layouts: the plan is not written again

    generate_dataset(data, SynthConfig(rooms=1, seed=7, **TINY))
    third = run(data, work)
    assert computed(third) == {
        "ingest": 1,
        "align": 1,
        "infer": 1,
        "pseudo_labels": 1,
        "fine_tune": 1,
        "score": 3,
        "register": 1,
        "layouts": 3,
    }  # a new winner lays out every room
    features = json.loads(Path(third["floor_plan"]["floor_plan_geojson"]).read_text())["features"]
    assert sum(feature["geometry"]["type"] == "Polygon" for feature in features) == 3
    assert json.loads((plan_folder / "coverage.json").read_text())["rooms"] == sorted(rooms_of(data))
    assert os.readlink(plan_folder) != published
    assert {stage: c["cached"] for stage, c in third["stages"].items()}["ingest"] == 2

    # champion moves only for a lower selection score on the same rooms: version 1 was re-scored on these three rooms.
    client = MlflowClient(tracking_uri=third["tracking_uri"], registry_uri=third["tracking_uri"])
    newest = client.get_model_version(tracking.MODEL_NAME, third["registered_version"])
    assert client.get_model_version_by_alias(tracking.MODEL_NAME, tracking.CANDIDATE).version == newest.version
    assert third["champion_version"] == (str(newest.version) if third["champion_moved"] else "1")

    run_record = client.get_run(third["run_id"])
    assert run_record.data.params["lr"] == "5e-05"
    assert [m.step for m in client.get_metric_history(third["run_id"], "h_mlc")] == [0, 1]
    assert [m.step for m in client.get_metric_history(third["run_id"], "gt_iou_2d")] == [
        0,
        1,
    ]  # synthetic rooms have labels
    assert len(client.get_metric_history(first["run_id"], "gt_iou_2d")) == 2  # the cached re-run logged nothing twice
    assert float(newest.tags["h_mlc"]) == pytest.approx(third["h_mlc"])

    # The pictures of the first three rooms (sorted by name) are artifacts of the winner's run.
    kinds = ("density", "overlay", "outlines", "h_mlc")
    pictured = sorted(rooms_of(data))[:3]
    expected = sorted(f"pictures/{room}_{kind}.png" for room in pictured for kind in kinds)
    assert sorted(third["pictures"]) == expected
    artifacts = sorted(a.path for a in client.list_artifacts(third["run_id"], "pictures"))
    assert artifacts == expected
    local = Path(client.download_artifacts(third["run_id"], expected[0], str(tmp_path / "downloaded")))
    assert local.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    assert first["pictures"] and second["pictures"] == first["pictures"]  # the cached re-run draws nothing new


def rooms_of(data: Path) -> list[str]:
    return [room for room in json.loads((data / "scene_list__training.json").read_text()) if not room.startswith("_")]


def test_bad_rooms_are_reported_and_set_aside(harness, tmp_path):
    data, work = tmp_path / "data", tmp_path / "work"
    scenes = generate_dataset(data, SynthConfig(rooms=3, seed=1, **TINY))
    good, short, broken = scenes
    next((data / "img").glob(f"{scenes[broken][0]}.*")).write_bytes(b"not an image")
    for name in scenes[short][1:]:
        (data / "geometry_info" / f"{name}.json").unlink()

    summary = run(data, work)
    failed = {entry["room"]: entry["reason"] for entry in summary["failed_rooms"]}
    assert set(failed) == {short} and "at least 2" in failed[short]
    assert summary["stages"]["ingest"] == {"computed": 2, "cached": 0, "failed": 1}
    assert summary["registered_version"] == "1"
    rejected = {entry["frame"]: entry for entry in summary["rejected"]}
    assert scenes[broken][0] in rejected and rejected[scenes[broken][0]]["path"].endswith(scenes[broken][0])
    assert all(
        "geometry_info" in rejected[name]["reason"] for name in scenes[short][1:]
    )  # the failed room's frames are listed too

    # The failure is not cached as a success: the room fails again, the others hit the cache.
    again = run(data, work)
    assert again["stages"]["ingest"] == {"computed": 0, "cached": 2, "failed": 1}


def test_no_ground_truth_is_needed_and_the_tables_round_trip(harness, tmp_path):
    import duckdb
    import pandas as pd
    import pyarrow as pa

    from mlc.tables import read_table, vector_column

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=2, **TINY))
    shutil.rmtree(data / "labels")
    summary = run(data, work)
    assert summary["registered_version"] == "1"

    tables = Path(summary["tables"])
    scores = pd.read_parquet(tables / "scores", dtype_backend="pyarrow")
    assert len(scores) == 2 * 2 and scores["iou_2d"].isna().all() and scores["h_mlc"].notna().all()
    boundaries = read_table(tables, "boundaries")
    assert boundaries.schema.field("phi_floor").type == pa.list_(pa.float32(), 64 * 2)
    assert vector_column(boundaries, "phi_floor").shape == (6, 128)
    frames = pd.read_parquet(tables / "frames", dtype_backend="pyarrow")
    assert set(frames.columns) == {
        "room",
        "frame",
        "img_path",
        "img_sha256",
        "height",
        "width",
        "translation",
        "quaternion",
        "cam_h",
        "has_gt",
        "status",
        "reason",
        "scale",
    }  # scale: issue 9
    assert not frames["has_gt"].any() and (frames["status"] == "valid").all()
    pseudo = duckdb.sql(
        "SELECT room, frame, phi_floor, std_floor, support_floor FROM"
        f" read_parquet('{tables}/pseudo_labels/*/*.parquet')"
    ).fetchnumpy()
    assert len(pseudo["frame"]) == 6
    counts = duckdb.sql(
        f"SELECT room, count(*) AS n FROM read_parquet('{tables}/boundaries/*/*.parquet') GROUP BY room"
    ).fetchall()
    assert sorted(n for _, n in counts) == [3, 3]
    support = np.stack(pseudo["support_floor"])
    assert support.dtype == np.int16 and support.max() >= 2


def test_up_to_scale_poses_get_their_scale_recovered_cached_and_recorded(harness, tmp_path):
    from mlc.tables import read_partition

    pose_scale = 3.7
    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(domain="source", rooms=2, views=6, height=128, seed=3, pose_scale=pose_scale))
    # A third room whose cameras all stand at one place: its scale cannot be recovered.
    generate_dataset(data, SynthConfig(domain="source", rooms=1, views=3, height=64, seed=9, pose_scale=pose_scale))
    still = sorted((data / "geometry_info").glob("source-training-s9_*.json"))
    first_position = json.loads(still[0].read_text())["translation"]
    for path in still:
        info = json.loads(path.read_text())
        path.write_text(json.dumps({**info, "translation": first_position}))

    summary = run(data, work)  # the scene list declares up-to-scale poses (the generator wrote it)
    assert summary["stages"]["scale"] == {"computed": 2, "cached": 0, "failed": 1}
    assert summary["failed_rooms"] == [
        {
            "room": "source-training-s9_0_room0",
            "reason": "scale: unscalable: the cameras stand at one place: the scale has no effect",
        }
    ]
    assert summary["registered_version"] == "1" and summary["stages"]["fine_tune"]["computed"] == 1
    recovered = {room: s for room, s in summary["scales"].items() if s is not None}
    assert len(recovered) == 2 and summary["scales"]["source-training-s9_0_room0"] is None
    for room, scale in recovered.items():
        assert 1 / scale == pytest.approx(pose_scale, rel=0.05)
        rows = read_partition(Path(summary["tables"]), "frames", room).to_pydict()
        assert rows["scale"] == [scale] * 6  # recorded for every frame
    # The unscalable room's frames keep a null scale.
    assert set(
        read_partition(Path(summary["tables"]), "frames", "source-training-s9_0_room0").to_pydict()["scale"]
    ) == {None}

    again = run(data, work)
    assert again["stages"]["scale"]["cached"] == 2 and again["stages"]["fine_tune"]["cached"] == 1
    # Declared metric, the same rooms are not scaled (and the fine-tune differs).
    metric = run(data, work, poses="metric")
    assert "scale" not in metric["stages"] and "scales" not in metric and metric["stages"]["fine_tune"]["computed"] == 1


def test_mlc_adapt_prints_the_summary_and_loads_the_champion_back(prefect_api, tmp_path):
    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=3, **TINY))
    command = [sys.executable, "-m", "flows.cli", "adapt", str(data), "--epochs", "1", "--workdir", str(work), "--json"]
    env = {**os.environ, "PREFECT_API_URL": prefect_api}
    first = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    summary = json.loads(first.stdout)
    assert set(summary) >= {"run_id", "selected_epoch", "h_mlc", "registered_version", "champion_version", "stages"}
    assert set(summary["stages"]) == {
        "ingest",
        "align",
        "infer",
        "pseudo_labels",
        "fine_tune",
        "score",
        "register",
        "layouts",
    }
    assert summary["lr"] == 3e-4 and summary["stages"]["fine_tune"]["computed"] == 1  # the measured default rate
    from mlflow import MlflowClient

    params = MlflowClient(tracking_uri=summary["tracking_uri"]).get_run(summary["run_id"]).data.params
    assert (params["aggregate"], params["loss"], float(params["lr"])) == ("mode", "l1", 3e-4)  # ... and recipe
    assert float(params["anchor_decay"]) == 0  # free by default

    again = subprocess.run(
        command + ["--checkpoint", "models:/room-layout@champion", "--anchor-decay", "20"],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    resumed = json.loads(again.stdout)
    anchored = MlflowClient(tracking_uri=resumed["tracking_uri"]).get_run(resumed["run_id"]).data.params
    assert float(anchored["anchor_decay"]) == 20  # the option reaches the fine-tune
    assert resumed["stages"]["infer"]["computed"] == 2  # another checkpoint: boundaries are computed again
    # Its epoch 0 is the champion itself, so the champion moves only to a strictly better epoch.
    assert resumed["previous_champion_score"] == pytest.approx(summary["selection_score"], abs=1e-9)
    moved = resumed["selection_score"] < resumed["previous_champion_score"]
    assert resumed["champion_moved"] is moved
    assert resumed["champion_version"] == (resumed["registered_version"] if moved else "1")


def epoch_scores(tables: Path, run_id: str | None) -> pd.DataFrame:
    """Per epoch of one run (of every run, by learning rate and epoch, for None), the mean over rooms
    of the official H_MLC and the selection score (``scores`` table)."""
    import pandas as pd

    scores = pd.read_parquet(tables / "scores")
    rows = scores[scores["kind"] == "checkpoint"]
    if run_id is not None:
        return rows[rows["run_id"] == run_id].groupby("epoch")[["h_mlc", "selection_score"]].mean()
    rows = rows.assign(lr=[checkpoint.split("/runs/")[1].split("/")[0] for checkpoint in rows["checkpoint"]])
    return rows.groupby(["lr", "epoch"])[["h_mlc", "selection_score"]].mean()


def test_the_configured_selection_score_picks_the_epoch_the_version_and_the_champion(harness, tmp_path):
    """On these rooms the official H_MLC and the scale-free score disagree on the best epoch; the
    run, the registered version and the champion follow the configured score, both ways."""
    from mlflow import MlflowClient

    from flows import tracking
    from mlc.models.checkpoints import file_sha256

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=1, **TINY))
    scale_free = run(data, work, epochs=3, selection="scale_free")
    per_epoch = epoch_scores(Path(scale_free["tables"]), scale_free["run_id"])
    assert list(per_epoch.index) == [0, 1, 2, 3]
    by_official, by_scale_free = int(per_epoch["h_mlc"].idxmin()), int(per_epoch["selection_score"].idxmin())
    assert by_official != by_scale_free, "precondition: on these rooms the two scores pick different epochs"
    assert scale_free["selection"] == "scale_free" and scale_free["selected_epoch"] == by_scale_free
    assert scale_free["selection_score"] == pytest.approx(per_epoch["selection_score"].min())
    assert scale_free["h_mlc"] == pytest.approx(per_epoch["h_mlc"][by_scale_free])  # h_mlc stays the official value

    client = MlflowClient(tracking_uri=scale_free["tracking_uri"], registry_uri=scale_free["tracking_uri"])
    version = client.get_model_version(tracking.MODEL_NAME, scale_free["registered_version"])
    checkpoints = sorted((work / "runs").glob("*/epoch_*.pth"))
    picked = next(path for path in checkpoints if path.name == f"epoch_{by_scale_free:03d}.pth")
    assert version.tags["checkpoint_sha256"] == file_sha256(picked) and version.tags["selection"] == "scale_free"
    assert scale_free["champion_version"] == str(version.version)
    assert [m.step for m in client.get_metric_history(scale_free["run_id"], "selection_score")] == [0, 1, 2, 3]

    # The official score on the same rooms: its own pick, and the champion (scored again by the
    # official H_MLC, since it was chosen by another score) moves to it.
    official = run(data, work, epochs=3, selection="official")
    assert official["selected_epoch"] == by_official and official["selection_score"] == pytest.approx(official["h_mlc"])
    assert official["champion_moved"] is True and official["champion_version"] == official["registered_version"] != str(
        version.version
    )


def test_pseudo_label_metrics_are_scored_only_where_labels_exist_and_never_select(harness, tmp_path):
    import pandas as pd

    from mlc.scenes import load_split
    from mlc.selection import vote_spread
    from mlc.tables import boundary_columns, read_partition

    labelled, unlabelled = tmp_path / "labelled", tmp_path / "unlabelled"
    generate_dataset(labelled, SynthConfig(rooms=2, seed=5, **TINY))
    shutil.copytree(labelled, unlabelled)
    shutil.rmtree(unlabelled / "labels")
    # Ray-cast pseudo-labels, so that this run also carries the other consensus through the flow.
    with_labels = run(labelled, tmp_path / "work-labelled", aggregate="ray_casting")
    without = run(unlabelled, tmp_path / "work-unlabelled", aggregate="ray_casting")

    scores = pd.read_parquet(Path(with_labels["tables"]) / "scores")
    assert set(scores["kind"]) == {"checkpoint", "pseudo_labels:ray_casting"}
    pseudo_rows = scores[scores["kind"] == "pseudo_labels:ray_casting"]
    assert sorted(pseudo_rows["room"]) == sorted(rooms_of(labelled)) and pseudo_rows["run_id"].isna().all()
    rooms = load_split(labelled, "training").rooms
    tables, unlabelled_tables = Path(with_labels["tables"]), Path(without["tables"])
    for row in pseudo_rows.itertuples():
        assert 0 < row.iou_2d <= 1
        phi = boundary_columns(read_partition(tables, "pseudo_labels", row.room), "phi")
        # Made without the labels: the run that had none made the same pseudo-labels.
        np.testing.assert_allclose(
            phi, boundary_columns(read_partition(unlabelled_tables, "pseudo_labels", row.room), "phi"), atol=1e-6
        )
        # One consensus of the room's views: they agree with each other better than the predictions they came from.
        predicted = boundary_columns(read_partition(tables, "boundaries", row.room), "phi")
        room = rooms[row.room]
        assert vote_spread(phi, room.poses, room.cam_h) < vote_spread(predicted, room.poses, room.cam_h)
    unlabelled_scores = pd.read_parquet(Path(without["tables"]) / "scores")
    assert (unlabelled_scores["kind"] == "checkpoint").all() and unlabelled_scores["iou_2d"].isna().all()

    # The labels change nothing upstream of scoring: the same selection, the same scores.
    assert (
        with_labels["selected_epoch"] == without["selected_epoch"]
        and with_labels["selection_score"] == without["selection_score"]
    )
    checkpoint_rows = scores[scores["kind"] == "checkpoint"].sort_values(["room", "epoch"])
    assert list(checkpoint_rows["selection_score"]) == list(
        unlabelled_scores.sort_values(["room", "epoch"])["selection_score"]
    )


def test_two_rounds_relabel_with_the_selected_checkpoint_and_are_cached_on_rerun(harness, tmp_path):
    from mlflow import MlflowClient

    from mlc.inference import room_predictions
    from mlc.models.checkpoints import SHIPPED_CHECKPOINT, load_horizonnet
    from mlc.pseudo_labels import multiview_pseudo_labels
    from mlc.scenes import load_split
    from mlc.tables import boundary_columns, read_partition
    from mlc.training.self_training import ADAPT_RECIPE
    from mlc.training.tuning import Candidate, tune_without_labels

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=1, **TINY))
    # Not turned upright: the library's tuning below reads the images as they are.
    first = run(data, work, epochs=2, rounds=2, selection="scale_free", align=False)
    assert [r["round"] for r in first["rounds"]] == [1, 2]
    assert computed(first) == {
        "ingest": 2,
        "infer": 4,
        "pseudo_labels": 4,
        "fine_tune": 2,
        "score": 2,
        "register": 1,
        "layouts": 2,
    }
    round1 = first["rounds"][0]
    assert round1["selected_epoch"] > 0  # the precondition of a second round: round 1 chose a new model
    # Round 2 starts from round 1's selected checkpoint: its epoch 0 scores what round 1 selected.
    per_epoch = epoch_scores(Path(first["tables"]), first["rounds"][1]["run_id"])
    assert per_epoch["selection_score"][0] == pytest.approx(round1["selection_score"], abs=1e-9)

    client = MlflowClient(tracking_uri=first["tracking_uri"], registry_uri=first["tracking_uri"])
    parent = Path(client.get_run(first["rounds"][1]["run_id"]).data.params["checkpoint"])
    assert parent.name == f"epoch_{round1['selected_epoch']:03d}.pth"
    rooms = load_split(data, "training").rooms
    predicted = room_predictions(load_horizonnet(parent), rooms)
    for name, room in rooms.items():
        expected = multiview_pseudo_labels(predicted[name], room.poses, room.cam_h).phi
        trained_on = boundary_columns(
            read_partition(Path(first["tables"]).parent / "rounds" / "2" / "tables", "pseudo_labels", name), "phi"
        )
        np.testing.assert_allclose(trained_on, expected, atol=1e-6)
    winner = min(first["rounds"], key=lambda r: r["selection_score"])
    assert first["round"] == winner["round"] and first["selection_score"] == winner["selection_score"]

    # The library's tuning (what the benchmarks run) drives the same rounds on the same rooms: the
    # same rounds, the same score at every epoch, the same pick.
    config = replace(ADAPT_RECIPE, epochs=2, lr=5e-5, aggregate="median", loss="wbc", selection="scale_free")
    tuned = tune_without_labels(
        lambda: load_horizonnet(SHIPPED_CHECKPOINT),
        {name: rooms[name] for name in sorted(rooms)},  # the flow's order, which the batches follow
        [Candidate("lr", config)],
        tmp_path / "library",
        rounds=2,
    )
    assert len(tuned.rounds) == len(first["rounds"])
    for records, flow_round in zip(tuned.rounds, first["rounds"]):
        flow_scores = epoch_scores(Path(first["tables"]), flow_round["run_id"])["selection_score"]
        assert [e.selection_score for e in records["lr"].epochs] == pytest.approx(list(flow_scores), abs=1e-6)
    assert (tuned.best_round, tuned.best_epoch) == (first["round"], first["selected_epoch"])
    version = client.get_model_version("room-layout", first["registered_version"])
    assert version.tags["round"] == str(first["round"])

    again = run(data, work, epochs=2, rounds=2, selection="scale_free", align=False)
    cached = {stage: c["cached"] for stage, c in again["stages"].items()}
    assert cached == {
        "ingest": 2,
        "infer": 4,
        "pseudo_labels": 4,
        "fine_tune": 2,
        "score": 2,
        "register": 0,
        "layouts": 2,
    }
    assert again["rounds"] == first["rounds"] and again["registered_version"] == first["registered_version"]


def test_fine_tunes_run_side_by_side_are_reproducible(harness, tmp_path):
    data = tmp_path / "data"
    generate_dataset(data, SynthConfig(rooms=2, seed=6, **TINY))
    # No warm-up run: the first fine-tune of this process must agree with the second. (The
    # first used to differ: the thread that first ran a numba kernel trained on every core, see mlc.threads.)
    runs = [run(data, tmp_path / f"work{k}", learning_rates=[5e-5, 3e-4]) for k in (1, 2)]
    scores = [epoch_scores(Path(summary["tables"]), None) for summary in runs]
    assert scores[0].equals(scores[1]) and len(scores[0]) == 4  # 2 learning rates x epochs 0-1
    assert runs[0]["selection_score"] == runs[1]["selection_score"] and runs[0]["lr"] == runs[1]["lr"]
