"""Settling speed of a plant's paper inputs under other solver backends and pool sizes, side by side.

    python examples/solver_ab.py friction 131072 eager:32768 compile:32768 compile:65536

Each BACKEND:POOL runs in its own process, one after the other (two torch processes at once would slow
each other), with the paper recipe's solver but that backend and pool (`solver.chunk_size`); a compiled
kernel is warmed on 64 inputs before the clock starts. Prints one markdown row per configuration.
Run it on a quiet machine.
"""

import subprocess
import sys
import time


def one(plant: str, signals: int, backend: str, pool: int) -> str:
    import torch

    from harmonicff.excitation import design
    from harmonicff.integrate import DTYPES
    from harmonicff.periodic_input import MultisineInput
    from harmonicff.plants import build_plant
    from harmonicff.recipes import load_recipe
    from harmonicff.settling import SettleRule, settle

    recipe, _ = load_recipe(plant, scale="paper")
    sol = recipe.solver.model_copy(update={"backend": backend, "chunk_size": pool})
    ex = recipe.excitation.model_copy(update={"samples": signals})
    feats = design(recipe.grid, ex).features(recipe.grid.harmonics)
    n, h, m = recipe.steps_per_period, recipe.grid.harmonics, build_plant(recipe.plant)
    rule = SettleRule.from_solver(sol, n)

    def run(f):
        return settle(m, MultisineInput(f, h, n, DTYPES[sol.dtype], "cpu"), rule)

    with torch.no_grad():
        run(feats[:64])
        t0 = time.perf_counter()
        run(feats)
        s = time.perf_counter() - t0
    return f"| {backend} {sol.dtype}, {pool} | {signals} | {s:.1f} | {signals / s:.0f} |"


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
