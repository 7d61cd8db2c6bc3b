"""The architecture's rules (docs/architecture.md) as tests: the import-linter contracts of
.importlinter (layers, independent schemes, no cycles, what may import fmpy and the build tools),
and no access to another module's private names, tests included."""
from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).parent / "lint-imports"
SCANNED = ("harness", "fmu_src", "tests")
# the one sanctioned read of a private name: the FMU wrapper is the only module that touches
# fmpy's internals (its table of the binary's FMI functions); os._exit is public API
ALLOWED = {("harness/system/fmu.py", "slave._functions"), ("tests/test_harness_cli.py", "os._exit"),
           ("tests/test_harness_master.py", "os._exit")}


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT), "--config", str(cwd / ".importlinter"), "--no-cache"], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_the_import_contracts_hold() -> None:
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout and " kept" in r.stdout


def _copy(tmp_path: Path) -> Path:
    for d in ("harness", "fmu_src"):
        shutil.copytree(ROOT / d, tmp_path / d, ignore=shutil.ignore_patterns("__pycache__", "*.c", "*.h"))
    shutil.copy(ROOT / ".importlinter", tmp_path)
    return tmp_path


def _append(path: Path, line: str) -> None:
    path.write_text(path.read_text() + f"\n{line}\n")


def test_the_contracts_catch_an_upward_import_and_a_cycle(tmp_path: Path) -> None:
    """A copy of the tree with a scheme importing the checks, and with a cycle, breaks them."""
    up = _copy(tmp_path / "up")
    _append(up / "harness/coupling/explicit.py", "from harness.paper import checks  # noqa")
    r = _lint(up)
    assert r.returncode != 0 and "harness layers" in r.stdout and "harness.coupling.explicit -> harness.paper" in r.stdout
    dep = _copy(tmp_path / "schemes")
    _append(dep / "harness/coupling/newton.py", "from harness.coupling import explicit  # noqa")
    r = _lint(dep)
    assert r.returncode != 0 and "independent of each other BROKEN" in r.stdout
    cyc = _copy(tmp_path / "cycle")
    _append(cyc / "harness/system/errors.py", "from harness.system import pair  # noqa")
    r = _lint(cyc)
    assert r.returncode != 0 and "no import cycles between sibling modules BROKEN" in r.stdout
    tools = _copy(tmp_path / "tools")
    _append(tools / "harness/output/results.py", "from fmu_src.tools import mdgen  # noqa")
    r = _lint(tools)
    assert r.returncode != 0 and "never the FMU build tools" in r.stdout
    mpl = _copy(tmp_path / "mpl")
    _append(mpl / "harness/output/plots.py", "import matplotlib.figure  # noqa")
    r = _lint(mpl)
    assert r.returncode != 0 and "harness.output.plots -> matplotlib" in r.stdout


def private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_accesses(path: Path, rel: str) -> list[str]:
    """Imports of private names, and reads of x._name where x is not self/cls and _name is not
    defined in this file (a module's own private names are its own business)."""
    tree = ast.parse(path.read_text())
    own = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))}
    own |= {t.attr for n in ast.walk(tree) if isinstance(n, (ast.Assign, ast.AnnAssign))
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target]) if isinstance(t, ast.Attribute)}
    own |= {t.id for n in ast.walk(tree) if isinstance(n, (ast.Assign, ast.AnnAssign))
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target]) if isinstance(t, ast.Name)}
    modules = {(a.asname or a.name).split(".")[0] for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))
               for a in n.names}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            out += [f"{rel}:{node.lineno}: from {node.module} import {a.name}" for a in node.names if private(a.name)]
        elif isinstance(node, ast.Attribute) and private(node.attr):
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                continue
            text = ast.unparse(node)
            imported = isinstance(node.value, ast.Name) and node.value.id in modules
            if (imported or node.attr not in own) and (rel, text) not in ALLOWED:
                out.append(f"{rel}:{node.lineno}: {text}")
        elif isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) in (
                "setattr", "getattr", "hasattr", "delattr") and len(node.args) >= 2:
            a = node.args[1]
            if isinstance(a, ast.Constant) and isinstance(a.value, str) and private(a.value):
                out.append(f"{rel}:{node.lineno}: {ast.unparse(node)[:80]}")
    return out


def test_no_module_reads_another_modules_private_names() -> None:
    found = [f for d in SCANNED for p in sorted((ROOT / d).rglob("*.py"))
             for f in private_accesses(p, str(p.relative_to(ROOT)))]
    assert not found, "private names used across modules:\n" + "\n".join(found)


def test_the_private_name_scan_catches_each_form(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text("from harness.system.fmu import _checked_description\nimport harness.system.trajectory as t\n"
                   "x = t._q0\ny = obj._functions\nsetattr(t, '_q0', 1)\nself._mine = 1\nz = other._mine\n"
                   "def _q1():\n    pass\nw = t._q1\n")
    got = private_accesses(src, "m.py")
    assert [g.split(": ", 1)[1] for g in got] == [
        "from harness.system.fmu import _checked_description", "t._q0", "obj._functions",
        "setattr(t, '_q0', 1)", "t._q1"], got
