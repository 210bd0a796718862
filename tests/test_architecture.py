"""The package keeps the shape docs/architecture.md describes: layers import downwards only, no cycle,
short functions, a thin CLI, one lifecycle for every stage. Read from the source with `ast`."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "harmonicff"

# modules that do numerics: no store, no stage, no CLI, no file formats (no I/O inside the numerics)
NUMERICS = {
    "spectral",
    "objective",
    "periodic_input",
    "integrate",
    "settling",
    "excitation",
    "nets",
    "training",
    "polish",
    "recording",
    "linear_gains",
    "plants",
    "plants.base",
    "plants.friction",
    "plants.eha",
    "plants.rig",
}
FRONT_ENDS = {
    "cli", "cli_app", "cli_options", "cli_campaign", "cli_tools", "terminal", "__main__",
    "bench", "distributed", "rig_process", "opcua", "api",
}  # fmt: skip


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = list(p.relative_to(PKG).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules `name` imports, at module level or inside functions."""
    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    deps = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = pkg[: len(pkg) - (node.level - 1)] + ([node.module] if node.module else [])
            mod = ".".join(p for p in base if p)
            for alias in node.names:
                full = f"{mod}.{alias.name}" if mod else alias.name
                deps.add(full if full in modules else mod)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("harmonicff"):
            deps.add(node.module.removeprefix("harmonicff").lstrip("."))
    return {d for d in deps if d != name}


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def test_no_import_cycle(graph):
    seen, done, cycle = set(), set(), []

    def visit(node, stack):
        if node in done:
            return
        if node in seen:
            cycle.append(stack[stack.index(node) :] + [node])
            return
        seen.add(node)
        for dep in graph.get(node, ()):
            visit(dep, stack + [node])
        done.add(node)

    for node in graph:
        visit(node, [])
    assert not cycle, " -> ".join(cycle[0])


def test_layers_import_downwards_only(graph):
    wrong = []
    for name, deps in graph.items():
        for dep in deps:
            top = dep.split(".")[0]
            if name in NUMERICS and (top in {"pipeline", "store", "report", "rigfiles"} or dep in FRONT_ENDS):
                wrong.append(f"{name} (numerics) imports {dep}")
            if name.startswith("pipeline") and dep in FRONT_ENDS:
                wrong.append(f"{name} (a stage) imports {dep} (a front end)")
            if name not in FRONT_ENDS and not name.startswith("pipeline") and name != "" and top == "pipeline":
                wrong.append(f"{name} imports the stage module {dep}")
    assert not wrong, wrong
    assert "plants" not in {d.split(".")[0] for d in graph["schemas"]}  # schemas describe, they build nothing


def test_no_function_longer_than_100_lines_and_a_thin_cli():
    long = []
    for path in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > 100:
                    long.append(f"{path.relative_to(PKG)}:{node.name} ({n} lines)")
    assert not long, long
    assert len((PKG / "cli.py").read_text().splitlines()) < 400


def test_every_stage_commits_through_the_one_lifecycle():
    """Only lifecycle.run_stage takes a key's lock, builds in a temporary folder and commits."""
    callers = {}
    for path in (PKG / "pipeline").glob("*.py"):
        text = path.read_text()
        for call in ("store.commit(", "store.lock(", "store.temp_folder("):
            if call in text:
                callers.setdefault(call, []).append(path.name)
    assert callers == {c: ["lifecycle.py"] for c in ("store.commit(", "store.lock(", "store.temp_folder(")}


def test_every_module_imports_where_there_is_no_fcntl():
    """Windows has no fcntl: the store locks through filelock, and nothing in the package imports a
    POSIX-only module at import time (bench's `resource` is imported by `harmonicff bench` alone)."""
    import subprocess
    import sys

    code = (
        "import sys, importlib, pkgutil\n"
        "sys.modules['fcntl'] = None\n"
        "import harmonicff\n"
        "bad = []\n"
        "for m in pkgutil.walk_packages(harmonicff.__path__, 'harmonicff.'):\n"
        "    if m.name in ('harmonicff.__main__', 'harmonicff.bench'):\n"
        "        continue\n"
        "    try:\n"
        "        importlib.import_module(m.name)\n"
        "    except ImportError as exc:\n"
        "        bad.append(f'{m.name}: {exc}')\n"
        "print(len(bad), bad)\n"
    )
    p = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.startswith("0 "), p.stdout + p.stderr
    # the store locks through filelock; the one flock is a rig folder's, which a rig command inherits
    # (rig_lock: taken only where os.name is "posix", imported in the function that takes it)
    naming = sorted(f.name for f in PKG.rglob("*.py") if "fcntl" in f.read_text())
    assert naming == ["rig_lock.py"]
    tree = ast.parse((PKG / "rig_lock.py").read_text())
    assert not [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom) and "fcntl" in ast.dump(n)]
