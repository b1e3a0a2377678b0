"""The guides in docs/ work when pasted: their ```bash and ```python blocks run here, in order, on
tiny synthetic data in a temporary folder that stands in for the repository root.

A block that needs a long-running stack is run by the test its marker names instead, and the other markers:
tests/doc_blocks.py.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from doc_blocks import BIN, DOCS, ELSEWHERE, REPO, Block, commands, guide_blocks, json_blocks, same_shape, substituted

from flows.servers import free_port, stop_group
from mlc.atomic import write_bytes_atomic
from mlc.geometry import pose_matrix, rotation_to_quaternion, yaw_rotation
from mlc.models import HorizonNet, HorizonNetConfig
from mlc.scenes.images import encode_image
from mlc.synth.generate import room_with_cameras
from mlc.synth.render import render_panorama

REFERENCE = REPO.parent / "shared" / "reference" / "horizonnet_keys_r50_rnn.txt"
GUIDES = ("own-data", "horizonnet-checkpoint", "registry", "cluster-and-gpu", "scheduling", "architecture")
CHECKPOINT = "checkpoints/resnet50_rnn__mp3d.pth"
# Asked of a served program besides its page (the MLflow UI: does it show this registry?).
SERVER_PROBES = {"mlflow ui": ("/api/2.0/mlflow/registered-models/search",)}
# The capture's export conventions, as the own-data guide states them: a z-up world, and a
# camera frame of x forward, y left, z up.
WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
TRIPOD_H_M = 1.5
SLAM_UNIT = 0.37  # metres per unit of the monocular trajectory


# --- running them ---------------------------------------------------------------------------


@dataclass
class Ran:
    command: str
    stdout: str
    stderr: str
    seconds: float


@dataclass
class Workspace:
    root: Path
    env: dict[str, str]
    ran_blocks: set[tuple[str, int]] = field(default_factory=set)
    outputs: dict[str, list[Ran]] = field(default_factory=dict)

    def run(self, command: str, timeout: float = 300) -> Ran:
        start = time.monotonic()
        done = subprocess.run(
            ["bash", "-c", command], cwd=self.root, env=self.env, capture_output=True, text=True, timeout=timeout
        )
        assert done.returncode == 0, f"{command}\nexit {done.returncode}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
        return Ran(command, done.stdout, done.stderr, time.monotonic() - start)

    def run_block(self, block: Block) -> list[Ran]:
        """Run one block as a user would: save it, run its python, or run its commands in order."""
        assert block.runnable, block
        key, value = block.marker or (None, None)
        self.ran_blocks.add((block.guide, block.index))
        if key == "save-as":
            (self.root / value).write_text(block.code)
            return []
        if block.lang == "python":
            script = self.root / f"_{block.guide}_{block.index}.py"
            script.write_text(block.code)
            ran = [self.run(f"{BIN}/python {script.name}")]
        elif key == "serves":
            ran = [self.serve(block, value)]
        else:
            ran = [self.run(substituted(command)) for command in commands(block.code)]
        self.outputs.setdefault(block.guide, []).extend(ran)
        return ran

    def serve(self, block: Block, url: str) -> Ran:
        """Start a server command on a free port, wait until ``url`` answers, ask it SERVER_PROBES, stop it.

        Its ``stdout`` is a JSON object: the page at ``url`` and the answers to the probes."""
        (command,) = commands(block.code)
        documented_port = url.rsplit(":", 1)[1].strip("/")
        port = str(free_port())
        command = substituted(command).replace(f"--port {documented_port}", f"--port {port}")
        url = url.replace(f":{documented_port}", f":{port}")
        probes = next((paths for program, paths in SERVER_PROBES.items() if program in command), ())
        start = time.monotonic()
        log_path = self.root / f"_{block.guide}_{block.index}.log"
        with open(log_path, "w") as log_file:  # a file, not a pipe: a chatty server never blocks on it
            server = subprocess.Popen(
                ["bash", "-c", command],
                cwd=self.root,
                env=self.env,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        answers = None
        try:
            while answers is None and time.monotonic() - start < 120 and server.poll() is None:
                try:
                    answers = {
                        "page": fetch(url),
                        **{path: json.loads(fetch(url.rstrip("/") + path)) for path in probes},
                    }
                except OSError:
                    time.sleep(0.5)
        finally:
            stop_group(server)  # the server's process group, all of it
        log = log_path.read_text()
        assert answers is not None, f"{command}: no answer at {url} within 120 s\n{log[-3000:]}"
        return Ran(command, json.dumps(answers), log, time.monotonic() - start)

    def output(self, guide: str, contains: str) -> Ran:
        (found,) = [ran for ran in self.outputs[guide] if contains in ran.command]
        return found

    def run_guide(self, guide: str, before=None) -> None:
        for block in guide_blocks(guide):
            if block.runnable:
                if before is not None:
                    before(block)
                self.run_block(block)


def fetch(url: str) -> str:
    with urllib.request.urlopen(url, timeout=10) as response:
        return response.read().decode(errors="replace")


def make_capture(root: Path) -> dict[str, dict]:
    """The own-data guide's input: a tripod capture of two synthetic rooms (6 panoramas each, the
    lens 1.5 m above the floor) as a scanner exports it: a TUM-style trajectory in a z-up world with
    x-forward, z-up cameras, rooms.json, panoramas/. ``capture/site-a-slam`` is the same capture
    from monocular SLAM: translations in units of its own (SLAM_UNIT metres). Returns the true
    geometry of every frame in our conventions."""
    truth, rooms = {}, {}
    lines = {"site-a": ["# name tx ty tz qx qy qz qw"], "site-a-slam": ["# name tx ty tz qx qy qz qw"]}
    for capture in lines:
        (root / "capture" / capture / "panoramas").mkdir(parents=True)
    for k in (1, 2):
        rng = np.random.default_rng([3, k])
        spec, positions, _ = room_with_cameras("source", 6, rng)
        rooms[f"room{k}"] = [f"room{k}_{i}" for i in range(len(positions))]
        for name, (x, z) in zip(rooms[f"room{k}"], positions):
            rotation = yaw_rotation(rng.uniform(-np.pi, np.pi))
            truth[name] = {
                "translation": [x, -TRIPOD_H_M, z],
                "quaternion": rotation_to_quaternion(rotation).tolist(),
                "cam_h": TRIPOD_H_M,
            }
            image = render_panorama(
                spec,
                pose_matrix(rotation, truth[name]["translation"]),
                TRIPOD_H_M,
                128,
                noise_seed=int(rng.integers(1 << 30)),
            )
            export_rotation = WORLD.T @ rotation @ CAMERA.T
            assert np.allclose(export_rotation[:, 2], [0, 0, 1])  # a level camera: its z axis is the world's up
            position = WORLD.T @ np.array(truth[name]["translation"])
            assert position[2] == pytest.approx(TRIPOD_H_M)  # the floor is z = 0
            quaternion = rotation_to_quaternion(export_rotation).tolist()
            for capture, unit in (("site-a", 1.0), ("site-a-slam", SLAM_UNIT)):
                lines[capture].append(" ".join([name, *map(repr, (position / unit).tolist()), *map(repr, quaternion)]))
                write_bytes_atomic(root / "capture" / capture / "panoramas" / f"{name}.jpg", encode_image(image))
    for capture, trajectory in lines.items():
        (root / "capture" / capture / "trajectory.txt").write_text("\n".join(trajectory) + "\n")
        (root / "capture" / capture / "rooms.json").write_text(json.dumps(rooms))
    return truth


def official_checkpoint(path: Path, config: HorizonNetConfig) -> dict[str, torch.Tensor]:
    """A file in the released HorizonNet layout, with random weights; returns its state dict."""
    torch.manual_seed(0)
    state_dict = HorizonNet(config).state_dict()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "args": {"backbone": "resnet50", "batch_size_train": 4},
            "kwargs": {"backbone": "resnet50", "use_rnn": True},
            "state_dict": state_dict,
        },
        path,
    )
    return state_dict


# --- the guides run in the order a user would follow them --------------------------------------


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("docs")
    env = {
        k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "MLFLOW_TRACKING_URI", "PREFECT_PROFILE")
    }
    env.update(
        PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_HOME=str(root / ".prefect"), MLC_STACK_DIR=str(root / "stack")
    )
    # One thread per process: on a shared 2-core machine torch's default of one per core makes
    # these tiny runs many times slower (and the benchmark beside them too).
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    workspace = Workspace(root, env)
    yield workspace
    for guide, ran in workspace.outputs.items():  # shown with pytest -s
        for command in ran:
            print(f"{command.seconds:6.1f} s  {guide}: {command.command[:150]}")


@pytest.fixture(scope="module")
def own_data(workspace):
    """The own-data guide on a capture made from synthetic rooms; then its script again, switched to a monocular
    capture."""
    truth = make_capture(workspace.root)
    workspace.run_guide("own-data")
    script = (workspace.root / "convert_capture.py").read_text()
    switches = {
        "UP_TO_SCALE = False": "UP_TO_SCALE = True",
        '"capture/site-a"': '"capture/site-a-slam"',
        '"data/mine"': '"data/mine-slam"',
    }
    monocular = script
    for documented, switched in switches.items():
        assert script.count(documented) == 1, documented
        monocular = monocular.replace(documented, switched)
    (workspace.root / "convert_monocular.py").write_text(monocular)
    workspace.run(f"{BIN}/python convert_monocular.py")
    slam_scale = workspace.run(workspace.output("own-data", "mlc scale").command.replace("data/mine", "data/mine-slam"))
    # And with the camera axes a quarter turn off: validation passes, H_MLC shows it.
    camera = "CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])"
    assert script.count(camera) == 1 and np.allclose(eval(camera.split(" = ")[1]), CAMERA)
    wrong = CAMERA @ yaw_rotation(np.pi / 2)
    (workspace.root / "convert_wrong.py").write_text(
        script.replace(camera, f"CAMERA = np.array({np.round(wrong, 12).tolist()})").replace(
            '"data/mine"', '"data/mine-wrong"'
        )
    )
    workspace.run(f"{BIN}/python convert_wrong.py")
    wrong_axes = workspace.run(
        workspace.output("own-data", "mlc evaluate").command.replace("data/mine", "data/mine-wrong")
    )
    return truth, json.loads(slam_scale.stdout), json.loads(wrong_axes.stdout)


@pytest.fixture(scope="module")
def adapted(own_data, workspace) -> dict:
    """The checkpoint guide, with a checkpoint in the released layout at the path it names: a full-size
    resnet50 + BiLSTM for the loading check, then the same layout and topology made narrow (8 base
    channels, LSTM of 16) for evaluating and fine-tuning at 512 x 1024 on 2 CPU cores."""
    path = workspace.root / CHECKPOINT
    written: list[str] = []

    def checkpoint_for(block: Block) -> None:
        kind = "full" if block.lang == "python" else "narrow"
        if written[-1:] == [kind]:
            return
        state_dict = official_checkpoint(
            path, HorizonNetConfig() if kind == "full" else HorizonNetConfig(base_channels=8, rnn_hidden=16)
        )
        if REFERENCE.is_file():  # the released key names, in order (tests/test_models.py checks the shapes)
            assert list(state_dict) == [
                line.split(" ", 1)[0]
                for line in REFERENCE.read_text().splitlines()
                if line and not line.startswith("#")
            ]
        written.append(kind)

    workspace.run_guide("horizonnet-checkpoint", before=checkpoint_for)
    assert written == ["full", "narrow"]
    return json.loads(workspace.output("horizonnet-checkpoint", "mlc adapt").stdout)


@pytest.fixture(scope="module")
def registry(adapted, workspace) -> Workspace:
    workspace.run_guide("registry")
    return workspace


@pytest.fixture(scope="module")
def cluster_and_gpu(workspace) -> list[Block]:
    workspace.run_guide("cluster-and-gpu")
    return run_elsewhere("cluster-and-gpu")


@pytest.fixture(scope="module")
def scheduling(workspace) -> list[Block]:
    workspace.run_guide("scheduling")
    return run_elsewhere("scheduling")


def run_elsewhere(guide: str) -> list[Block]:
    """The guide's blocks that another test runs or checks (their markers name it)."""
    return [block for block in guide_blocks(guide) if block.marker and block.marker[0] in ELSEWHERE]


