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


def stderr_on_a_terminal(args: list[str]) -> tuple[str, str]:
    """Run ``mlc`` with stderr on a pseudo-terminal; returns (stdout, what the terminal showed)."""
    import fcntl
    import os
    import pty
    import struct
    import termios

    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))  # a zero-size terminal shows no bar
    process = subprocess.Popen([str(Path(sys.executable).parent / "mlc"), *args], stdout=subprocess.PIPE, stderr=follower, text=True)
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
    _, shown = stderr_on_a_terminal(["synth", str(data), "--rooms", "2", "--views", "2", "--height", "32", "--split", "testing"])
    assert "synth source" in shown and "4/4" in shown
    _, shown = stderr_on_a_terminal(["evaluate", str(data)])
    assert "evaluate" in shown and "4/4" in shown and "frame" in shown
    stdout, shown = stderr_on_a_terminal(["evaluate", str(data), "--json"])
    assert "4/4" not in shown and json.loads(stdout)["frames"] == 4


def test_json_output_is_strict_json_without_nan():
    from mlc.cli import finite_or_null

    assert finite_or_null({"iou_2d": float("nan"), "nested": [1.5, float("inf")], "n": 3}) == {"iou_2d": None, "nested": [1.5, None], "n": 3}
