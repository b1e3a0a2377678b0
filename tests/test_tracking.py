"""The registry rules of architecture section 9, on a real (embedded) MLflow store."""

from pathlib import Path

import pytest

from flows import tracking

pytestmark = pytest.mark.slow


@pytest.fixture()
def store(tmp_path):
    uri = tracking.tracking_uri(tmp_path)
    experiment = tracking.experiment_id(uri, tmp_path)
    return uri, experiment


def checkpoint(tmp_path: Path, name: str) -> Path:
    path = tmp_path / f"{name}.pth"
    path.write_bytes(name.encode() * 100)
    return path


def test_champion_moves_only_for_a_lower_selection_score_and_candidate_is_the_newest(store, tmp_path):
    uri, experiment = store
    client = tracking.client(uri)
    run = client.create_run(experiment).info.run_id

    first = tracking.register_winner(
        uri, run, checkpoint(tmp_path, "a"), {}, "scale_free", selection_score=10.0, champion_score=None
    )
    assert (first.registered_version, first.champion_version, first.champion_moved) == ("1", "1", True)

    worse = tracking.register_winner(
        uri, run, checkpoint(tmp_path, "b"), {}, "scale_free", selection_score=11.0, champion_score=10.0
    )
    assert (worse.registered_version, worse.champion_version, worse.champion_moved) == ("2", "1", False)
    assert str(client.get_model_version_by_alias(tracking.MODEL_NAME, tracking.CANDIDATE).version) == "2"

    equal = tracking.register_winner(
        uri, run, checkpoint(tmp_path, "c"), {}, "scale_free", selection_score=10.0, champion_score=10.0
    )
    assert equal.champion_version == "1"

    better = tracking.register_winner(
        uri, run, checkpoint(tmp_path, "d"), {}, "scale_free", selection_score=9.5, champion_score=10.0
    )
    assert (better.registered_version, better.champion_version) == ("4", "4")
    assert tracking.champion_version(uri) == "4"
    tags = client.get_model_version(tracking.MODEL_NAME, "4").tags
    assert tags["selection"] == "scale_free" and float(tags["selection_score"]) == 9.5


def test_the_same_checkpoint_is_registered_once_and_downloads_back(store, tmp_path):
    uri, experiment = store
    run = tracking.client(uri).create_run(experiment).info.run_id
    path = checkpoint(tmp_path, "weights")
    first = tracking.register_winner(
        uri, run, path, {"data_key": "k"}, "scale_free", selection_score=8.0, champion_score=None
    )
    again = tracking.register_winner(
        uri, run, path, {"data_key": "k"}, "scale_free", selection_score=8.0, champion_score=8.0
    )
    assert again.registered_version == first.registered_version == "1"
    for uri_form in ("models:/room-layout@champion", "models:/room-layout/1"):
        fetched = tracking.download_model(uri, uri_form, tmp_path / "download" / uri_form[-1])
        assert fetched.read_bytes() == path.read_bytes()
    with pytest.raises(ValueError, match="name a version"):
        tracking.download_model(uri, "models:/room-layout", tmp_path / "nowhere")


def test_an_interrupted_fine_tune_reopens_its_own_run_and_never_one_of_another_folder(store):
    uri, experiment = store
    key, tags = "fine-tune-key", {"data_dir": "/captures/a", "split": "training"}
    killed = tracking.open_run(uri, experiment, key, "adapt-lr0.0003", tags, "/work/one/runs/x")
    assert tracking.client(uri).get_run(killed).info.status == "RUNNING"  # its process died without closing it
    # Another work directory fine-tunes the same rooms with the same settings: its own folder, its own run.
    beside = tracking.open_run(uri, experiment, key, "adapt-lr0.0003", tags, "/work/two/runs/x")
    assert beside != killed
    resumed = tracking.open_run(uri, experiment, key, "adapt-lr0.0003", tags, "/work/one/runs/x")
    assert resumed == killed
    tracking.client(uri).set_terminated(resumed)
    fresh = tracking.open_run(uri, experiment, key, "adapt-lr0.0003", tags, "/work/one/runs/x")
    assert fresh not in (killed, beside)  # a finished run is never reopened


def test_runs_left_running_by_a_dead_process_are_closed_and_still_resume(store, tmp_path):
    uri, experiment = store
    mine, other = tmp_path / "work", tmp_path / "elsewhere"
    left = tracking.open_run(uri, experiment, "key", "adapt-lr0.0003", {}, str(mine / "runs" / "a"))
    theirs = tracking.open_run(uri, experiment, "key", "adapt-lr0.0003", {}, str(other / "runs" / "a"))
    assert tracking.close_abandoned_runs(uri, experiment, mine) == [left]
    assert tracking.client(uri).get_run(left).info.status == "KILLED"
    assert tracking.client(uri).get_run(theirs).info.status == "RUNNING"  # another work directory's: not ours to close
    assert tracking.open_run(uri, experiment, "key", "adapt-lr0.0003", {}, str(mine / "runs" / "a")) == left
