import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.cli import app

MLC = str(Path(sys.executable).with_name("mlc"))


def test_demo_prints_one_json_object_and_pseudo_labels_help():
    run = CliRunner().invoke(app, ["demo", "--json", "--views", "8", "--width", "256"])
    assert run.exit_code == 0, run.output
    result = json.loads(run.stdout)  # exactly one object: json.loads refuses trailing data
    assert result["frames"] == 8 and result["width"] == 256
    assert result["median_error_deg"]["pseudo_labels"] < result["median_error_deg"]["noisy_model"]
    h = result["h_mlc_bits"]
    assert h["ground_truth"] < h["pseudo_labels"] < h["noisy_model"]
    assert "L-shaped room" in run.stderr


def test_version_and_bad_options():
    from importlib.metadata import version

    from mlc import __version__

    printed = subprocess.run([MLC, "--version"], capture_output=True, text=True, check=True).stdout.strip()
    assert printed == __version__ == version("mlc360")  # the package's metadata reads mlc.__version__
    bad = CliRunner().invoke(app, ["demo", "--views", "1"])
    assert bad.exit_code == 2 and "views" in bad.stderr


def stderr_on_a_terminal(args: list[str]) -> tuple[str, str]:
    """Run ``mlc`` with stderr on a pseudo-terminal; returns (stdout, what the terminal showed)."""
    import fcntl
    import os
    import pty
    import struct
    import termios

    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))  # a zero-size terminal shows no bar
    process = subprocess.Popen(
        [str(Path(sys.executable).parent / "mlc"), *args], stdout=subprocess.PIPE, stderr=follower, text=True
    )
    os.close(follower)
    shown = b""
    while True:
        try:
            chunk = os.read(leader, 65536)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        shown += chunk
    stdout = process.stdout.read()
    assert process.wait(timeout=300) == 0, shown.decode(errors="replace")
    os.close(leader)
    return stdout, shown.decode(errors="replace")


def test_long_steps_show_progress_on_a_terminal_and_stay_silent_under_json(tmp_path):
    data = tmp_path / "data"
    _, shown = stderr_on_a_terminal(
        ["synth", str(data), "--rooms", "2", "--views", "2", "--height", "32", "--split", "testing"]
    )
    assert "synth source" in shown and "4/4" in shown
    _, shown = stderr_on_a_terminal(["evaluate", str(data)])
    assert "evaluate" in shown and "4/4" in shown and "frame" in shown
    stdout, shown = stderr_on_a_terminal(["evaluate", str(data), "--json"])
    assert "4/4" not in shown and json.loads(stdout)["frames"] == 4


def test_json_output_is_strict_json_without_nan():
    from flows.console import finite_or_null

    assert finite_or_null({"iou_2d": float("nan"), "nested": [1.5, float("inf")], "n": 3}) == {
        "iou_2d": None,
        "nested": [1.5, None],
        "n": 3,
    }


def test_adapt_checks_its_arguments_before_anything_starts(tmp_path, monkeypatch):
    """A mistake in ``mlc adapt``'s arguments is one line and exit 2, before a Prefect server or the flow starts."""
    import pytest

    import flows.adapt

    synthesised = CliRunner().invoke(
        app, ["synth", str(tmp_path / "data"), "--rooms", "1", "--views", "2", "--height", "16"]
    )
    assert synthesised.exit_code == 0, synthesised.output
    monkeypatch.setattr(flows.adapt, "run_adapt", lambda *args, **kwargs: pytest.fail("the flow started"))
    (tmp_path / "a-file").write_text("")
    data = str(tmp_path / "data")
    cases = {
        ("/nonexistent",): "not a directory",
        (data, "--split", "nosuchsplit"): "scene_list__nosuchsplit.json",
        (data, "--poses", "exact"): "poses must be one of metric, up-to-scale, got 'exact'",
        (data, "--aggregate", "max"): "aggregate must be one of median, mean, mode, ray_casting, got 'max'",
        (data, "--loss", "l2"): "loss must be one of wbc, l1, got 'l2'",
        (data, "--anchor-decay=-1"): "anchor_decay must be at least 0",
        (data, "--lr", "1e-3", "--lr", "1e-2", "--anchor-decay", "200"): "below 1 / lr (100)",
        (data, "--selection", "best"): "selection score must be one of",
        (data, "--task-runner", "ray"): "task runner must be one of thread, dask, got 'ray'",
        (data, "--workdir", str(tmp_path / "a-file")): "is not usable",
    }
    for arguments, reason in cases.items():
        result = CliRunner().invoke(app, ["adapt", *arguments])
        assert result.exit_code == 2 and result.stdout == "", (arguments, result.output)
        (line,) = result.stderr.strip().splitlines()
        assert line.startswith("error: ") and reason in line, (arguments, line)


