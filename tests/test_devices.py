"""Device-agnostic numerics, checked on a CPU-only machine.

torch's default device is set to 'meta' while the kernel runs on 'cpu': any tensor the code creates
without naming its device lands on meta and fails against the CPU tensors. Code that passes this runs
on whichever device it is given, cuda included. Asking for CUDA where there is none is a clear error.
"""

import numpy as np
import pytest
import torch

from harmonicff import excitation
from harmonicff.integrate import DTYPES, simulate_periods
from harmonicff.nets import Surrogate
from harmonicff.periodic_input import MultisineInput
from harmonicff.plants import build_plant
from harmonicff.recipes import load_recipe
from harmonicff.settling import SettleRule, settle

from .conftest import PLANTS, cli, tree_snapshot


def _quick(plant, n=6):
    # a pool of 4 over 6 trajectories (so the refill path runs), one settling period each: seconds, not minutes
    ov = {"excitation": {"samples": n}, "solver": {"chunk_size": 4, "min_settle_periods": 1, "max_settle_periods": 1}}
    rec, _ = load_recipe(plant, "quick", ov)
    des = excitation.design(rec.grid, rec.excitation)
    return rec, des.features(rec.grid.harmonics)


# the EHA twin runs eager EHA periods (~8 s) through the same device-agnostic code: slow
@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_kernel_names_its_device_for_every_tensor(plant):
    rec, feats = _quick(plant)
    p = build_plant(rec.plant)
    n = rec.steps_per_period
    dt = DTYPES[rec.solver.dtype]
    with torch.no_grad():
        ref = settle(p, MultisineInput(feats, rec.grid.harmonics, n, dt, "cpu"), SettleRule.from_solver(rec.solver, n))
        with torch.device("meta"):
            got = settle(
                p, MultisineInput(feats, rec.grid.harmonics, n, dt, "cpu"), SettleRule.from_solver(rec.solver, n)
            )
            y, _, _ = simulate_periods(
                p,
                MultisineInput(feats[:2], rec.grid.harmonics, n, dt, "cpu"),
                dt_s=rec.solver.dt_s,
                steps_per_period=n,
                periods=1,
                samples_per_period=rec.solver.record_samples_per_period,
            )
    np.testing.assert_array_equal(got.y, ref.y)  # the refilled pool, too
    np.testing.assert_array_equal(got.settle_periods, ref.settle_periods)
    assert np.isfinite(y).all()


@pytest.mark.parametrize("plant", PLANTS)
def test_networks_follow_their_inputs_device(plant):
    rec, feats = _quick(plant)
    torch.manual_seed(0)
    f = Surrogate(feats.shape[1], [16, 16], "silu").double()
    x = torch.as_tensor(feats)
    f.fit_scales(x, x, linear=True)
    ref = f(x)
    with torch.device("meta"):
        got = f(x)
    assert got.device.type == "cpu"
    torch.testing.assert_close(got, ref, rtol=0, atol=0)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("plant", PLANTS)
def test_cuda_asked_without_cuda_is_a_clear_error(plant, tmp_path):
    store = tmp_path / "s"
    p = cli("simulate", "--plant", plant, "--scale", "quick", "--samples", "4", "--device", "cuda", store=store)
    assert p.returncode == 2 and "no CUDA device" in p.stderr and "drop --device" in p.stderr
    assert tree_snapshot(store) == {}


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("device", ["tpu", "cuda:x", ""])
def test_a_name_that_is_no_device_is_a_clear_error(plant, device, tmp_path):
    """`--device tpu` and `fit_surrogate(device="tpu")` were torch's RuntimeError listing two dozen back ends;
    the API's fit_surrogate(device="cuda") on a CPU torch was an AssertionError: exit 2 / UserError naming it."""
    from harmonicff.api import fit_surrogate
    from harmonicff.errors import UserError

    store = tmp_path / "s"
    p = cli("simulate", "--plant", plant, "--scale", "quick", "--samples", "4", "--device", device, store=store)
    assert p.returncode == 2 and "cuda[:n]" in p.stderr and repr(device) in p.stderr, p.stderr
    assert tree_snapshot(store) == {}
    rec, _ = load_recipe(plant, "quick")
    spectra = np.zeros((10, rec.grid.n_features))
    for bad in (device, *(["cuda"] if not torch.cuda.is_available() else [])):
        with pytest.raises(UserError, match="--device"):
            fit_surrogate(spectra, spectra, rec, device=bad)
