"""The library is pure: nothing under ``mlc/`` imports the pipeline (``flows``) or its services (Prefect, MLflow).

Architecture section 2: ``mlc`` is a plain library and ``flows`` the thin orchestration on top; the
command line lives in ``flows`` because ``mlc adapt`` runs the flow.
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

MLC = Path(__file__).resolve().parent.parent / "mlc"
FORBIDDEN = {"flows", "prefect", "mlflow"}


def imported_roots(source: str) -> set[str]:
    """The top-level package of every import in ``source``, at any depth (inside functions too)."""
    roots = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_the_scan_sees_imports_inside_functions():
    assert imported_roots("def f():\n    from flows.adapt import adapt\n    import mlflow.client\n") == {
        "flows",
        "mlflow",
    }


def test_no_library_module_imports_the_pipeline():
    offenders = {
        str(path.relative_to(MLC.parent)): sorted(imported_roots(path.read_text()) & FORBIDDEN)
        for path in MLC.rglob("*.py")
    }
    assert {path: roots for path, roots in offenders.items() if roots} == {}


def test_importing_every_library_module_loads_neither_prefect_nor_mlflow():
    program = (
        "import importlib, json, pkgutil, sys, mlc\nnames = [m.name for m in pkgutil.walk_packages(mlc.__path__,"
        " 'mlc.')]\nfor name in names: importlib.import_module(name)\nprint(json.dumps({'modules': len(names),"
        " 'loaded': sorted({m.split('.')[0] for m in sys.modules} & {'flows', 'prefect', 'mlflow'})}))\n"
    )
    run = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=300, check=True)
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["modules"] >= 20 and result["loaded"] == []


# House rules of the code base (issue "A house that reads like its design"): a module a reader can
# hold, and functions whose code (the docstring not counted) fits on a screen unless their
# docstring says why they are long.
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
MAX_SCRIPT_LINES = 500  # a benchmark or a test file: one topic a reader can hold
LONG_REASON = "Long because"


def overlong(source: str) -> list[tuple[str, int]]:
    """The functions of ``source`` with more than MAX_FUNCTION_LINES lines of code (signature and
    body, the docstring left out) whose docstring gives no reason."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            docstring = ast.get_docstring(node)
            length = node.end_lineno - node.lineno + 1
            if docstring is not None and len(node.body) > 1:
                length -= node.body[1].lineno - node.body[0].lineno
            if length > MAX_FUNCTION_LINES and LONG_REASON not in (docstring or ""):
                found.append((node.name, length))
    return found


def test_the_length_check_sees_a_long_function_and_accepts_a_reason():
    def body(lines: int) -> str:
        return "".join(f"    x{i} = {i}\n" for i in range(lines))

    assert overlong(f"def f():\n{body(MAX_FUNCTION_LINES)}") == [("f", MAX_FUNCTION_LINES + 1)]
    assert overlong(f'def f():\n    """{LONG_REASON} it is one kernel."""\n{body(MAX_FUNCTION_LINES)}') == []
    assert (
        overlong(
            f'def f():\n    """A docstring\n    of lines\n    that do not count."""\n{body(MAX_FUNCTION_LINES - 1)}'
        )
        == []
    )


def test_modules_and_functions_stay_readable():
    sources = {
        str(path.relative_to(MLC.parent)): path.read_text()
        for folder in (MLC, MLC.parent / "flows")
        for path in sorted(folder.rglob("*.py"))
    }
    assert {path: source.count("\n") for path, source in sources.items() if source.count("\n") > MAX_MODULE_LINES} == {}
    assert {path: found for path, source in sources.items() if (found := overlong(source))} == {}


def test_benchmarks_and_tests_stay_readable():
    lengths = {
        str(path.relative_to(MLC.parent)): path.read_text().count("\n")
        for folder in (MLC.parent / "benchmarks", MLC.parent / "tests")
        for path in sorted(folder.glob("*.py"))
    }
    assert {path: length for path, length in lengths.items() if length > MAX_SCRIPT_LINES} == {}