def test_adapt_defaults_are_the_library_defaults():
    """The command line writes its defaults out (importing the training code would cost every ``mlc`` call
    seconds of start-up), so this test holds them to the flow's, which read ADAPT_RECIPE (a SelfTrainingConfig)."""
    import inspect

    import typer

    from flows.adapt import adapt
    from mlc.selection import DEFAULT_SELECTION
    from mlc.training.self_training import ADAPT_LEARNING_RATES, ADAPT_RECIPE

    options = {p.name: p.default for p in typer.main.get_command(app).commands["adapt"].params}
    flow = inspect.signature(adapt.fn).parameters
    for name in ("epochs", "batch_size", "aggregate", "split", "rounds", "loss", "anchor_decay", "rooms_per_task"):
        assert options[name] == flow[name].default, name
    for name in ("epochs", "batch_size", "aggregate", "std_floor", "loss", "anchor_decay"):
        assert flow[name].default == getattr(ADAPT_RECIPE, name), name
    assert options["selection"] is None and flow["selection"].default == DEFAULT_SELECTION  # None: the flow's default
    lr = next(p for p in typer.main.get_command(app).commands["adapt"].params if p.name == "lr")
    assert options["lr"] is None and ADAPT_LEARNING_RATES == (3e-4,) and "default 3e-4" in lr.help


def test_runs_starting_at_once_on_one_work_directory_all_find_it_usable(tmp_path):
    """Concurrent runs on one work directory each probe it; none may see another's probe vanish."""
    from concurrent.futures import ThreadPoolExecutor

    from flows.arguments import writable_workdir

    work = tmp_path / "work"
    with ThreadPoolExecutor(8) as pool:
        probed = list(pool.map(lambda _: writable_workdir(str(work)), range(400)))
    assert set(probed) == {work.resolve()} and list(work.iterdir()) == []


