"""The guides' fenced blocks, and the proof that a block needing a long-running stack is one its test runs.
A block preceded by ``<!-- exercised-by: tests/X.py -->`` needs a long-running stack (Prefect and
MLflow servers, a Dask cluster, Docker); it is not run here, but each of its commands must be one
that X runs, in one of these normalised forms:

- an argument list of X (``[str(BIN / "prefect"), "deployment", "run", ...]``, ``stack + ["start"]``)
  or a command line, commented or not, of a file X reads or runs (``infra/stack.sh`` ...): the
  documented words are its first words, where X's interpolations (``f"data_dir={data}"``,
  ``"$MLC_WORK_POOL"`` without a default) stand for anything;
- ``mlc adapt ...``: a ``run_adapt(...)`` call of X that gets every option the command gives, the
  options mapped to ``run_adapt``'s arguments as ``flows/cli.py`` passes them;
- ``export NAME=...``: X or its files read NAME; ``eval "$(CMD)"``: CMD; ``A && B``: A and B.

Other markers: ``<!-- save-as: FILE -->`` (the block is a file that a later block runs) and
``<!-- serves: URL -->`` (a server: started, asked for URL, stopped). The ```json blocks are
examples of outputs and inputs, compared with the real ones.
"""

from __future__ import annotations

import ast
import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
BIN = Path(sys.executable).parent
SMALLER = {"--epochs 10": "--epochs 1", "epochs=10": "epochs=1"}
# What each exercising test reads or runs besides itself.
RUNS = {
    "tests/test_stack.py": ("infra/stack.sh", "infra/prefect.yaml"),
    "tests/test_infra.py": ("infra/prefect.yaml", "infra/docker-compose.yml", "infra/stack.sh", "infra/Dockerfile"),
    "tests/test_serving.py": ("flows/servers.py",),
}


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


# --- blocks exercised by other tests ------------------------------------------------------------


def exercising_sources(test: str) -> dict[str, str]:
    """The test file and the files it reads, runs or imports (RUNS), each of them named by the test or by a file
    before it (by its file name, or by its module's name)."""
    sources = {test: (REPO / test).read_text()}
    for path in RUNS[test]:
        module = path.removesuffix(".py").replace("/", ".")
        assert any(Path(path).name in text or module in text for text in sources.values()), (
            f"{test} neither names nor runs {path}"
        )
        sources[path] = (REPO / path).read_text()
    return sources


def word_pattern(node: ast.expr) -> str | None:
    """A regular expression for the word a Python expression builds (an interpolation matches anything)."""
    if isinstance(node, ast.Constant):
        return re.escape(node.value) if isinstance(node.value, str) else None
    if isinstance(node, ast.JoinedStr):
        return "".join(re.escape(part.value) if isinstance(part, ast.Constant) else ".*" for part in node.values)
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "str" and len(node.args) == 1:
        return word_pattern(node.args[0])
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):  # pathlib: REPO / "infra" / "stack.sh"
        left, right = word_pattern(node.left), word_pattern(node.right)
        return None if left is None or right is None else f"{left}/{right}"
    if isinstance(node, (ast.Name, ast.Attribute, ast.Subscript)):
        return ".*"
    return None


def argv_pattern(node: ast.expr, lists: dict[str, ast.List]) -> list[str] | None:
    """The argument list a Python expression builds: a list of words, names of such lists, and their sums."""
    if isinstance(node, ast.Name) and node.id in lists:
        return argv_pattern(lists[node.id], lists)
    if isinstance(node, ast.List):
        words = [word_pattern(element) for element in node.elts]
        return words if words and None not in words else None
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        left, right = argv_pattern(node.left, lists), argv_pattern(node.right, lists)
        return None if left is None or right is None else left + right
    return None


def python_forms(source: str) -> list[list[str]]:
    tree = ast.parse(source)
    lists = {
        n.targets[0].id: n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Assign)
        and len(n.targets) == 1
        and isinstance(n.targets[0], ast.Name)
        and isinstance(n.value, ast.List)
    }
    forms = [argv_pattern(node, lists) for node in ast.walk(tree) if isinstance(node, (ast.List, ast.BinOp))]
    return [form for form in forms if form]


def shell_word_pattern(word: str, defaults: dict[str, str], depth: int = 0) -> str:
    """A regular expression for a shell word: variables with a default in the file expanded, others match anything."""
    pieces, position = [], 0
    for match in re.finditer(r"\$\{(\w+)[^}]*\}|\$(\w+)|\$\([^)]*\)", word):
        pieces.append(re.escape(word[position : match.start()]))
        name = match.group(1) or match.group(2)
        pieces.append(
            shell_word_pattern(defaults[name], defaults, depth + 1) if name in defaults and depth < 5 else ".*"
        )
        position = match.end()
    return "".join(pieces) + re.escape(word[position:])


