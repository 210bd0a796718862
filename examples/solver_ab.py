"""Settling speed of a plant's paper inputs under other solver backends and pool sizes, side by side.

    python examples/solver_ab.py friction 131072 eager:32768 compile:32768 compile:65536

Each BACKEND:POOL runs in its own process, one after the other (two torch processes at once would slow
each other), with the paper recipe's solver but that backend and pool (`solver.chunk_size`), timed by
`settle_ab.seconds_to_settle` (a compiled kernel is warmed on 64 inputs before the clock starts).
Prints one markdown row per configuration. Run it on a quiet machine.
"""

import subprocess
import sys


def one(plant: str, signals: int, backend: str, pool: int) -> str:
    from settle_ab import seconds_to_settle  # beside this script

    from harmonicff.recipes import load_recipe

    s = seconds_to_settle(plant, signals, backend=backend, chunk_size=pool)
    dtype = load_recipe(plant, scale="paper")[0].solver.dtype
    return f"| {backend} {dtype}, {pool} | {signals} | {s:.1f} | {signals / s:.0f} |"


def main() -> None:
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    if sys.argv[1] == "--one":
        print(one(sys.argv[2], int(sys.argv[3]), sys.argv[4], int(sys.argv[5])), flush=True)
        return
    plant, signals, configs = sys.argv[1], sys.argv[2], sys.argv[3:]
    print("| backend, pool | inputs | seconds | traj/s |\n|---|---|---|---|", flush=True)
    for c in configs:
        backend, pool = c.split(":")
        subprocess.run([sys.executable, __file__, "--one", plant, signals, backend, pool], check=True)


if __name__ == "__main__":
    main()
