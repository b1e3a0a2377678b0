"""The shell commands of README.md work when pasted (run in order, on a smaller scale)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from mlc.scenes import load_split

pytestmark = pytest.mark.slow

README = Path(__file__).resolve().parent.parent / "README.md"
BIN = Path(sys.executable).parent
SMALLER = {
    "--height 256": "--height 32",
    "--rooms 20": "--rooms 3",
    "--epochs 30": "--epochs 1",
    "--epochs 2": "--epochs 1",
}


def test_readme_commands(tmp_path):
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), re.DOTALL)[1:]  # the first is make demo / make test
    commands = [
        line.strip() for block in blocks for line in block.splitlines() if line.strip().startswith(".venv/bin/mlc")
    ]
    assert len(commands) == 14
    outputs = []
    for command in commands:
        command = (
            command.replace(".venv/bin/mlc", str(BIN / "mlc"))
            .replace("data/", f"{tmp_path}/data/")
            .replace("models/", f"{tmp_path}/models/")
        )
        for big, small in SMALLER.items():
            command = command.replace(big, small)
        ran = subprocess.run(command, shell=True, capture_output=True, text=True, check=True)
        assert "Concurrency limits" not in ran.stderr, (
            ran.stderr
        )  # a temporary Prefect server defines none: no warning about it
        outputs.append(ran.stdout)
    validated = json.loads(outputs[1])
    assert len(validated["rooms"]) == 4 and validated["rejected"] == []
    walk = json.loads(outputs[2])  # the real-capture preset
    assert (
        walk["rooms"] == 4 and walk["frames"] == 96 and not load_split(tmp_path / "data" / "walk", "training").rejected
    )
    aligned = json.loads(outputs[3])
    assert aligned["frames"] == 96 and aligned["failed_frames"] == []
    upright, walked = (load_split(tmp_path / "data" / name, "training").report() for name in ("walk-upright", "walk"))
    assert upright == walked  # the same rooms and frames, none rejected
    assert (tmp_path / "models" / "source.pth").is_file()
    evaluated = json.loads(outputs[6])
    assert evaluated["frames"] == 24 and evaluated["rooms"] == 4  # every frame of the split has its label
    # A room's volume intersects less than its footprint whenever a height is off: 3D IoU is at most 2D IoU.
    assert 0 <= evaluated["iou_3d"] <= evaluated["iou_2d"] + 1e-12 and evaluated["iou_2d"] < 1
    assert 0 <= evaluated["delta_1"] <= 1 and evaluated["rmse"] > 0
    adapted = json.loads(outputs[8])
    assert adapted["registered_version"] == "1" and adapted["stages"]["fine_tune"]["computed"] == 2
    # The champion is the checkpoint the flow selected: the scores table names its file.
    scores = pd.read_parquet(Path(adapted["tables"]) / "scores")
    (selected,) = set(
        scores[(scores["run_id"] == adapted["run_id"]) & (scores["epoch"] == adapted["selected_epoch"])]["checkpoint"]
    )
    champion = json.loads(outputs[9])
    selected_file = json.loads(evaluate_json(f"{tmp_path}/data/target", "--checkpoint", selected))
    assert champion["frames"] == 24 and champion == selected_file
    predicted = json.loads(outputs[10])
    assert len(predicted["rooms"]) == 4 and predicted["model"] == f"room-layout version {adapted['champion_version']}"
    features = json.loads(Path(predicted["floor_plan_geojson"]).read_text())["features"]
    assert sum(f["geometry"]["type"] == "Polygon" for f in features) == sum(
        r["area"] is not None for r in predicted["rooms"].values()
    )
    shown = json.loads(outputs[11])
    assert set(shown["pictures"]) == {"density", "overlay", "outlines"} and all(
        Path(p).is_file() for p in shown["pictures"].values()
    )
    scaled = json.loads(outputs[13])["rooms"]
    assert len(scaled) == 2 and all(r["status"] in ("ok", "unscalable") for r in scaled.values())


def evaluate_json(*arguments: str) -> str:
    return subprocess.run(
        [str(BIN / "mlc"), "evaluate", *arguments, "--json"], capture_output=True, text=True, check=True
    ).stdout
