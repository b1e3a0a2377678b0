"""The guides' fenced blocks, and how the tests run them.

A block preceded by ``<!-- exercised-by: tests/X.py NAME -->`` needs a long-running stack (Prefect and
MLflow servers, a Dask cluster): tests/test_docs.py does not run it, X does, through ``run_exercised``
or ``exercised_script`` with the block's NAME. The guide's placeholders (a host, a size) are replaced by
the test's, each of them checked to be in the block, so the commands that run are the ones a reader pastes.
A block preceded by ``<!-- checked-by: tests/X.py NAME -->`` cannot run here (it needs a Docker engine);
X checks what it names.

Other markers: ``<!-- save-as: FILE -->`` (the block is a file that a later block runs) and
``<!-- serves: URL -->`` (a server: started, asked for URL, stopped). The ```json blocks are
examples of outputs and inputs, compared with the real ones.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
BIN = Path(sys.executable).parent
SMALLER = {"--epochs 10": "--epochs 1", "epochs=10": "epochs=1"}
# Markers of blocks that tests/test_docs.py leaves to another test: (test file, block name).
ELSEWHERE = ("exercised-by", "checked-by")


@dataclass(frozen=True)
class Block:
    guide: str
    index: int  # among the guide's fenced blocks
    lang: str
    code: str
    marker: tuple[str, str] | None  # (key, value) of the HTML comment on the line above

    @property
    def runnable(self) -> bool:
        """Run by tests/test_docs.py in its workspace (not by another test)."""
        return self.lang in ("bash", "python") and (self.marker is None or self.marker[0] not in ELSEWHERE)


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
        blocks.append(
            Block(
                guide,
                len(blocks),
                fence.group(1),
                "\n".join(lines[i + 1 : end]) + "\n",
                comment.groups() if comment else None,
            )
        )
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


def json_blocks(guide: str) -> list:
    """The guide's ```json blocks, parsed: examples of what a command prints or reads."""
    return [json.loads(block.code) for block in guide_blocks(guide) if block.lang == "json"]


def same_shape(example, real) -> bool:
    """Same keys at every level and the same kinds of leaves (numbers, strings ...)."""
    if isinstance(example, dict):
        return (
            isinstance(real, dict)
            and example.keys() == real.keys()
            and all(same_shape(example[k], real[k]) for k in example)
        )
    if isinstance(example, (int, float)) and not isinstance(example, bool):
        return isinstance(real, (int, float)) and not isinstance(real, bool)
    return type(example) is type(real)


# --- blocks that other tests run -------------------------------------------------------------


def marked_block(key: str, test: str, name: str) -> Block:
    """The one block of the guides marked ``<!-- KEY: TEST NAME -->``."""
    (block,) = [
        block
        for guide in sorted(path.stem for path in DOCS.glob("*.md"))
        for block in guide_blocks(guide)
        if block.marker == (key, f"{test} {name}")
    ]
    return block


def exercised_script(test: str, name: str, replace: dict[str, str] | None = None) -> str:
    """The block ``exercised-by: TEST NAME`` as a bash script that stops at its first failing command, with the
    guide's placeholders replaced by the test's (``replace``: documented text -> text here)."""
    block = marked_block("exercised-by", test, name)
    script = substituted(block.code)
    for documented, here in (replace or {}).items():
        assert documented in script, f"docs/{block.guide}.md, block {name!r}: no {documented!r} in\n{block.code}"
        script = script.replace(documented, here)
    return "\n".join(f"{command} || exit $?" for command in commands(script)) + "\n"


@dataclass(frozen=True)
class Exercised:
    stdout: str
    stderr: str
    env: dict[str, str]  # the environment the block leaves (its exports and evals), for the blocks after it


def run_exercised(
    test: str, name: str, env: dict[str, str], cwd: Path, replace: dict[str, str] | None = None, timeout: float = 600
) -> Exercised:
    """Run the block ``exercised-by: TEST NAME`` in ``cwd`` as a reader pastes it into one shell; it must succeed."""
    script = exercised_script(test, name, replace)
    with tempfile.TemporaryDirectory() as scratch:
        after = Path(scratch) / "env"
        done = subprocess.run(
            ["bash", "-c", f"{script}env -0 > {after}"],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        assert done.returncode == 0, (
            f"{name}:\n{script}exit {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
        )
        left = dict(item.split("=", 1) for item in after.read_text().split("\0") if "=" in item)
    for shells_own in ("OLDPWD", "SHLVL", "_"):
        left.pop(shells_own, None)
    return Exercised(done.stdout, done.stderr, left)
