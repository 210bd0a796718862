"""The benchmark's solve_ivp baseline runs to steady state by the recipe's own rule."""

import numpy as np
import pytest
import torch

from harmonicff.bench import numpy_derivative, solve_ivp_to_steady_state
from harmonicff.periodic_input import MultisineInput
from harmonicff.plants import build_plant
from harmonicff.recipes import load_recipe
from harmonicff.settling import SettleRule, settle


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_solve_ivp_baseline_settles_where_our_kernel_does(kind):
    """Same rule, independent integrator: solve_ivp stops within a period of where our RK4 (without
    presettling) stops, and the period it stops on is our recorded one to within the RK4 error."""
    from harmonicff.excitation import design

    rec, _ = load_recipe(kind, "quick")
    rec = rec.model_copy(update={"solver": rec.solver.model_copy(update={"presettle_factor": 1})})
    h, n = rec.grid.harmonics, rec.steps_per_period
    # inputs that settle in 3-5 periods (LSODA costs ~1 s per EHA period here): two, the EHA one
    feats = design(rec.grid, rec.excitation.model_copy(update={"samples": 32})).features(h)
    feats = feats[[8, 19] if kind == "friction" else [8]]
    plant = build_plant(rec.plant)
    ours = settle(plant, MultisineInput(feats, h, n, torch.float64, "cpu"), SettleRule.from_solver(rec.solver, n))
    f = numpy_derivative(rec.plant)
    for i in range(len(feats)):
        periods, y = solve_ivp_to_steady_state(rec, plant, f, feats[i])
        assert abs(periods - (ours.settle_periods[i] + rec.solver.record_periods)) <= 1
        # RK4 at the quick step against LSODA at rtol 1e-8: well inside the settling tolerance
        assert np.abs(y - ours.y[i]).max() < 0.5 * rec.solver.settle_tol


@pytest.mark.parametrize("kind", ["friction", "eha"])
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--batch", "0"], "--batch must be a whole number of trajectories >= 1, got 0"),
        (["--batch", "10000", "--batch", "-5"], "--batch must be a whole number of trajectories >= 1, got -5"),
        (["--ivp-samples", "0"], "--ivp-samples must be a whole number of trajectories >= 1"),
        (["--settle-batch", str(10**12)], "bench at 1,000,000,000,000 trajectories needs about"),
    ],
)
def test_bench_refuses_sizes_it_cannot_run(kind, args, message):
    """A batch of 0 or less ran and timed nothing; 1e12 trajectories died with MemoryError (exit 1)."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    p = CliRunner().invoke(app, ["bench", "--plant", kind, "--scale", "quick", *args])
    assert p.exit_code == 2 and message in p.output and "Traceback" not in p.output, p.output
