"""Fault injection: runs killed with SIGKILL resume, and a killed writer never leaves a file that reads half."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from flows.servers import free_port, tracking_server
from mlc.models.checkpoints import read_checkpoint
from mlc.synth.generate import SynthConfig, generate_dataset

pytestmark = pytest.mark.slow

TINY = dict(domain="target", views=3, height=64, split="training")


@pytest.fixture(autouse=True, scope="module")
def shared_prefect_server(prefect_api):
    """Every `mlc adapt` of this module (a child process) uses the session's Prefect server."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PREFECT_API_URL", prefect_api)
        yield


def adapt_command(data: Path, work: Path, epochs: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "flows.cli",
        "adapt",
        str(data),
        "--epochs",
        str(epochs),
        "--workdir",
        str(work),
        "--json",
    ]


def wait_for(pattern: str, root: Path, process: subprocess.Popen, timeout: float = 300) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = sorted(root.glob(pattern))
        if found:
            return found[0]
        if process.poll() is not None:
            raise AssertionError(f"the run ended before {pattern} appeared: {process.stderr.read()[-3000:]}")
        time.sleep(0.05)
    raise AssertionError(f"{pattern} did not appear within {timeout} s")


def test_a_run_killed_during_fine_tuning_resumes_after_its_last_epoch(tmp_path):
    import torch
    from mlflow import MlflowClient

    epochs = 6
    data = tmp_path / "data"
    generate_dataset(data, SynthConfig(rooms=2, seed=21, **TINY))
    # One torch thread per process, set explicitly: under it, the thread that first ran a numba
    # kernel used to train on every core, so a resumed fine-tune trained its epochs on other
    # thread counts than the uninterrupted one and rounded differently (mlc.threads).
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    straight = subprocess.run(
        adapt_command(data, tmp_path / "straight", epochs), capture_output=True, text=True, timeout=600, env=env
    )
    assert straight.returncode == 0, straight.stderr[-3000:]
    reference = json.loads(straight.stdout)

    work = tmp_path / "work"
    process = subprocess.Popen(
        adapt_command(data, work, epochs),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=env,
    )
    first_epoch = wait_for("runs/*/epoch_001.pth", work, process)
    os.killpg(process.pid, signal.SIGKILL)  # the CLI and everything it started
    process.wait()
    run_dir = first_epoch.parent
    done_before = {p.name: p.stat().st_mtime_ns for p in run_dir.glob("epoch_*.pth")}
    assert f"epoch_{epochs:03d}.pth" not in done_before, "the kill came too late to interrupt fine-tuning"

    resumed_run = subprocess.run(
        adapt_command(data, work, epochs), capture_output=True, text=True, timeout=600, env=env
    )
    assert resumed_run.returncode == 0, resumed_run.stderr[-3000:]
    resumed = json.loads(resumed_run.stdout)
    for stage in ("ingest", "infer", "pseudo_labels"):
        assert resumed["stages"][stage] == {"computed": 0, "cached": 2, "failed": 0}, stage
    assert resumed["stages"]["fine_tune"]["computed"] == 1
    # No epoch was trained twice: the checkpoints written before the kill are the same files.
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.glob("epoch_*.pth") if p.name in done_before} == done_before
    assert sorted(p.name for p in run_dir.glob("epoch_*.pth")) == [f"epoch_{e:03d}.pth" for e in range(epochs + 1)]
    # ... and the outcome is that of the uninterrupted run, bit for bit: every epoch's weights and scores.
    uninterrupted = tmp_path / "straight" / "runs" / run_dir.name
    for epoch in range(epochs + 1):
        ours, theirs = (read_checkpoint(folder / f"epoch_{epoch:03d}.pth") for folder in (run_dir, uninterrupted))
        assert all(torch.equal(ours["state_dict"][k], theirs["state_dict"][k]) for k in theirs["state_dict"]), (
            f"epoch {epoch}"
        )
        assert ours["mlc"]["metadata"]["selection_score"] == theirs["mlc"]["metadata"]["selection_score"], (
            f"epoch {epoch}"
        )
    assert (
        resumed["selected_epoch"] == reference["selected_epoch"]
        and resumed["selection_score"] == reference["selection_score"]
    )
    assert resumed["h_mlc"] == reference["h_mlc"]
    # One MLflow run for the fine-tune: the interrupted one was reopened and finished.
    client = MlflowClient(tracking_uri=resumed["tracking_uri"])
    runs = client.search_runs([client.get_experiment_by_name("adapt").experiment_id])
    assert [r.info.status for r in runs] == ["FINISHED"] and runs[0].info.run_id == resumed["run_id"]
    # Every epoch logged exactly once; an epoch finished just before the kill is logged by the resumed run, so
    # the history is in logging order, not epoch order.
    assert sorted(m.step for m in client.get_metric_history(resumed["run_id"], "h_mlc")) == list(range(epochs + 1))


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    import torch
    from pathlib import Path
    from mlc.models.horizonnet import HorizonNet, HorizonNetConfig
    from mlc.models.checkpoints import save_checkpoint
    from mlc.tables import boundaries_table, write_partition

    out = Path(sys.argv[1])
    model = HorizonNet(HorizonNetConfig(backbone="resnet18", base_channels=32, rnn_hidden=64, input_height=64))
    phi = np.random.default_rng(0).normal(size=(4000, 2, 1024)).astype(np.float32)
    names = [f"f{i}" for i in range(len(phi))]
    print("ready", flush=True)
    while True:
        write_partition(out, "boundaries", "room", boundaries_table("room", names, phi, "sha"))
        save_checkpoint(model, out / "model.pth")
    """)


@pytest.mark.parametrize("delay", [0.05, 0.2, 0.45, 0.8, 1.3])
def test_a_writer_killed_mid_write_never_leaves_a_half_file(tmp_path, delay):
    import pyarrow.parquet as pq

    from mlc.tables import partition_path, read_table

    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert writer.stdout.readline().strip() == "ready"
    time.sleep(delay)
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    table = partition_path(tmp_path, "boundaries", "room")
    if table.exists():  # the last complete write, never a part of one
        assert pq.read_table(table).num_rows == 4000
        assert read_table(tmp_path, "boundaries").num_rows == 4000  # hidden leftovers are not read as data
    if (tmp_path / "model.pth").exists():
        assert "state_dict" in read_checkpoint(tmp_path / "model.pth")
    leftovers = [p.name for p in tmp_path.rglob("*") if p.is_file() and p.name not in ("part-0.parquet", "model.pth")]
    assert all(name.startswith(".") and name.endswith(".tmp") for name in leftovers), leftovers


def test_the_tracking_server_going_away_before_registration_loses_no_training(tmp_path):
    data, work, store = tmp_path / "data", tmp_path / "work", tmp_path / "store"
    generate_dataset(data, SynthConfig(rooms=2, seed=22, **TINY))
    port = free_port()
    # MLflow's own HTTP retries off, so that the pipeline's retries (with backoff) are what is tested.
    env = {
        **os.environ,
        "MLFLOW_TRACKING_URI": f"http://127.0.0.1:{port}",
        "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0",
        "MLFLOW_HTTP_REQUEST_TIMEOUT": "5",
    }
    with tracking_server(store, port) as server:
        process = subprocess.Popen(
            adapt_command(data, work, 2),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        wait_for(
            "captures/*/tables/scores/*/part-0.parquet", work, process
        )  # fine-tuning is over; registration comes after scoring
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
        out, err = process.communicate(timeout=300)
    assert process.returncode == 1 and out.strip(), err[-3000:]
    failed = json.loads(out)  # stdout is the summary alone, even though MLflow prints run links
    assert failed["registered_version"] is None
    [failure] = failed["failed_tasks"]
    assert failure["stage"] == "register" and "API request" in failure["reason"]
    assert "Retry 1/3" in err, "the register task was not retried"
    checkpoints = {p: p.stat().st_mtime_ns for p in work.glob("runs/*/epoch_*.pth")}
    assert len(checkpoints) == 3  # epochs 0..2 stay on disk

    with tracking_server(store, port):  # back, on the same port
        again = subprocess.run(adapt_command(data, work, 2), capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    summary = json.loads(again.stdout)
    assert summary["registered_version"] == "1" and summary["stages"]["fine_tune"] == {
        "computed": 0,
        "cached": 1,
        "failed": 0,
    }
    assert {p: p.stat().st_mtime_ns for p in work.glob("runs/*/epoch_*.pth")} == checkpoints  # nothing retrained


def test_two_runs_at_once_on_one_work_directory_take_turns_and_leave_the_lowest_selection_score_champion(tmp_path):
    from mlflow import MlflowClient

    data, work = tmp_path / "data", tmp_path / "work"
    generate_dataset(data, SynthConfig(rooms=2, seed=23, **TINY))
    runs = [
        subprocess.Popen(
            adapt_command(data, work, epochs) + ["--lr", lr], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for epochs, lr in ((1, "1e-4"), (2, "5e-5"))
    ]
    results = [run.communicate(timeout=600) for run in runs]
    for run, (out, err) in zip(runs, results):
        assert run.returncode == 0, err[-3000:]
    summaries = [json.loads(out) for out, _ in results]
    client = MlflowClient(tracking_uri=summaries[0]["tracking_uri"], registry_uri=summaries[0]["tracking_uri"])
    versions = client.search_model_versions("name = 'room-layout'")
    assert {str(v.version) for v in versions} == {s["registered_version"] for s in summaries}
    best = min(versions, key=lambda v: float(v.tags["selection_score"]))
    # Same rooms, so the champion must be the lower selection score, whichever run registered last (ties keep the
    # first).
    champion = client.get_model_version_by_alias("room-layout", "champion")
    assert float(champion.tags["selection_score"]) == float(best.tags["selection_score"])
    # The work directory's turns (flows.work_turns): one fine-tune ended before the other began.
    fine_tunes = sorted(
        (run.info.start_time, run.info.end_time) for run in client.search_runs([summaries[0]["experiment_id"]])
    )
    assert len(fine_tunes) == 2 and fine_tunes[0][1] <= fine_tunes[1][0], fine_tunes


def test_an_unusable_work_directory_is_a_clear_error(tmp_path):
    data = tmp_path / "data"
    generate_dataset(data, SynthConfig(rooms=2, seed=24, **TINY))
    not_a_folder = tmp_path / "work"
    not_a_folder.write_text("a file where the work directory should be")
    run = subprocess.run(adapt_command(data, not_a_folder, 1), capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and run.stdout == ""
    assert f"error: work directory {not_a_folder} is not usable" in run.stderr
    assert "Traceback" not in run.stderr


def hostile_dataset(root: Path, outside: Path) -> dict[str, str]:
    """Two good rooms and one room holding a frame of every kind of damage; returns {frame: expected reason}."""
    import cv2
    import numpy as np
    from test_scenes import HEIGHT, WIDTH, image_path, make_dataset, png_header_only, set_geometry

    from mlc.scenes import write_scene_list

    kinds = [
        "truncated",
        "empty",
        "text",
        "huge",
        "grey",
        "rgba",
        "nan_t",
        "huge_t",
        "q0",
        "q2",
        "h0",
        "hneg",
        "label_shape",
        "label_nan",
        "json_list",
        "symlink",
    ]
    make_dataset(root, {"good1": 3, "good2": 3, "hostile": 2 + len(kinds), "single": 1})
    frames = {kind: f"scene_0_hostile_{2 + i}" for i, kind in enumerate(kinds)}
    pose = '"translation": [0, 0, 0], "quaternion": [0, 0, 0, 1]'
    image = {k: image_path(root, f) for k, f in frames.items()}
    image["truncated"].write_bytes(image["truncated"].read_bytes()[:40])
    image["empty"].write_bytes(b"")
    image["text"].write_text("I am not a picture")
    image["huge"].write_bytes(png_header_only(30000, 15000))
    image["grey"].write_bytes(cv2.imencode(".png", np.zeros((HEIGHT, WIDTH), np.uint8))[1].tobytes())
    image["rgba"].write_bytes(cv2.imencode(".png", np.zeros((HEIGHT, WIDTH, 4), np.uint8))[1].tobytes())
    set_geometry(root, frames["nan_t"], '{"translation": [0, NaN, 0], "quaternion": [0, 0, 0, 1], "cam_h": 1.5}')
    set_geometry(root, frames["huge_t"], '{"translation": [0, 1e9, 0], "quaternion": [0, 0, 0, 1], "cam_h": 1.5}')
    set_geometry(root, frames["q0"], '{"translation": [0, 0, 0], "quaternion": [0, 0, 0, 0], "cam_h": 1.5}')
    set_geometry(root, frames["q2"], '{"translation": [0, 0, 0], "quaternion": [0, 0, 0, 2], "cam_h": 1.5}')
    set_geometry(root, frames["h0"], "{" + pose + ', "cam_h": 0}')
    set_geometry(root, frames["hneg"], "{" + pose + ', "cam_h": -1.2}')
    np.savez(root / "labels" / "gt" / f"{frames['label_shape']}.npz", phi_coords=np.zeros((3, WIDTH), np.float32))
    np.savez(root / "labels" / "gt" / f"{frames['label_nan']}.npz", phi_coords=np.full((2, WIDTH), np.nan, np.float32))
    set_geometry(root, frames["json_list"], "[0, 0, 0]")
    outside.write_bytes(image["symlink"].read_bytes())
    image["symlink"].unlink()
    image["symlink"].symlink_to(outside)
    scenes = json.loads((root / "scene_list__training.json").read_text())
    scenes["hostile"] += ["ghost_frame", "../escape", "scene_0_good1_0"]  # missing, escaping, duplicate
    write_scene_list(root, "training", scenes)
    expected = {
        frames["truncated"]: "truncated PNG",
        frames["empty"]: "empty file",
        frames["text"]: "not a PNG or JPEG",
        frames["huge"]: "exceeds the limit",
        frames["grey"]: "got 1",
        frames["rgba"]: "got 4",
        frames["nan_t"]: "non-finite",
        frames["huge_t"]: "beyond",
        frames["q0"]: "unit norm",
        frames["q2"]: "unit norm",
        frames["h0"]: "cam_h must be a positive number",
        frames["hneg"]: "cam_h must be a positive number",
        frames["label_shape"]: "shape (2, 64)",
        frames["label_nan"]: "finite",
        frames["json_list"]: "must be a JSON object",
        frames["symlink"]: "links outside the data directory",
        "ghost_frame": "missing image",
        "../escape": "path separator",
        "scene_0_good1_0": "duplicate frame",
    }
    return expected


def test_hostile_input_through_validate_and_adapt(tmp_path):
    data = tmp_path / "data"
    expected = hostile_dataset(data, tmp_path / "secret.png")
    assert len(expected) >= 15
    validated = subprocess.run(
        [str(Path(sys.executable).parent / "mlc"), "validate", str(data), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert validated.returncode == 0, validated.stderr
    report = json.loads(validated.stdout)
    reasons = {r["frame"]: r["reason"] for r in report["rejected"] if "frame" in r}
    for frame, reason in expected.items():
        assert reason in reasons.get(frame, ""), (frame, reasons.get(frame))
    assert "at least 2" in {r["room"]: r["reason"] for r in report["rejected"] if "room" in r}["single"] and set(
        report["rooms"]
    ) == {"good1", "good2", "hostile"}

    adapted = subprocess.run(adapt_command(data, tmp_path / "work", 1), capture_output=True, text=True, timeout=600)
    assert adapted.returncode == 0, adapted.stderr[-3000:]
    summary = json.loads(adapted.stdout)
    listed = {r["frame"]: r["reason"] for r in summary["rejected"]}
    for frame, reason in expected.items():
        assert reason in listed.get(frame, ""), (frame, listed.get(frame))
    assert [r["room"] for r in summary["failed_rooms"]] == ["single"]
    assert summary["stages"]["infer"]["computed"] == 3 and summary["registered_version"] == "1"


def file_size_limit(limit: int):
    """For a child process: files cannot grow past ``limit`` bytes (writes fail with EFBIG), as on a full disk."""
    import resource

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@contextlib.contextmanager
def small_file_system(path: Path, size: str):
    """A tmpfs of ``size`` mounted at ``path`` (root only); None where mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True
    )
    if mounted.returncode != 0:
        yield None
        return
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_read_only_work_directory_is_a_clear_error(tmp_path):
    data = tmp_path / "data"
    generate_dataset(data, SynthConfig(rooms=2, seed=27, **TINY))
    with small_file_system(tmp_path / "readonly", "8m") as work:
        if work is None:
            pytest.skip("cannot mount a small file system here (root only)")
        (work / "kept.txt").write_text("an earlier run's file")
        subprocess.run(["mount", "-o", "remount,ro", str(work)], check=True)
        refused = subprocess.run(adapt_command(data, work, 1), capture_output=True, text=True, timeout=300)
        assert refused.returncode == 2 and refused.stdout == ""
        assert refused.stderr.strip().splitlines() == [
            f"error: work directory {work} is not usable: Read-only file system"
        ]
        assert (work / "kept.txt").read_text() == "an earlier run's file"


