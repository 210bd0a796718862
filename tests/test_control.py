"""python-control interop: the friction plant written as a control.nlsys (examples/control_plant.py) is
harmonicff's built-in plant to round-off, and an exported feedforward played through
control.input_output_response tracks as validate says."""

import numpy as np
import pytest

control = pytest.importorskip("control")

from harmonicff.pipeline.common import open_zarr  # noqa: E402
from harmonicff.pipeline.export import run_export  # noqa: E402
from harmonicff.pipeline.simulate import run_simulate  # noqa: E402
from harmonicff.pipeline.spectra import run_spectra  # noqa: E402
from harmonicff.plants import build_plant  # noqa: E402
from harmonicff.plants.control_io import NonlinearIOPlant, play_periodic  # noqa: E402
from harmonicff.recipes import load_recipe  # noqa: E402
from harmonicff.references import named_reference  # noqa: E402
from harmonicff.store import Store  # noqa: E402

from .conftest import REPO, dump_toml  # noqa: E402


@pytest.fixture(autouse=True)
def examples_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "examples"))


def control_recipe(tmp_path, **overrides):
    """The quick friction recipe with its plant replaced by the nlsys class."""
    rec, _ = load_recipe("friction", "quick", overrides)
    d = rec.model_dump(mode="json", exclude_none=True)
    d["plant"] = {"kind": "python", "target": "control_plant:ControlFriction", "params": {}, "version": "1"}
    path = tmp_path / "control_friction.toml"
    path.write_text(dump_toml(d))
    return load_recipe(str(path))[0], rec


def test_the_nlsys_friction_plant_gives_the_built_in_spectra(tmp_path):
    ctrl, builtin = control_recipe(tmp_path, excitation={"samples": 96})
    plant = build_plant(ctrl.plant).inner  # a user's class, as the integrator wraps it
    assert isinstance(plant, NonlinearIOPlant) and plant.vectorised
    np.testing.assert_allclose(plant.jacobian_at_rest(), build_plant(builtin.plant).jacobian_at_rest(), rtol=1e-7)
    spectra = {}
    for name, rec in (("control", ctrl), ("builtin", builtin)):
        st = Store(tmp_path / name)
        sim = run_simulate(rec, st)
        spec = open_zarr(run_spectra(st, from_key=sim.artifact.key).artifact)
        spectra[name] = (spec["Y"][:], spec["U"][:])
    (yc, uc), (yb, ub) = spectra["control"], spectra["builtin"]
    np.testing.assert_array_equal(uc, ub)
    assert yb.shape == yc.shape and np.abs(yb).max() > 1e-3  # rad: the spectra are not empty
    assert np.abs(yc - yb).max() <= 1e-6 * np.abs(yb).max()


def test_an_nlsys_with_feedthrough_or_two_inputs_is_refused():
    two_in = control.nlsys(lambda t, x, u, p: -x + u[0] + u[1], lambda t, x, u, p: x, states=1, inputs=2, outputs=1)
    with pytest.raises(ValueError, match="one input, one output"):
        NonlinearIOPlant(two_in, input_unit="V", output_unit="m")
    through = control.nlsys(lambda t, x, u, p: -x + u, lambda t, x, u, p: x + u, states=1, inputs=1, outputs=1)
    with pytest.raises(ValueError, match="depends on u directly"):
        NonlinearIOPlant(through, input_unit="V", output_unit="m")
    one = control.nlsys(lambda t, x, u, p: -x + u, lambda t, x, u, p: x, states=1, inputs=1, outputs=1)
    with pytest.raises(ValueError, match="input_unit and output_unit"):
        NonlinearIOPlant(one)


def test_a_per_trajectory_nlsys_is_looped_and_gives_the_same_derivative():
    import torch
    from control_plant import PARAMS, friction_system

    def scalar_update(t, x, u, p):  # written for one state vector only: float() fails on a batch
        v = float(x[1])
        f = p["alpha1"] * np.tanh(p["beta1"] * v) + p["alpha2"] * (np.tanh(p["beta2"] * v) - np.tanh(p["beta3"] * v))
        return [v, p["a1"] * (float(u[0]) - f - p["alpha3"] * v) - p["a2"] * float(x[0])]

    scalar = control.nlsys(scalar_update, lambda t, x, u, p: x[0:1], states=2, inputs=1, outputs=1, params=PARAMS)
    slow = NonlinearIOPlant(scalar, input_unit="V", output_unit="rad")
    fast = NonlinearIOPlant(friction_system(), input_unit="V", output_unit="rad")
    assert not slow.vectorised and fast.vectorised
    x = torch.as_tensor(np.random.default_rng(0).normal(size=(7, 2)))
    u = torch.linspace(-1, 1, 7, dtype=torch.float64)
    np.testing.assert_allclose(slow.derivative(x, u).numpy(), fast.derivative(x, u).numpy(), rtol=1e-12, atol=1e-12)


def test_an_exported_feedforward_played_through_python_control_tracks_as_validate_says(quick_runs, tmp_path):
    from control_plant import friction_system

    st, rec, results = quick_runs["friction"]
    val = next(r for r in results if r.metrics.reference == "sin10deg").metrics
    ex = run_export(st, out=tmp_path / "ff.csv", rate_hz=1000, ref_name="sin10deg")
    data = np.loadtxt(ex.waveform, delimiter=",", skiprows=1)
    periods = rec.validation.settle_periods + rec.validation.measure_periods + 6  # + margin for the slow pole
    t, y = play_periodic(friction_system(), data[:, 0], data[:, 1], periods, rtol=1e-10, atol=1e-12, max_step=1e-3)
    e_deg = np.degrees(y - named_reference("friction", "sin10deg", rec.grid).on_grid(rec.grid, t))
    # validate integrates the multisine with RK4 at its dt; python-control integrates the 1 kHz samples
    # linearly interpolated with RK45: the two agree to a few thousandths of a degree
    assert np.max(np.abs(e_deg)) == pytest.approx(val.max_abs_error, abs=5e-3)
    assert val.max_abs_error > 0.02  # the quick scale's error is far above that agreement


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("reversed", "evenly spaced and increasing from 0"),  # played as if in order: another signal, exit 0
        ("uneven", "evenly spaced and increasing from 0"),
        ("short u", "1-D of one length"),
        ("nan", "NaN or inf"),
        ("periods 0", "whole number >= 1"),  # was python-control's "State vector is the wrong shape"
    ],
)
def test_play_periodic_refuses_what_is_not_one_sampled_period(case, message):
    """play_periodic reads only t_s[1] - t_s[0]: times out of order or uneven played another input than
    the file's without a word; a short u, NaN or periods = 0 were python-control's or scipy's errors."""
    from control_plant import friction_system

    from harmonicff.errors import UserError

    t = np.arange(100) / 100.0
    u = 0.3 * np.sin(2 * np.pi * t)
    args = {
        "reversed": (t[::-1], u, 2),
        "uneven": (t**2, u, 2),
        "short u": (t, u[:50], 2),
        "nan": (t, np.where(t > 0.5, np.nan, u), 2),
        "periods 0": (t, u, 0),
    }[case]
    with pytest.raises(UserError, match=message):
        play_periodic(friction_system(), *args)
    tt, y = play_periodic(friction_system(), t, u, 2)  # the same period, in order, plays
    assert np.allclose(tt, t, rtol=0, atol=1e-12) and y.shape == u.shape and np.isfinite(y).all()
