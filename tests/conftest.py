import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one torch thread per test worker (and in the CLI processes it starts): two workers on two cores
    # then share the machine instead of four threads spinning for two cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")
PLANTS = ["friction", "eha"]
# both plants, the EHA's case marked slow: for tests whose EHA case takes 20-50 s and runs the same code
# as the friction case (the default run stays under 10 minutes; `pytest -m slow` runs the EHA's)
PLANTS_EHA_SLOW = ["friction", pytest.param("eha", marks=pytest.mark.slow)]


@pytest.fixture
def store(tmp_path):
    return tmp_path / "store"


# Commands a test may run inside its own process (typer's CliRunner, the same app the console script
# runs): each heavy command's process spends ~2.5 s importing torch and zarr, ~100 times a test run. The
# rest run as processes: a rig command may kill its parent, dask starts workers, bench times itself, and
# a test that changes PYTHONPATH or OMP_NUM_THREADS means a fresh interpreter. The console script itself
# is run by every test that asks for a process, the example scripts, the kill tests and those below.
IN_PROCESS = {"run", "simulate", "spectra", "fit-surrogate", "fit-generator", "validate", "refine", "export",
              "excite", "import", "show", "ls", "verify", "gc", "schema"}  # fmt: skip
IN_PROCESS_ENV = {"COLUMNS", "HARMONICFF_STORE"}  # what os.environ carries into the command as it is
PROCESS_ONLY_OPTIONS = {"--workers", "--scheduler", "--rig-command", "--rig"}
_SESSION_ENV = {k: os.environ.get(k) for k in ("PYTHONPATH", "OMP_NUM_THREADS")}


def cli(*args, store=None, check=None, env=None):
    """Run harmonicff with these arguments (and `--store store`); returns a CompletedProcess (returncode,
    stdout, stderr). A command outside IN_PROCESS, an option of PROCESS_ONLY_OPTIONS or an environment a
    fresh interpreter would read otherwise run the installed console script."""
    argv = [str(a) for a in args] + (["--store", str(store)] if store is not None else [])
    fresh = not argv or argv[0] not in IN_PROCESS or PROCESS_ONLY_OPTIONS & set(argv)
    fresh = fresh or set(env or {}) - IN_PROCESS_ENV
    fresh = fresh or any(os.environ.get(k) != v for k, v in _SESSION_ENV.items())
    p = _console_script(argv, env) if fresh else _in_process(argv, env)
    if check is not None:
        assert p.returncode == check, f"exit {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}"
    return p


def _console_script(argv, env):
    exe = shutil.which("harmonicff")
    cmd = ([exe] if exe else [sys.executable, "-m", "harmonicff"]) + argv
    return subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, **(env or {})), cwd=REPO)


def _in_process(argv, env):
    from typer.testing import CliRunner

    from harmonicff.cli import app

    here, on_sigint = os.getcwd(), signal.getsignal(signal.SIGINT)
    os.chdir(REPO)  # as the console script runs: paths in a test are relative to the repository
    try:
        r = CliRunner().invoke(app, argv, env=env)
    finally:
        os.chdir(here)
        signal.signal(signal.SIGINT, on_sigint)  # a command installs its own Ctrl-C handler
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception  # a crash shows its own traceback, as the process would print it
    return subprocess.CompletedProcess(["harmonicff", *argv], r.exit_code, r.stdout, r.stderr)


def tree_snapshot(path: Path) -> dict:
    if not path.exists():
        return {}
    return {str(p.relative_to(path)): p.stat().st_size for p in sorted(path.rglob("*"))}


class QuickRuns(Mapping):
    """The whole pipeline on the quick scale, per plant, built the first time a test asks for that plant.

    Under xdist the workers share the building: a worker builds, under a lock per plant, a plant no worker
    has built yet into a folder they share, and copies its store into a folder of its own. Built on first
    use, a worker whose first tests need only the friction plant runs them while another builds the EHA's
    (about 90 s against 25), instead of waiting for both. A store is content-addressed, so the copy holds
    the same artifacts; the results are read back from the copy (every stage a cache hit), and what a test
    adds to its store no other worker sees."""

    def __init__(self, tmp_path_factory, shared: Path):
        self._factory, self._shared, self._runs = tmp_path_factory, shared, {}

    def __getitem__(self, plant):
        if plant not in PLANTS:
            raise KeyError(plant)
        if plant not in self._runs:
            from filelock import FileLock

            from harmonicff.pipeline.run import run_all
            from harmonicff.recipes import load_recipe
            from harmonicff.store import Store

            rec, _ = load_recipe(plant, "quick")
            built = self._shared / plant
            with FileLock(str(self._shared / f"{plant}.lock")):
                if not (self._shared / f"{plant}.done").is_file():
                    run_all(rec, Store(built), scale="quick")
                    (self._shared / f"{plant}.done").touch()
            mine = self._factory.mktemp(plant)
            shutil.copytree(built, mine, symlinks=True, dirs_exist_ok=True)
            st = Store(mine)
            self._runs[plant] = (st, rec, run_all(rec, st, scale="quick"))
        return self._runs[plant]

    def __iter__(self):
        return iter(PLANTS)

    def __len__(self):
        return len(PLANTS)


def lineage(store, art) -> dict:
    """An artifact and its ancestors, by stage, through the parents its manifest records."""
    out, todo = {}, [art]
    while todo:
        a = todo.pop()
        out[a.stage] = a
        todo += [store.get(stage, key) for stage, key in a.manifest["parents"].items()]
    return out


def copy_quick_store(quick_runs, plant: str, dst: Path):
    """A copy of the worker's quick store of `plant` holding the quick run's own artifacts and no other.

    The worker's store is shared by every test the worker runs, and some add artifacts to it (a validate of
    a reference file, a refine); a test that edits "the" artifact of a stage in a copy, or reads a stage's
    newest, must find the quick run's, whatever ran before it on that worker (CI failed once on a test
    that edited another test's artifact)."""
    from harmonicff.store import STAGES, Store

    src, _, results = quick_runs[plant]
    own = {(a.stage, a.path.name) for r in results for a in lineage(src, r.artifact).values()}
    shutil.copytree(src.root, dst, symlinks=True)
    for stage in STAGES:
        folder = dst / stage
        for other in folder.iterdir() if folder.is_dir() else ():
            if other.is_dir() and not other.name.startswith(".") and (stage, other.name) not in own:
                shutil.rmtree(other)
    return Store(dst)


@pytest.fixture(scope="session")
def quick_runs(tmp_path_factory, worker_id):
    """The quick pipeline of both plants (`QuickRuns`): quick_runs[plant] is (store, recipe, run_all's
    results), the plant built on its first use in the session."""
    # the workers' base folders share a parent that is this session's alone; without xdist, the parent
    # is shared by every session (pytest-of-USER), so the session's own base folder holds the builds
    base = tmp_path_factory.getbasetemp()
    shared = (base.parent if worker_id.startswith("gw") else base) / "quick_runs_built"
    shared.mkdir(exist_ok=True)
    return QuickRuns(tmp_path_factory, shared)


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
