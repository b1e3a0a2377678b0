"""The guides in docs/ work when pasted: their ```bash and ```python blocks run here, in order, on
tiny synthetic data in a temporary folder that stands in for the repository root.

A block preceded by ``<!-- exercised-by: tests/X.py -->`` needs a long-running stack (Prefect and
MLflow servers, a Dask cluster, Docker); it is not run here, but each of its commands must be one
that X runs, in one of these normalised forms:

- an argument list of X (``[str(BIN / "prefect"), "deployment", "run", ...]``, ``stack + ["start"]``)
  or a command line, commented or not, of a file X reads or runs (``infra/stack.sh`` ...): the
  documented words are its first words, where X's interpolations (``f"data_dir={data}"``,
  ``"$MLC_WORK_POOL"`` without a default) stand for anything;
- ``mlc adapt ...``: a ``run_adapt(...)`` call of X that gets every option the command gives, the
  options mapped to ``run_adapt``'s arguments as ``mlc/cli.py`` passes them;
- ``export NAME=...``: X or its files read NAME; ``eval "$(CMD)"``: CMD; ``A && B``: A and B.

Other markers: ``<!-- save-as: FILE -->`` (the block is a file that a later block runs) and
``<!-- serves: URL -->`` (a server: started, asked for URL, stopped). The ```json blocks are
examples of outputs and inputs, compared with the real ones.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from mlc.geometry import quaternion_to_rotation, rotation_to_quaternion
from mlc.models import HorizonNet, HorizonNetConfig
from mlc.models.checkpoints import SHIPPED_CHECKPOINT
from mlc.synth.generate import CAM_H_RANGE_M, SynthConfig, generate_dataset

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
BIN = Path(sys.executable).parent
REFERENCE = REPO.parent / "shared" / "reference" / "horizonnet_keys_r50_rnn.txt"
GUIDES = ("own-data", "horizonnet-checkpoint", "registry", "cluster-and-gpu", "scheduling")
SMALLER = {"--epochs 10": "--epochs 1", "epochs=10": "epochs=1"}
CHECKPOINT = "checkpoints/resnet50_rnn__mp3d.pth"
# What each exercising test reads or runs besides itself.
RUNS = {
    "tests/test_stack.py": ("infra/stack.sh", "infra/prefect.yaml"),
    "tests/test_infra.py": ("infra/prefect.yaml", "infra/docker-compose.yml", "infra/stack.sh", "infra/Dockerfile"),
}
# The capture's export conventions, as the own-data guide states them: a z-up world, and a
# camera frame of x forward, y left, z up.
WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

pytestmark = pytest.mark.skipif(not SHIPPED_CHECKPOINT.is_file(), reason="the shipped checkpoint is missing")


# --- the guides' blocks ---------------------------------------------------------------------

@dataclass(frozen=True)
class Block:
    guide: str
    index: int  # among the guide's fenced blocks
    lang: str
    code: str
    marker: tuple[str, str] | None  # (key, value) of the HTML comment on the line above

    @property
    def runnable(self) -> bool:
        return self.lang in ("bash", "python") and (self.marker is None or self.marker[0] != "exercised-by")


def guide_blocks(guide: str) -> list[Block]:
    lines = (DOCS / f"{guide}.md").read_text().splitlines()
    blocks, i = [], 0
    while i < len(lines):
        fence = re.fullmatch(r"```(\w*)", lines[i])
        if not fence:
            i += 1
            continue
        end = lines.index("```", i + 1)
        comment = re.fullmatch(r"<!-- ([\w-]+): (.+?) -->", lines[i - 1]) if i else None
        blocks.append(Block(guide, len(blocks), fence.group(1), "\n".join(lines[i + 1:end]) + "\n", comment.groups() if comment else None))
        i = end + 1
    return blocks


def commands(code: str) -> list[str]:
    """The commands of a bash block: continuation lines joined, blank and comment lines left out."""
    joined = code.replace("\\\n", " ")
    return [line.strip() for line in joined.splitlines() if line.strip() and not line.strip().startswith("#")]


def substituted(command: str) -> str:
    """A documented command as it runs here: the repository's programs by absolute path, smaller sizes."""
    command = re.sub(r"(?<![\w/.])\.venv/bin/", f"{BIN}/", command)
    command = re.sub(r"(?<![\w/.])infra/stack\.sh", f"{REPO}/infra/stack.sh", command)
    for big, small in SMALLER.items():
        command = command.replace(big, small)
    return command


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
        done = subprocess.run(["bash", "-c", command], cwd=self.root, env=self.env, capture_output=True, text=True, timeout=timeout)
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
        """Start a server command on a free port, wait until ``url`` answers, stop it."""
        (command,) = commands(block.code)
        port = str(free_port())
        documented_port = url.rsplit(":", 1)[1].strip("/")
        command = substituted(command).replace(f"--port {documented_port}", f"--port {port}")
        url = url.replace(f":{documented_port}", f":{port}")
        start = time.monotonic()
        server = subprocess.Popen(["bash", "-c", command], cwd=self.root, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            page = None
            while page is None and time.monotonic() - start < 120 and server.poll() is None:
                try:
                    with urllib.request.urlopen(url, timeout=5) as response:
                        page = response.read().decode(errors="replace")
                        api = json.loads(urllib.request.urlopen(f"{url.rstrip('/')}/ajax-api/2.0/mlflow/registered-models/search", timeout=10).read())
                except OSError:
                    time.sleep(0.5)
            assert page is not None, f"{command}: no answer at {url}"
        finally:
            os.killpg(server.pid, signal.SIGTERM)
            try:
                log = server.communicate(timeout=30)[0]
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
                log = server.communicate()[0]
        return Ran(command, json.dumps({"page": page, "registered_models": api}), log, time.monotonic() - start)

    def output(self, guide: str, contains: str) -> Ran:
        (found,) = [ran for ran in self.outputs[guide] if contains in ran.command]
        return found

    def run_guide(self, guide: str, before=None) -> None:
        for block in guide_blocks(guide):
            if block.runnable:
                if before is not None:
                    before(block)
                self.run_block(block)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def make_capture(root: Path) -> dict[str, dict]:
    """A 360 capture as a scanner exports it (the own-data guide's input): panoramas, a TUM-style
    trajectory in a z-up world with x-forward, z-up cameras, rooms.json. Returns the true geometry
    per frame (our conventions)."""
    synth = root / "_synth"
    scene_list = generate_dataset(synth, SynthConfig(domain="source", rooms=2, views=6, height=128, seed=3))
    capture = root / "capture" / "site-a"
    (capture / "panoramas").mkdir(parents=True)
    rooms, truth, lines = {}, {}, ["# name tx ty tz qx qy qz qw"]
    for k, names in enumerate(scene_list.values(), start=1):
        rooms[f"room{k}"] = []
        for i, synth_name in enumerate(names):
            name = f"room{k}_{i}"
            rooms[f"room{k}"].append(name)
            truth[name] = json.loads((synth / "geometry_info" / f"{synth_name}.json").read_text())
            rotation = WORLD.T @ quaternion_to_rotation(np.array(truth[name]["quaternion"])) @ CAMERA.T
            assert np.allclose(rotation[:, 2], [0, 0, 1])  # a level camera: its z axis is the world's up
            position = WORLD.T @ np.array(truth[name]["translation"])
            assert position[2] == pytest.approx(truth[name]["cam_h"])  # the floor is z = 0
            lines.append(" ".join([name, *map(repr, position.tolist()), *map(repr, rotation_to_quaternion(rotation).tolist())]))
            shutil.copy(synth / "img" / f"{synth_name}.jpg", capture / "panoramas" / f"{name}.jpg")
    (capture / "trajectory.txt").write_text("\n".join(lines) + "\n")
    (capture / "rooms.json").write_text(json.dumps(rooms))
    return truth


def official_checkpoint(path: Path, config: HorizonNetConfig) -> dict[str, torch.Tensor]:
    """A file in the released HorizonNet layout, with random weights; returns its state dict."""
    torch.manual_seed(0)
    state_dict = HorizonNet(config).state_dict()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"args": {"backbone": "resnet50", "batch_size_train": 4}, "kwargs": {"backbone": "resnet50", "use_rnn": True}, "state_dict": state_dict}, path)
    return state_dict


