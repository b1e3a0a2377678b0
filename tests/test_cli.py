import json
import subprocess
import sys
from pathlib import Path

MLC = str(Path(sys.executable).with_name("mlc"))


def test_demo_prints_one_json_object_and_pseudo_labels_help():
    run = subprocess.run([MLC, "demo", "--json", "--views", "8", "--width", "256"], capture_output=True, text=True, check=True)
    result = json.loads(run.stdout)  # exactly one object: json.loads refuses trailing data
    assert result["frames"] == 8 and result["width"] == 256
    assert result["median_error_deg"]["pseudo_labels"] < result["median_error_deg"]["noisy_model"]
    h = result["h_mlc_bits"]
    assert h["ground_truth"] < h["pseudo_labels"] < h["noisy_model"]
    assert "L-shaped room" in run.stderr


def test_version_and_bad_options():
    assert subprocess.run([MLC, "--version"], capture_output=True, text=True, check=True).stdout.strip() == "0.1.0"
    bad = subprocess.run([MLC, "demo", "--views", "1"], capture_output=True, text=True)
    assert bad.returncode != 0 and "views" in bad.stderr
