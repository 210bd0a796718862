"""`harmonicff simulate` end to end against plain batched numpy RK4 over 3 periods of the same inputs.

    python examples/simulate_vs_numpy.py friction 100000

numpy (float64, blocks of 10 000, `bench.numpy_rk4_period`) integrates 3 periods of each of the paper
recipe's first N design inputs from rest; then `harmonicff simulate --plant PLANT --scale paper --samples
N` runs in a fresh store, in its own process, timed from the outside (imports, compile, settling and the
zarr writes included). Run it on a quiet machine.
"""

import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from harmonicff.bench import numpy_derivative, numpy_rk4_period
from harmonicff.excitation import design
from harmonicff.plants import build_plant
from harmonicff.recipes import load_recipe
from harmonicff.spectral import synthesis_matrix


def numpy_seconds(plant: str, n_inputs: int, periods: int = 3, block: int = 10000) -> float:
    rec, _ = load_recipe(plant, scale="paper")
    feats = design(rec.grid, rec.excitation.model_copy(update={"samples": n_inputs})).features(rec.grid.harmonics)
    n, h = rec.steps_per_period, rec.grid.harmonics
    f, m = numpy_derivative(rec.plant), build_plant(rec.plant)
    basis = synthesis_matrix(h, 2 * np.pi * np.arange(2 * n) / (2 * n))
    t0 = time.perf_counter()
    for i in range(0, n_inputs, block):
        rows = feats[i : i + block]
        table = basis @ rows.T
        x = m.rest_state(len(rows), torch.float64, "cpu").numpy()
        for _ in range(periods):
            x = numpy_rk4_period(f, x, table, rec.solver.dt_s)
    return time.perf_counter() - t0


def simulate_seconds(plant: str, n_inputs: int) -> float:
    with tempfile.TemporaryDirectory() as store:
        argv = [sys.executable, "-m", "harmonicff", "simulate", "--plant", plant, "--scale", "paper"]
        argv += ["--samples", str(n_inputs), "--store", store, "--quiet"]
        t0 = time.perf_counter()
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    plant, n_inputs = sys.argv[1], int(sys.argv[2])
    a = numpy_seconds(plant, n_inputs)
    b = simulate_seconds(plant, n_inputs)
    print(f"{plant}, {n_inputs} inputs: numpy RK4 3 periods {a:.1f} s, harmonicff simulate {b:.1f} s, {a / b:.2f}x")