def json_blocks(guide: str) -> list:
    return [json.loads(block.code) for block in guide_blocks(guide) if block.lang == "json"]


def same_shape(example, real) -> bool:
    """Same keys at every level and the same kinds of leaves (numbers, strings ...)."""
    if isinstance(example, dict):
        return isinstance(real, dict) and example.keys() == real.keys() and all(same_shape(example[k], real[k]) for k in example)
    if isinstance(example, (int, float)) and not isinstance(example, bool):
        return isinstance(real, (int, float)) and not isinstance(real, bool)
    return type(example) is type(real)


# --- the fixtures: the guides run in the order a user would follow them -----------------------

@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Workspace:
    root = tmp_path_factory.mktemp("docs")
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "MLFLOW_TRACKING_URI", "PREFECT_PROFILE")}
    env.update(PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_HOME=str(root / ".prefect"), MLC_STACK_DIR=str(root / "stack"))
    return Workspace(root, env)


@pytest.fixture(scope="module")
def own_data(workspace):
    truth = make_capture(workspace.root)
    workspace.run_guide("own-data")
    # The switches of the script: a monocular capture without a known height.
    script = (workspace.root / "convert_capture.py").read_text()
    monocular = script.replace("UP_TO_SCALE = False", "UP_TO_SCALE = True").replace('OUT = Path("data/mine")', 'OUT = Path("data/mine-slam")')
    assert monocular.count("True") > script.count("True") and "mine-slam" in monocular
    (workspace.root / "convert_monocular.py").write_text(monocular)
    workspace.run(f"{BIN}/python convert_monocular.py")
    scale = workspace.output("own-data", "mlc scale").command
    slam_scale = workspace.run(scale.replace("data/mine", "data/mine-slam"))
    return truth, slam_scale


