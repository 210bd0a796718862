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
        # drawn from the settle batch: 10**6 were cut to its 4096 unsaid, which LSODA took over an hour for
        (["--ivp-samples", str(10**6)], "--ivp-samples 1000000 is more than the --settle-batch (4096)"),
        (["--settle-batch", str(10**12)], "bench at 1,000,000,000,000 trajectories needs about"),
    ],
)
def test_bench_refuses_sizes_it_cannot_run(kind, args, message):
    """A batch of 0 or less ran and timed nothing; 1e12 trajectories died with MemoryError (exit 1)."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    p = CliRunner().invoke(app, ["bench", "--plant", kind, "--scale", "quick", *args])
    assert p.exit_code == 2 and message in p.output and "Traceback" not in p.output, p.output


@pytest.mark.parametrize("kind", ["friction", "eha"])
@pytest.mark.parametrize("case", ["out-is-a-folder", "out-folder-missing", "second-plant-mistyped"])
def test_bench_refuses_before_it_times_anything(kind, case, tmp_path):
    """`--out FOLDER` was an IsADirectoryError traceback after the whole bench (7 min at the README's
    settings); `--plant friction --plant eah` timed friction, then failed on the name. Exit 2, nothing timed."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    args = {
        "out-is-a-folder": (["--out", tmp_path], "is a directory"),
        "out-folder-missing": (["--out", tmp_path / "no" / "b.md"], "does not exist"),
        "second-plant-mistyped": (["--plant", "eah"], "unknown plant 'eah'"),
    }[case]
    p = CliRunner().invoke(app, ["bench", "--plant", kind, "--scale", "quick", "--batch", "8", *map(str, args[0])])
    assert p.exit_code == 2 and args[1] in p.output and "Traceback" not in p.output, p.output
    assert "traj-steps/s" not in p.output and "bench " not in p.output  # nothing was timed, or announced
    assert list(tmp_path.iterdir()) == []
