"""The champion is an MLflow model: loaded by MLflow alone in a fresh process, served over HTTP with
the same numbers, and versions registered as bare checkpoint files (before it was) are refused with the command
that upgrades them, which does."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
from doc_blocks import exercised_script

import mlc
from flows.servers import free_port, running
from mlc.layouts import panorama_layouts
from mlc.models.checkpoints import SHIPPED_CHECKPOINT, file_sha256, load_horizonnet

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
PHOTO = Path(__file__).parent / "fixtures" / "real" / "pano_bathroom.png"


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> dict:
    """An embedded store whose ``room-layout`` version 1 is the shipped checkpoint registered as the flow registers a
    winner."""
    from flows import tracking

    # As docs/registry.md has it: the work directory work/mine of the folder that stands in for the repository root.
    base = tmp_path_factory.mktemp("registry")
    root = base / "work" / "mine"
    root.mkdir(parents=True)
    uri = tracking.tracking_uri(root)
    run_id = tracking.client(uri).create_run(tracking.experiment_id(uri, root)).info.run_id
    registered = tracking.register_winner(
        uri, run_id, SHIPPED_CHECKPOINT, {"data_key": "rooms"}, "vote_spread", 0.25, None
    )
    assert (registered.registered_version, registered.champion_version) == ("1", "1")
    return {"base": base, "root": root, "uri": uri, "run_id": run_id}


@pytest.fixture(scope="module")
def photo(tmp_path_factory) -> np.ndarray:
    """The real photograph as a user's JPEG, decoded: (1, 256, 512, 3) uint8 RGB."""
    small = cv2.resize(cv2.imread(str(PHOTO)), (512, 256), interpolation=cv2.INTER_AREA)
    encoded, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert encoded
    return cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)[None]


LOCAL_CALL = textwrap.dedent("""
    import json, sys
    import mlflow
    import numpy as np

    images = np.load(sys.argv[1])
    answer = mlflow.pyfunc.load_model("models:/room-layout@champion").predict(images, params={"cam_h": 1.5})
    listed = {key: value if isinstance(value, list) else np.asarray(value).tolist() for key, value in answer.items()}
    print(json.dumps(listed))
    """)


def only_the_store(uri: str) -> dict[str, str]:
    """An environment with nothing of ours but the MLflow store: the virtual environment on PATH, as
    when it is activated (``mlflow models serve`` starts ``uvicorn`` from PATH), and one torch thread in every process.
    """
    return {
        "PATH": f"{BIN}:{os.environ['PATH']}",
        "HOME": os.environ.get("HOME", "/tmp"),
        "MLFLOW_TRACKING_URI": uri,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }


def test_mlflow_alone_loads_the_champion_and_serves_the_same_numbers(registry, photo, tmp_path):
    images = tmp_path / "images.npy"
    np.save(images, photo)
    local = subprocess.run(
        [sys.executable, "-c", LOCAL_CALL, str(images)],
        capture_output=True,
        text=True,
        timeout=300,
        env=only_the_store(registry["uri"]),
        cwd=tmp_path,
    )
    assert local.returncode == 0, local.stderr[-3000:]
    expected = json.loads(local.stdout.strip().splitlines()[-1])
    assert np.asarray(expected["phi_coords"]).shape == (1, 2, 512) and expected["cam_h"] == [1.5]
    phi = np.asarray(expected["phi_coords"])[0]
    assert np.all(phi[0] < 0) and np.all(phi[1] > 0)  # a ceiling above, a floor below the horizon
    # The registered model, loaded by MLflow alone in a process of its own, answers what the library does.
    library = panorama_layouts(load_horizonnet(SHIPPED_CHECKPOINT), photo, np.array([1.5]))
    np.testing.assert_allclose(expected["phi_coords"], library["phi_coords"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(expected["corners"][0], library["corners"][0], atol=1e-4)
    np.testing.assert_allclose(expected["room_height"], library["room_height"], rtol=1e-5)

    # docs/registry.md's command, in the folder of its work/mine, with nothing of ours in the environment.
    port = free_port()
    here = {"$PWD/.venv/bin": str(BIN), "--port 5001": f"--port {port}"}
    serve = ["bash", "-c", exercised_script("tests/test_serving.py", "serve", here)]
    alone = {name: value for name, value in only_the_store(registry["uri"]).items() if name != "MLFLOW_TRACKING_URI"}
    alone["PATH"] = os.environ["PATH"]
    url = f"http://127.0.0.1:{port}"
    with running(serve, f"{url}/ping", tmp_path / "serve.log", alone, registry["base"]):
        request = json.dumps({"inputs": photo.tolist(), "params": {"cam_h": 1.5}}).encode()
        with urllib.request.urlopen(
            urllib.request.Request(f"{url}/invocations", data=request, headers={"Content-Type": "application/json"}),
            timeout=120,
        ) as response:
            served = json.loads(response.read())["predictions"]
    assert set(served) == set(expected)
    np.testing.assert_allclose(served["phi_coords"], expected["phi_coords"], rtol=0, atol=1e-6)
    assert len(served["corners"][0]) == len(expected["corners"][0])
    np.testing.assert_allclose(served["corners"][0], expected["corners"][0], atol=1e-4)
    np.testing.assert_allclose(served["room_height"], expected["room_height"], rtol=1e-5)


def test_the_model_says_what_it_takes_and_what_it_answers(registry, monkeypatch, tmp_path):
    import mlflow
    from mlflow.artifacts import download_artifacts

    from flows import tracking

    monkeypatch.setenv("MLFLOW_TRACKING_URI", registry["uri"])
    model = mlflow.pyfunc.load_model("models:/room-layout/1")
    assert model.metadata.get_input_schema().to_dict() == [
        {"type": "tensor", "tensor-spec": {"dtype": "uint8", "shape": (-1, -1, -1, 3)}}
    ]
    assert {param.name: param.default for param in model.metadata.get_params_schema().params} == {
        "cam_h": 1.6,
        "cam_heights": [],
    }
    assert model.metadata.saved_input_example_info is not None
    folder = Path(
        download_artifacts(
            artifact_uri=tracking.model_version(registry["uri"], "models:/room-layout/1").source,
            dst_path=str(tmp_path),
            tracking_uri=registry["uri"],
        )
    )
    assert f"mlc360=={mlc.__version__}" in (folder / "requirements.txt").read_text()
    assert sorted(p.name for p in (folder / "artifacts").iterdir()) == ["model.pth"] and not list(
        folder.glob("*.pkl")
    )  # weights and code, no pickle
    images = np.zeros((2, 64, 128, 3), dtype=np.uint8)
    per_image = model.predict(images, params={"cam_heights": [1.2, 1.8]})
    assert per_image["cam_h"].tolist() == [1.2, 1.8] and per_image["phi_coords"].shape == (2, 2, 128)
    with pytest.raises(Exception, match="cam_heights has 1 values for 2 images"):
        model.predict(images, params={"cam_heights": [1.2]})


def test_a_version_registered_as_a_bare_file_is_refused_until_upgraded(registry, tmp_path):
    from mlflow.artifacts import download_artifacts

    from flows import tracking

    uri, mlflow = registry["uri"], tracking.client(registry["uri"])
    staging = tmp_path / "staging"
    staging.mkdir()
    (staging / tracking.BARE_MODEL_FILE).write_bytes(
        SHIPPED_CHECKPOINT.read_bytes()
    )  # as versions were registered before 2026-12-18
    mlflow.log_artifacts(registry["run_id"], str(staging), "model-bare")
    bare = mlflow.create_model_version(
        "room-layout",
        f"runs:/{registry['run_id']}/model-bare",
        run_id=registry["run_id"],
        tags={"rooms_key": "rooms", "selection": "vote_spread", "selection_score": "0.2"},  # as then
    ).version
    mlflow.set_registered_model_alias("room-layout", "champion", bare)
    assert not tracking.is_mlflow_model(uri, mlflow.get_model_version("room-layout", bare))
    with pytest.raises(FileNotFoundError, match="mlc upgrade-registry"):  # one way to load models: say how to get there
        tracking.download_model(uri, "models:/room-layout@champion", tmp_path / "download")

    upgraded = tracking.upgrade_bare_versions(uri, registry["root"])
    assert upgraded == {str(bare): str(int(bare) + 1)}
    new = mlflow.get_model_version_by_alias("room-layout", "champion")
    assert (
        str(new.version) == upgraded[str(bare)]
        and new.tags["upgraded_from"] == str(bare)
        and new.tags["selection_score"] == "0.2"
        and new.tags["data_key"] == "rooms"
        and "rooms_key" not in new.tags
    )
    path = tracking.download_model(uri, "models:/room-layout@champion", tmp_path / "download")
    assert file_sha256(path) == file_sha256(SHIPPED_CHECKPOINT)  # --checkpoint models:/... works again
    assert (
        tracking.is_mlflow_model(uri, new)
        and Path(
            download_artifacts(artifact_uri=new.source, dst_path=str(tmp_path / "new"), tracking_uri=uri), "MLmodel"
        ).is_file()
    )
    assert tracking.upgrade_bare_versions(uri, registry["root"]) == {}  # nothing left to do