# --- the tests --------------------------------------------------------------------------------


def test_every_guide_is_here_and_its_blocks_are_known_kinds():
    assert sorted(p.stem for p in DOCS.glob("*.md")) == sorted(GUIDES)
    for guide in GUIDES:
        for block in guide_blocks(guide):
            assert block.lang in ("bash", "python", "json", ""), block
            assert block.marker is None or block.marker[0] in (*ELSEWHERE, "save-as", "serves", "output-of"), block
            if block.lang == "bash":  # pasted from the repository root
                assert all(
                    c.startswith((".venv/bin/", "infra/stack.sh", "export ", "eval ", "docker "))
                    for c in commands(block.code)
                ), block.code


def test_every_block_left_to_another_test_is_asked_for_by_it():
    """A block marked ``exercised-by: TEST NAME`` (or ``checked-by``) is one that TEST asks for by its NAME, through
    tests/doc_blocks.py, and no two blocks share a name; TEST then runs it (or checks it) itself."""
    marked = [block.marker for guide in GUIDES for block in run_elsewhere(guide)]
    assert marked and len({value for _, value in marked}) == len(marked), marked
    for key, value in marked:
        test, name = value.split()
        source = (REPO / test).read_text()
        asks = r"(run_exercised|exercised_script)\(" if key == "exercised-by" else r"marked_block\(\s*\"checked-by\""
        assert re.search(asks, source) and f'"{name}"' in source, f"{test} does not ask for the block {name!r}"