@pytest.fixture(scope="module")
def adapted(own_data, workspace):
    path = workspace.root / CHECKPOINT

    def checkpoint_for(block: Block) -> None:
        if block.lang == "python":
            # Loading: a full-size resnet50 with the BiLSTM, keys and shapes as released.
            state_dict = official_checkpoint(path, HorizonNetConfig())
            if REFERENCE.is_file():
                keys = [line.split(" ", 1)[0] for line in REFERENCE.read_text().splitlines() if line and not line.startswith("#")]
                assert list(state_dict) == keys
        else:
            # Evaluating and fine-tuning: the same layout and topology, narrow enough for 2 CPU cores.
            official_checkpoint(path, HorizonNetConfig(base_channels=8, rnn_hidden=16))

    workspace.run_guide("horizonnet-checkpoint", before=checkpoint_for)
    return json.loads(workspace.output("horizonnet-checkpoint", "mlc adapt").stdout)


# --- the tests --------------------------------------------------------------------------------

def test_every_guide_is_tested_and_every_block_runs_or_is_exercised():
    assert sorted(p.stem for p in DOCS.glob("*.md")) == sorted(GUIDES)
    for guide in GUIDES:
        for block in guide_blocks(guide):
            assert block.lang in ("bash", "python", "json", ""), block
            if block.marker:
                assert block.marker[0] in ("exercised-by", "save-as", "serves", "output-of"), block.marker
            if block.lang == "bash":
                assert all(c.startswith((".venv/bin/", "infra/stack.sh", "export ", "eval ", "docker ")) for c in commands(block.code)), block.code


