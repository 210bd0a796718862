"""Time one run to steady state of N paper inputs, in this process (one side of an A/B comparison).

    python examples/settle_ab.py new eha 131072     # label, plant, inputs: the harmonicff on the path settles
                                                    # them (settling.settle, or integrate.settle_with in a
                                                    # checkout before the fixed-slot pool)

examples/settle_ab.sh runs both sides interleaved, each in its own process. The compiled kernel is
warmed on 64 inputs before the clock starts.
"""

import importlib.util
import sys
import time

import torch

from harmonicff.excitation import design
from harmonicff.plants import build_plant
from harmonicff.recipes import load_recipe


def settler(plant, recipe):
    sol, n, h = recipe.solver, recipe.steps_per_period, recipe.grid.harmonics
    if importlib.util.find_spec("harmonicff.settling") is None:  # a checkout before the fixed-slot pool
        from harmonicff.integrate import DTYPES, MultisineInput, settle_with

        return lambda f: settle_with(plant, MultisineInput(f, h, n, DTYPES[sol.dtype], "cpu"), sol, n)
    from harmonicff.integrate import DTYPES
    from harmonicff.periodic_input import MultisineInput
    from harmonicff.settling import SettleRule, settle

    rule = SettleRule.from_solver(sol, n)
    return lambda f: settle(plant, MultisineInput(f, h, n, DTYPES[sol.dtype], "cpu"), rule)


def seconds_to_settle(kind: str, signals: int, **solver_update) -> float:
    """Seconds to settle the paper recipe's first `signals` inputs (its solver with `solver_update`
    applied), after a warm-up on 64 of them."""
    recipe, _ = load_recipe(kind, scale="paper")
    if solver_update:
        recipe = recipe.model_copy(update={"solver": recipe.solver.model_copy(update=solver_update)})
    feats = design(recipe.grid, recipe.excitation.model_copy(update={"samples": signals})).features(
        recipe.grid.harmonics
    )
    run = settler(build_plant(recipe.plant), recipe)
    with torch.no_grad():
        run(feats[:64])
        t0 = time.perf_counter()
        run(feats)
        return time.perf_counter() - t0


def main() -> None:
    which, kind, signals = sys.argv[1], sys.argv[2], int(sys.argv[3])
    seconds = seconds_to_settle(kind, signals)
    print(f"{which} {kind} {signals}: {seconds:.1f} s, {signals / seconds:.0f} traj/s", flush=True)


if __name__ == "__main__":
    main()