@pytest.mark.slow  # runs the guide's commands
def test_own_data(own_data, workspace):
    truth, slam_scale, wrong_axes = own_data
    mine = workspace.root / "data" / "mine"
    assert "12 frames in 2 rooms written to data/mine" in workspace.output("own-data", "convert_capture.py").stdout
    # The script undoes the export's conventions: our poses and heights come back exactly.
    for name, geometry in truth.items():
        written = json.loads((mine / "geometry_info" / f"{name}.json").read_text())
        np.testing.assert_allclose(written["translation"], geometry["translation"], atol=1e-9)
        np.testing.assert_allclose(written["quaternion"], geometry["quaternion"], atol=1e-9)
        assert written["cam_h"] == pytest.approx(geometry["cam_h"], abs=1e-9)
        monocular = json.loads((mine.parent / "mine-slam" / "geometry_info" / f"{name}.json").read_text())
        assert "cam_h" not in monocular and monocular["quaternion"] == written["quaternion"]
        np.testing.assert_allclose(monocular["translation"], np.array(geometry["translation"]) / SLAM_UNIT, atol=1e-9)

    scene_list_example, scale_example, validate_example = json_blocks("own-data")
    slam_list = json.loads((mine.parent / "mine-slam" / "scene_list__training.json").read_text())
    assert scene_list_example.keys() == slam_list.keys() and scene_list_example["_metadata"] == slam_list[
        "_metadata"
    ] == {"poses": "up-to-scale"}

    metric = json.loads(workspace.output("own-data", "mlc scale").stdout)
    assert same_shape(scale_example, metric) and same_shape(scale_example, slam_scale)
    for estimate in metric["rooms"].values():  # metric poses and the right cam_h: a scale of about 1
        assert estimate["status"] == "ok" and estimate["scale"] == pytest.approx(1.0, rel=0.05)
    for estimate in slam_scale["rooms"].values():  # no cam_h: SLAM units into camera heights
        assert estimate["status"] == "ok" and estimate["scale"] == pytest.approx(SLAM_UNIT / TRIPOD_H_M, rel=0.05)

    validate = workspace.output("own-data", "mlc validate")
    assert json.loads(validate.stdout) == {"rooms": {"room1": 6, "room2": 6}, "rejected": []}
    # The guide's example of rejections is what validate reports for the faults it describes.
    broken = mine.parent / "mine-broken"
    shutil.copytree(mine, broken)
    info = json.loads((broken / "geometry_info" / "room1_3.json").read_text())
    (broken / "geometry_info" / "room1_3.json").write_text(json.dumps({**info, "quaternion": [0, 0, 0, 2]}))
    (broken / "img" / "room2_1.jpg").unlink()
    scenes = json.loads((broken / "scene_list__training.json").read_text())
    (broken / "scene_list__training.json").write_text(json.dumps({**scenes, "room2": ["room2_0", "room2_1"]}))
    report = workspace.run(validate.command.replace("data/mine", "data/mine-broken")).stdout
    assert json.loads(report.replace("data/mine-broken", "data/mine")) == validate_example

    evaluated = json.loads(workspace.output("own-data", "mlc evaluate").stdout)
    assert (
        evaluated["rooms"] == 2
        and evaluated["frames"] == 0
        and evaluated["iou_2d"] is None
        and 0 < evaluated["h_mlc"] < 20
    )
    assert wrong_axes["h_mlc"] > evaluated["h_mlc"] + 0.1  # the guide: wrong axes pass validation but raise H_MLC
    assert sorted(p.name for p in (workspace.root / "pictures" / "room1").glob("*.png")) == [
        "room1_density.png",
        "room1_outlines.png",
        "room1_overlay.png",
    ]