def test_no_room_to_write_is_a_clear_failure_that_loses_nothing(tmp_path):
    """A real full file system: the work directory on a 5 MiB tmpfs (where the tests may mount one),
    so the tables fit and the first checkpoint (about 6 MB) does not; elsewhere a 4 MiB file-size
    limit stands in for it (writes fail with EFBIG instead of ENOSPC)."""
    data = tmp_path / "data"
    generate_dataset(data, SynthConfig(rooms=2, seed=25, **TINY))
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect")}  # a fresh, small Prefect database
    with small_file_system(tmp_path / "small", "5m") as mounted:
        work = mounted or tmp_path / "work"
        limit = None if mounted else file_size_limit(4 << 20)
        full = subprocess.run(
            adapt_command(data, work, 1), capture_output=True, text=True, timeout=600, env=env, preexec_fn=limit
        )
        assert full.returncode == 1, full.stderr[-3000:]
        summary = json.loads(full.stdout)
        [failure] = summary["failed_tasks"]
        assert (
            failure["stage"] == "fine_tune"
            and ("No space left on device" if mounted else "File too large") in failure["reason"]
        )
        assert summary["stages"]["pseudo_labels"]["computed"] == 2 and summary["registered_version"] is None
        assert "Retry 1/3" not in full.stderr  # a lasting error is not retried
        assert not [p for p in work.rglob("*.pth")] and not [
            p for p in work.rglob("*.tmp")
        ]  # nothing half-written is left
        for table in work.glob("captures/*/tables/*/*/*.parquet"):
            pq.read_table(table)  # whatever was written reads whole

        if mounted:
            subprocess.run(["mount", "-o", "remount,size=512m", str(work)], check=True)  # room again
        again = subprocess.run(adapt_command(data, work, 1), capture_output=True, text=True, timeout=600, env=env)
        assert again.returncode == 0, again.stderr[-3000:]
        resumed = json.loads(again.stdout)
        assert resumed["stages"]["infer"] == {"computed": 0, "cached": 2, "failed": 0}
        assert resumed["registered_version"] == "1" and resumed["stages"]["fine_tune"]["computed"] == 1