def shell_forms(text: str) -> list[list[str]]:
    """Every command a shell, YAML or Dockerfile line gives, commented or not, from each of its words on."""
    defaults = dict(re.findall(r'(\w+)="\$\{\w+:-([^}]*)\}"', text))
    forms = []
    for line in text.splitlines():
        try:
            words = shlex.split(line.strip().lstrip("#"))
        except ValueError:
            continue
        segment: list[str] = []
        for word in [*words, "&&"]:
            if word in ("&&", "||", ";", ";;", "|"):
                forms += [[shell_word_pattern(w, defaults) for w in segment[i:]] for i in range(len(segment))]
                segment = []
            else:
                segment.append(word)
    return forms


def adapt_arguments() -> dict[str, int | str]:
    """``mlc adapt``'s parameters -> the ``run_adapt`` argument (position or keyword) that flows/cli.py passes them
    as."""
    tree = ast.parse((REPO / "flows" / "cli.py").read_text())
    function = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "adapt")
    (call,) = [n for n in ast.walk(function) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "run_adapt"]
    parameters = {a.arg for a in function.args.args}
    targets: dict[str, int | str] = {}
    for target, value in [*enumerate(call.args), *((k.arg, k.value) for k in call.keywords)]:
        for name in {n.id for n in ast.walk(value) if isinstance(n, ast.Name)} & parameters:
            targets[name] = target
    return targets


def adapt_is_exercised(words: list[str], test_source: str) -> bool:
    """``mlc adapt ...`` in the normal form of a ``run_adapt`` call of the test: every option given reaches it."""
    import typer

    from flows.cli import app

    params = typer.main.get_command(app).commands["adapt"].params
    by_option = {opt: p for p in params for opt in p.opts}
    (argument,) = [p for p in params if p.param_type_name == "argument"]
    given: dict[str, str | None] = {}
    rest = iter(words[2:])
    for word in rest:
        param = by_option[word] if word.startswith("--") else argument  # an option the CLI does not know fails here
        given[param.name] = word if param is argument else None if param.is_flag else next(rest)
    targets = adapt_arguments()
    flags = {p.name for p in params if getattr(p, "is_flag", False)}
    assert set(given) <= set(targets) | flags, (
        f"mlc adapt passes {set(given) - set(targets) - flags} to run_adapt as nothing"
    )

    def gets(call: ast.Call, name: str) -> bool:
        target = targets.get(name)
        if target is None:  # an output flag (--json)
            return True
        if isinstance(target, int):
            fixed = call.args[target] if target < len(call.args) else None
            return fixed is not None and (not isinstance(fixed, ast.Constant) or fixed.value == given[name])
        return target in {k.arg for k in call.keywords}

    calls = [
        n
        for n in ast.walk(ast.parse(test_source))
        if isinstance(n, ast.Call) and getattr(n.func, "id", getattr(n.func, "attr", None)) == "run_adapt"
    ]
    return any(all(gets(call, name) for name in given) for call in calls)


def exercised(command: str, sources: dict[str, str]) -> list[str]:
    """The parts of a (substituted) documented command that the sources do not run; empty when all are.

    ``sources``: the exercising test first, then the files it reads or runs."""
    words = shlex.split(command)
    if "&&" in words:
        parts, part = [], []
        for word in [*words, "&&"]:
            if word == "&&":
                parts.append(shlex.join(part))
                part = []
            else:
                part.append(word)
        return [missing for part in parts for missing in exercised(part, sources)]
    if words[0] == "export":
        return [
            w
            for w in words[1:]
            if not any(re.search(rf"\b{re.escape(w.split('=', 1)[0])}\b", text) for text in sources.values())
        ]
    if words[0] == "eval" and len(words) == 2 and words[1].startswith("$(") and words[1].endswith(")"):
        return exercised(words[1][2:-1], sources)
    if Path(words[0]).name == "mlc" and words[1:2] == ["adapt"]:
        return [] if adapt_is_exercised(words, next(iter(sources.values()))) else [command]
    forms = [
        form
        for path, text in sources.items()
        for form in (python_forms(text) if path.endswith(".py") else shell_forms(text))
    ]
    forms = [form for form in forms if form[0].replace(".*", "")]  # a command names its program
    matches = any(len(form) >= len(words) and all(re.fullmatch(f, w) for f, w in zip(form, words)) for form in forms)
    return [] if matches else [command]


def check_exercised(guide: str) -> list[Block]:
    """Each ``exercised-by`` block of a guide: every command is one its test runs. Returns those blocks."""
    marked = [b for b in guide_blocks(guide) if b.marker and b.marker[0] == "exercised-by"]
    for block in marked:
        sources = exercising_sources(block.marker[1])
        for command in commands(block.code):
            assert not exercised(substituted(command), sources), (
                f"docs/{guide}.md: {command!r} is not run by {block.marker[1]} or {', '.join(RUNS[block.marker[1]])}"
            )
    return marked