@pytest.mark.slow  # runs the guide's commands
def test_horizonnet_checkpoint(adapted, workspace):
    guide = (DOCS / "horizonnet-checkpoint.md").read_text()
    config = "HorizonNetConfig(backbone='resnet50', use_rnn=True, base_channels=64, rnn_hidden=512, input_height=512)"
    loaded = workspace.output("horizonnet-checkpoint", "_horizonnet-checkpoint_").stdout
    assert CHECKPOINT in guide and config in guide and config in loaded  # the backbone and input size, from the shapes
    assert "81.6 M parameters" in loaded and "81.6 M parameters" in guide
    evaluate = workspace.output("horizonnet-checkpoint", "mlc evaluate")
    assert f"evaluating {CHECKPOINT} on 12 frames of 2 rooms" in evaluate.stderr
    evaluated = json.loads(evaluate.stdout)
    assert evaluated["rooms"] == 2 and 0 < evaluated["h_mlc"] < 20 and evaluated["rejected"] == 0
    assert adapted["registered_version"] == "1" and adapted["champion_version"] == "1" and adapted["rejected"] == []
    assert {stage: c["computed"] for stage, c in adapted["stages"].items()} == {
        "ingest": 2,
        "align": 2,
        "infer": 2,
        "pseudo_labels": 2,
        "fine_tune": 1,
        "score": 2,
        "register": 1,
        "layouts": 2,
    }
    assert Path(adapted["workdir"]) == (workspace.root / "work" / "mine").resolve()