def test_predict_writes_the_layouts_the_floor_plan_and_horizonnet_json_and_sets_bad_input_aside(tmp_path):

    from mlc.layouts import read_layouts

    data, out = tmp_path / "data", tmp_path / "out"
    runner = CliRunner()
    assert (
        runner.invoke(
            app, ["synth", str(data), "--rooms", "3", "--views", "3", "--height", "64", "--building"]
        ).exit_code
        == 0
    )
    scenes = json.loads((data / "scene_list__training.json").read_text())
    broken_room, *good_rooms = sorted(scenes)
    next((data / "img").glob(f"{scenes[broken_room][0]}.*")).write_bytes(b"not an image")  # a bad frame ...
    for frame in scenes[broken_room][1:]:
        (data / "geometry_info" / f"{frame}.json").unlink()  # ... and a room left with none
    result = runner.invoke(app, ["predict", str(data), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert sorted(summary["rooms"]) == good_rooms and summary["frames"] == 6 and summary["failed_rooms"] == []
    assert {entry["frame"] for entry in summary["rejected"] if "frame" in entry} == set(scenes[broken_room])
    plan = json.loads(Path(summary["floor_plan_geojson"]).read_text())
    room_features = [f for f in plan["features"] if f["geometry"]["type"] == "Polygon"]
    assert sorted(f["properties"]["room"] for f in room_features) == good_rooms
    assert all(
        f["properties"]["model"] == "horizonnet_cpu_source.pth" and f["properties"]["units"] == "m"
        for f in room_features
    )
    walls = [f for f in plan["features"] if f["geometry"]["type"] == "LineString"]
    assert len(walls) == sum(f["properties"]["corners"] for f in room_features)
    assert Path(summary["building_glb"]).read_bytes()[:4] == b"glTF"
    assert Path(summary["floor_plan_svg"]).read_text().count("<polygon") == 2
    documents = sorted(p.stem for p in (out / "horizonnet").glob("*.json"))
    assert documents == sorted(f for room in good_rooms for f in scenes[room])
    assert set(json.loads((out / "horizonnet" / f"{documents[0]}.json").read_text())) >= {"z0", "z1", "uv"}
    rows = read_layouts(out, good_rooms[0])
    assert list(rows.frames) == scenes[good_rooms[0]] and rows.scale == 1.0 and rows.phi_coords.shape == (3, 2, 128)
    assert rows.footprint.area == pytest.approx(summary["rooms"][good_rooms[0]]["area"])
    # The rooms stand side by side (--building): their footprints do not overlap much.
    import shapely

    first, second = (shapely.Polygon(f["geometry"]["coordinates"][0]) for f in room_features)
    assert first.intersection(second).area < 0.2 * min(first.area, second.area)
    # The written camera heights by default; --refine-heights records the ones it used, in the table and the JSON.
    written = {f: json.loads((data / "geometry_info" / f"{f}.json").read_text())["cam_h"] for f in documents}
    assert {f: json.loads((out / "horizonnet" / f"{f}.json").read_text())["cam_h"] for f in documents} == written
    refined = tmp_path / "refined"
    result = runner.invoke(app, ["predict", str(data), "--out", str(refined), "--refine-heights", "--json"])
    assert result.exit_code == 0, result.output
    for name, layout in read_layouts(refined, good_rooms[0]).frames.items():
        assert json.loads((refined / "horizonnet" / f"{name}.json").read_text())["cam_h"] == pytest.approx(layout.cam_h)
        assert layout.cam_h == pytest.approx(written[name], rel=0.25)


def test_predict_marks_rooms_whose_scale_cannot_be_recovered(tmp_path):

    data, out = tmp_path / "data", tmp_path / "out"
    runner = CliRunner()
    assert (
        runner.invoke(
            app, ["synth", str(data), "--rooms", "1", "--views", "3", "--height", "64", "--pose-scale", "2.5"]
        ).exit_code
        == 0
    )
    for path in (data / "geometry_info").glob("*.json"):  # every camera at one place: no scale to recover
        info = json.loads(path.read_text())
        path.write_text(json.dumps({**info, "translation": [0.0, -3.0, 0.0]}))
    summary = json.loads(runner.invoke(app, ["predict", str(data), "--out", str(out), "--json"]).stdout)
    (room,) = summary["rooms"].values()
    assert room["scale"] is None
    (feature,) = [
        f
        for f in json.loads(Path(summary["floor_plan_geojson"]).read_text())["features"]
        if f["geometry"]["type"] == "Polygon"
    ]
    assert feature["properties"]["units"] == "up to scale" and feature["properties"]["scale"] is None


def test_a_registry_model_that_does_not_exist_is_a_clear_error_and_creates_no_store(tmp_path):
    synthesised = CliRunner().invoke(
        app, ["synth", str(tmp_path / "data"), "--rooms", "1", "--views", "2", "--height", "16"]
    )
    assert synthesised.exit_code == 0, synthesised.output
    arguments = ["--checkpoint", "models:/room-layout@champion", "--workdir", str(tmp_path / "empty")]
    result = CliRunner().invoke(app, ["evaluate", str(tmp_path / "data"), "--split", "training", *arguments])
    assert result.exit_code == 2, result.output
    store = (tmp_path / "empty" / "mlflow.db").resolve()
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: cannot load models:/room-layout@champion: models:/room-layout@champion: no model is registered"
        f" in this work directory yet ({store} does not exist; mlc adapt registers one)"
    )
    assert not store.exists()


@pytest.mark.slow  # MLflow creates its store (about 20 s)
def test_a_registry_model_that_a_store_lacks_is_a_clear_error(tmp_path):
    from flows.tracking import experiment_id, tracking_uri

    synthesised = CliRunner().invoke(
        app, ["synth", str(tmp_path / "data"), "--rooms", "1", "--views", "2", "--height", "16"]
    )
    assert synthesised.exit_code == 0, synthesised.output
    work = tmp_path / "work"
    work.mkdir()
    experiment_id(tracking_uri(work), work)  # a store with an experiment and no registered model
    arguments = ["--checkpoint", "models:/room-layout@champion", "--workdir", str(work)]
    result = CliRunner().invoke(app, ["evaluate", str(tmp_path / "data"), "--split", "training", *arguments])
    assert result.exit_code == 2, result.output
    line = result.stderr.strip().splitlines()[-1]  # after MLflow's own lines on creating its store
    assert line == "error: cannot load models:/room-layout@champion: Registered Model with name=room-layout not found"
