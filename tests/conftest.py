import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one torch thread per test worker (and in the CLI processes it starts): two workers on two cores
    # then share the machine instead of four threads spinning for two cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")
PLANTS = ["friction", "eha"]


@pytest.fixture
def store(tmp_path):
    return tmp_path / "store"


def cli(*args, store=None, check=None, env=None):
    """Run the installed console script; returns CompletedProcess."""
    exe = shutil.which("harmonicff")
    cmd = [exe] if exe else [sys.executable, "-m", "harmonicff"]
    cmd += [str(a) for a in args]
    if store is not None:
        cmd += ["--store", str(store)]
    e = dict(os.environ, **(env or {}))
    p = subprocess.run(cmd, capture_output=True, text=True, env=e, cwd=REPO)
    if check is not None:
        assert p.returncode == check, f"exit {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}"
    return p


def tree_snapshot(path: Path) -> dict:
    if not path.exists():
        return {}
    return {str(p.relative_to(path)): p.stat().st_size for p in sorted(path.rglob("*"))}


@pytest.fixture(scope="session")
def quick_runs(tmp_path_factory):
    """The whole pipeline on the quick scale, once per test session, for both plants."""
    from harmonicff.pipeline.run import run_all
    from harmonicff.recipes import load_recipe
    from harmonicff.store import Store

    out = {}
    for plant in PLANTS:
        st = Store(tmp_path_factory.mktemp(plant))
        rec, _ = load_recipe(plant, "quick")
        out[plant] = (st, rec, run_all(rec, st, scale="quick"))
    return out


def dump_toml(d: dict, prefix: str = "") -> str:
    """TOML text of a recipe dict (tables after keys), for tests that write an edited recipe."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    out = "\n".join(lines) + "\n"
    for k, v in tables:
        name = f"{prefix}{k}"
        out += f"\n[{name}]\n" + dump_toml(v, name + ".")
    return out
