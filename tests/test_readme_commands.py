"""The shell commands of README.md's Data section work when pasted (on a smaller scale)."""

import json
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"
BIN = Path(sys.executable).parent


def test_data_section_commands(tmp_path):
    commands = [line.strip() for block in re.findall(r"```bash\n(.*?)```", README.read_text(), re.DOTALL)[1:] for line in block.splitlines() if line.strip().startswith(".venv/bin/mlc")]
    assert len(commands) == 2
    for command in commands:
        # Same command, smaller images, run against a temporary folder.
        command = command.replace(".venv/bin/mlc", str(BIN / "mlc")).replace("data/target", str(tmp_path / "target")).replace("--height 256", "--height 32")
        run = subprocess.run(command, shell=True, capture_output=True, text=True, check=True)
    report = json.loads(run.stdout)
    assert len(report["rooms"]) == 4 and report["rejected"] == []