@pytest.mark.slow  # runs the guide's commands
def test_registry(registry, adapted):
    served = json.loads(registry.output("registry", "mlflow ui").stdout)
    assert "mlflow" in served["page"].lower()
    assert [m["name"] for m in served["/api/2.0/mlflow/registered-models/search"]["registered_models"]] == [
        "room-layout"
    ]

    listed = registry.output("registry", "_registry_1.py").stdout.splitlines()
    assert listed[0] in ("aliases: {'candidate': 1, 'champion': 1}", "aliases: {'champion': 1, 'candidate': 1}")
    parent = (registry.root / CHECKPOINT).resolve()
    assert (
        listed[1]
        == f"version 1: {adapted['selection']} {adapted['selection_score']:.4f}, h_mlc {adapted['h_mlc']:.3f} on"
        f" room1,room2, epoch {adapted['selected_epoch']}, from {parent}"
    )
    champion_line = re.fullmatch(r"champion: 1 (\S+) (HorizonNetConfig\(.*\))", listed[2])
    assert (
        champion_line
        and Path(registry.root, champion_line.group(1)).resolve()
        == (registry.root / "export" / "champion" / "model" / "artifacts" / "model.pth").resolve()
    )
    assert (
        champion_line.group(2)
        == "HorizonNetConfig(backbone='resnet50', use_rnn=True, base_channels=8, rnn_hidden=16, input_height=512)"
    )

    shape, corners, word = registry.output("registry", "_registry_2.py").stdout.strip().rsplit(" ", 2)
    assert (
        shape == "(1, 2, 512)" and int(corners) >= 3 and word == "corners"
    )  # MLflow alone loads the champion and lays out a panorama
    assert json.loads(registry.output("registry", "upgrade-registry").stdout) == {
        "upgraded": {}
    }  # every version is an MLflow model already
    assert [block.marker[1] for block in run_elsewhere("registry")] == ["tests/test_serving.py serve"]
    champion = json.loads(registry.output("registry", "models:/room-layout@champion").stdout)
    parent_scores = json.loads(registry.output("horizonnet-checkpoint", "mlc evaluate").stdout)
    assert champion["rooms"] == 2 and champion["h_mlc"] == pytest.approx(adapted["h_mlc"], rel=1e-4)
    assert parent_scores["rooms"] == 2 and parent_scores["h_mlc"] > 0


@pytest.mark.slow  # runs the guide's commands
def test_cluster_and_gpu(cluster_and_gpu, workspace):
    device, version, available = workspace.output("cluster-and-gpu", "best_device").stdout.split()
    assert (device, available) in {("cpu", "False"), ("cuda", "True")} and version == torch.__version__
    assert [block.marker for block in cluster_and_gpu] == [
        ("exercised-by", "tests/test_stack.py dask"),
        ("exercised-by", "tests/test_stack.py worker"),
        ("checked-by", "tests/test_infra.py compose"),  # no Docker engine here
    ]


@pytest.mark.slow  # runs the guide's commands
def test_scheduling(scheduling, workspace):
    assert workspace.output("scheduling", "status").stdout.splitlines() == [
        "prefect-server: stopped",
        "prefect-worker: stopped",
        "mlflow: stopped",
    ]
    assert [block.marker[1].split()[1] for block in scheduling] == [
        "stack-start",
        "on-demand",
        "stack-stop",
        "stack-on-postgres",
        "arrivals",
    ]


@pytest.mark.slow  # runs the guide's commands
def test_every_runnable_block_ran(own_data, adapted, registry, cluster_and_gpu, scheduling, workspace):
    runnable = {(guide, block.index) for guide in GUIDES for block in guide_blocks(guide) if block.runnable}
    assert runnable == workspace.ran_blocks
