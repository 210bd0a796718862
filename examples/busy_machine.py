"""A machine that is not idle: how much slower harmonicff runs with one core taken by another process.

Times `harmonicff simulate` and `harmonicff fit-surrogate` on an idle machine and beside one plain busy
loop (one core taken), for the thread settings given, and prints the slowdown. With C cores and one
taken, losing that core alone costs C / (C - 1) (2x on 2 cores); more than that is threads waiting on
a core that is not theirs. Run it on a quiet machine:

    python examples/busy_machine.py                      # harmonicff as installed
    python examples/busy_machine.py --env OMP_WAIT_POLICY=ACTIVE --env OMP_WAIT_POLICY=PASSIVE
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BUSY = "while True:\n    pass\n"


def timed(cmd: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--env", action="append", default=[], help="NAME=VALUE for harmonicff (one setting per run)")
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    settings = [dict([e.split("=", 1)]) for e in a.env] or [{}]
    root = Path(tempfile.mkdtemp(prefix="busy-"))
    exe = [sys.executable, "-m", "harmonicff"]
    print(f"{os.cpu_count()} cores; friction, {a.samples} signals", flush=True)
    print("| setting | stage | idle s | one core busy s | ratio |\n|---|---|---|---|---|")
    try:
        for extra in settings:
            env = dict(os.environ, **extra)
            name = " ".join(f"{k}={v}" for k, v in extra.items()) or "as installed"
            times: dict[tuple[str, str], list[float]] = {}
            for rep in range(a.repeats):
                for load in ("idle", "busy"):
                    store = root / f"{load}-{rep}-{abs(hash(name))}"
                    loop = subprocess.Popen([sys.executable, "-c", BUSY]) if load == "busy" else None
                    try:
                        sim = [*exe, "simulate", "--plant", "friction", "--scale", "laptop", "--samples"]
                        t_sim = timed([*sim, str(a.samples), "--quiet", "--store", str(store)], env)
                        timed([*exe, "spectra", "--quiet", "--store", str(store)], env)
                        fit = [*exe, "fit-surrogate", "--plant", "friction", "--scale", "quick", "--quiet"]
                        t_fit = timed([*fit, "--store", str(store)], env)
                    finally:
                        if loop is not None:
                            loop.kill()
                            loop.wait()
                    shutil.rmtree(store, ignore_errors=True)
                    times.setdefault(("simulate", load), []).append(t_sim)
                    times.setdefault(("fit-surrogate", load), []).append(t_fit)
            for stage in ("simulate", "fit-surrogate"):
                idle, busy = min(times[(stage, "idle")]), min(times[(stage, "busy")])
                print(f"| {name} | {stage} | {idle:.1f} | {busy:.1f} | {busy / idle:.2f}x |", flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
