"""The library is pure: nothing under ``mlc/`` imports the pipeline (``flows``) or its services (Prefect, MLflow).

DESIGN section 2: ``mlc`` is a plain library and ``flows`` the thin orchestration on top; the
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
    assert imported_roots("def f():\n    from flows.adapt import adapt\n    import mlflow.client\n") == {"flows", "mlflow"}


def test_no_library_module_imports_the_pipeline():
    offenders = {str(path.relative_to(MLC.parent)): sorted(imported_roots(path.read_text()) & FORBIDDEN) for path in MLC.rglob("*.py")}
    assert {path: roots for path, roots in offenders.items() if roots} == {}


def test_importing_every_library_module_loads_neither_prefect_nor_mlflow():
    program = (
        "import importlib, json, pkgutil, sys, mlc\n"
        "names = [m.name for m in pkgutil.walk_packages(mlc.__path__, 'mlc.')]\n"
        "for name in names: importlib.import_module(name)\n"
        "print(json.dumps({'modules': len(names), 'loaded': sorted({m.split('.')[0] for m in sys.modules} & {'flows', 'prefect', 'mlflow'})}))\n"
    )
    run = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=300, check=True)
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["modules"] >= 20 and result["loaded"] == []