def test_own_data(own_data, workspace):
    truth, slam_scale = own_data
    root = workspace.root
    assert "12 frames in 2 rooms written to data/mine" in workspace.output("own-data", "convert_capture.py").stdout
    # The script undoes the export's conventions exactly: our poses and heights come back.
    for name, geometry in truth.items():
        written = json.loads((root / "data" / "mine" / "geometry_info" / f"{name}.json").read_text())
        np.testing.assert_allclose(written["translation"], geometry["translation"], atol=1e-9)
        np.testing.assert_allclose(written["quaternion"], geometry["quaternion"], atol=1e-9)
        assert written["cam_h"] == pytest.approx(geometry["cam_h"], abs=1e-9)
        monocular = json.loads((root / "data" / "mine-slam" / "geometry_info" / f"{name}.json").read_text())
        assert "cam_h" not in monocular and monocular["translation"] == written["translation"]

    scene_list_example, scale_example, validate_example = json_blocks("own-data")
    slam_list = json.loads((root / "data" / "mine-slam" / "scene_list__training.json").read_text())
    assert scene_list_example.keys() == slam_list.keys() and scene_list_example["_metadata"] == slam_list["_metadata"] == {"poses": "up-to-scale"}

    metric = json.loads(workspace.output("own-data", "mlc scale").stdout)
    assert same_shape(scale_example, metric)
    for estimate in metric["rooms"].values():  # metric poses with the right cam_h: a scale of about 1
        assert estimate["status"] == "ok" and estimate["scale"] == pytest.approx(1.0, rel=0.05)
    for estimate in json.loads(slam_scale.stdout)["rooms"].values():  # no cam_h: translations into camera heights
        assert estimate["status"] == "ok" and CAM_H_RANGE_M[0] - 0.1 < 1 / estimate["scale"] < CAM_H_RANGE_M[1] + 0.1

    validated = json.loads(workspace.output("own-data", "mlc validate").stdout)
    assert validated == {"rooms": {"room1": 6, "room2": 6}, "rejected": []}
    # The guide's example of rejections is what validate reports for the faults it describes.
    broken = root / "data" / "mine-broken"
    shutil.copytree(root / "data" / "mine", broken)
    info = json.loads((broken / "geometry_info" / "room1_3.json").read_text())
    (broken / "geometry_info" / "room1_3.json").write_text(json.dumps({**info, "quaternion": [0, 0, 0, 2]}))
    (broken / "img" / "room2_1.jpg").unlink()
    scenes = json.loads((broken / "scene_list__training.json").read_text())
    (broken / "scene_list__training.json").write_text(json.dumps({**scenes, "room2": ["room2_0", "room2_1"]}))
    report = workspace.run(workspace.output("own-data", "mlc validate").command.replace("data/mine", "data/mine-broken")).stdout
    assert json.loads(report.replace("data/mine-broken", "data/mine")) == validate_example

    evaluated = json.loads(workspace.output("own-data", "mlc evaluate").stdout)
    assert evaluated["rooms"] == 2 and evaluated["frames"] == 0 and np.isnan(evaluated["iou_2d"]) and 0 < evaluated["h_mlc"] < 20
    pictures = sorted(p.name for p in (root / "pictures" / "room1").glob("*.png"))
    assert pictures == ["room1_density.png", "room1_floor_plan.png", "room1_overlay.png"]


def test_horizonnet_checkpoint(adapted, workspace):
    guide = (DOCS / "horizonnet-checkpoint.md").read_text()
    assert CHECKPOINT in guide
    loaded = workspace.output("horizonnet-checkpoint", "_horizonnet-checkpoint_").stdout
    assert "HorizonNetConfig(backbone='resnet50', use_rnn=True, base_channels=64, rnn_hidden=512, input_height=512)" in loaded
    assert "81.6 M parameters" in loaded and "81.6 M parameters" in guide
    assert "HorizonNetConfig(backbone='resnet50', use_rnn=True, base_channels=64, rnn_hidden=512, input_height=512)" in guide
    evaluated = json.loads(workspace.output("horizonnet-checkpoint", "mlc evaluate").stdout)
    assert evaluated["rooms"] == 2 and 0 < evaluated["h_mlc"] < 20 and evaluated["rejected"] == 0
    assert "evaluating checkpoints/resnet50_rnn__mp3d.pth on 12 frames of 2 rooms" in workspace.output("horizonnet-checkpoint", "mlc evaluate").stderr
    assert adapted["registered_version"] == "1" and adapted["champion_version"] == "1" and adapted["selected_epoch"] in (0, 1)
    assert {stage: counts["computed"] for stage, counts in adapted["stages"].items()} == {"ingest": 2, "infer": 2, "pseudo_labels": 2, "fine_tune": 1, "score": 2, "register": 1}
    assert adapted["workdir"] == str(workspace.root / "work" / "mine") and adapted["rejected"] == []


def test_registry(adapted, workspace):
    workspace.run_guide("registry")
    served = json.loads(workspace.output("registry", "mlflow ui").stdout)
    assert "<title>MLflow</title>" in served["page"] or "mlflow" in served["page"].lower()
    assert [m["name"] for m in served["registered_models"]["registered_models"]] == ["room-layout"]

    listed = workspace.output("registry", "_registry_").stdout
    assert "aliases: {'candidate': '1', 'champion': '1'}" in listed or "aliases: {'champion': '1', 'candidate': '1'}" in listed
    parent = workspace.root / CHECKPOINT
    assert f"version 1: h_mlc {adapted['h_mlc']:.3f} on room1,room2, epoch {adapted['selected_epoch']}, from {parent}" in listed
    assert f"champion: 1 export/champion/model/model.pth HorizonNetConfig(backbone='resnet50', use_rnn=True, base_channels=8, rnn_hidden=16, input_height=512)" in listed

    champion = json.loads(workspace.output("registry", "models:/room-layout@champion").stdout)
    before = json.loads(workspace.output("horizonnet-checkpoint", "mlc evaluate").stdout)
    assert champion["rooms"] == 2 and champion["h_mlc"] == pytest.approx(adapted["h_mlc"], abs=1e-6)
    assert champion["h_mlc"] <= before["h_mlc"] + 1e-9  # the selection: never worse than the parent on these rooms


def test_cluster_and_gpu(workspace):
    workspace.run_guide("cluster-and-gpu")
    device, version, available = workspace.output("cluster-and-gpu", "best_device").stdout.split()
    assert (device, available) in {("cpu", "False"), ("cuda", "True")} and version == torch.__version__
    marked = check_exercised("cluster-and-gpu")
    assert [block.marker[1] for block in marked] == ["tests/test_stack.py", "tests/test_stack.py", "tests/test_infra.py"]


def test_scheduling(workspace):
    workspace.run_guide("scheduling")
    status = workspace.output("scheduling", "status").stdout.splitlines()
    assert status == ["prefect-server: stopped", "prefect-worker: stopped", "mlflow: stopped"]
    assert [block.marker[1] for block in check_exercised("scheduling")] == ["tests/test_stack.py"]


def test_all_runnable_blocks_ran(own_data, adapted, workspace):
    """Every bash or python block of every guide ran in this module (after the guide tests)."""
    test_registry_ran = {("registry", b.index) for b in guide_blocks("registry") if b.runnable}
    for guide in GUIDES:
        for block in guide_blocks(guide):
            if block.runnable and (guide, block.index) not in test_registry_ran | {("cluster-and-gpu", b.index) for b in guide_blocks("cluster-and-gpu")} | {("scheduling", b.index) for b in guide_blocks("scheduling")}:
                assert (guide, block.index) in workspace.ran_blocks, block
