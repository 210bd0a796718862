"""Grey-box calibration of a rough model: the parameters it fits are the plant's own when the recordings
come from that plant (an exact answer the fit must find from 20 % off), and hostile inputs are refused."""

import numpy as np
import pytest

from harmonicff.calibration import calibrate_plant
from harmonicff.errors import UserError
from harmonicff.playback import play
from harmonicff.recipes import load_recipe
from harmonicff.spectral import analyse

ROUGH = {  # the rig-time study's prior: the parameters that matter 20 % off
    "friction": {"a1": 1.2, "a2": 0.8},
    "eha": {"beta": 0.8, "P_s": 1.2, "C_d": 0.8},
}


def recorded(rec, n: int, seed: int = 0):
    """n multisine inputs inside the recipe's excitation ranges and the plant's steady output spectra."""
    rng = np.random.default_rng(seed)
    h = rec.grid.harmonics
    top = rec.excitation.ac_amplitude[1]
    U = np.zeros((n, 2 * h + 1))
    for k in (1, 2, 3):
        amp, ph = rng.uniform(0.2, 1.0, n) * top / k, rng.uniform(0, 2 * np.pi, n)
        U[:, 2 * k - 1], U[:, 2 * k] = amp * np.cos(ph), amp * np.sin(ph)
    spp = rec.solver.record_samples_per_period
    y = play(rec, U, rec.solver.max_settle_periods, spp, until_steady=True).y
    return U, analyse(y[:, -spp:], h, 1)


@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_the_plants_own_parameters_are_found_from_20_percent_off(plant):
    rec, _ = load_recipe(plant, "quick")
    U, Y = recorded(rec, 6)
    true = {n: float(getattr(rec.plant, n)) for n in ROUGH[plant]}
    start = {n: true[n] * f for n, f in ROUGH[plant].items()}
    cal = calibrate_plant(rec, start, U, Y)
    for n in true:
        assert cal.params[n] == pytest.approx(true[n], rel=0.01), (n, cal.params[n] / true[n])
    assert cal.rms_fitted < cal.rms_start / 20 and cal.start == start and cal.signals == 6
    assert not cal.at_bound and cal.evaluations >= 1 + len(true)


@pytest.mark.slow  # 20 s quiet: a calibration that ends at its bound (the default run keeps the friction fit)
def test_a_bound_too_tight_for_the_plant_is_said():
    rec, _ = load_recipe("friction", "quick")
    U, Y = recorded(rec, 3)
    cal = calibrate_plant(rec, {"a1": rec.plant.a1 * 1.5}, U, Y, max_ratio=1.2, max_evaluations=16)
    assert cal.at_bound == ("a1",) and cal.params["a1"] == pytest.approx(rec.plant.a1 * 1.5 / 1.2, rel=1e-9)
    assert cal.evaluations <= 16  # the plays asked for, Jacobians included


@pytest.mark.parametrize(
    ("start", "shape", "message"),
    [
        ({}, (4, 7), "at least one parameter"),
        ({"a1": -1.0}, (4, 7), "parameters > 0"),
        ({"a1": float("nan")}, (4, 7), "parameters > 0"),
        ({"a1": 300.0}, (0, 7), "one shape"),
        ({"no_such": 1.0}, (4, 7), "unknown plant parameter"),
    ],
)
def test_what_cannot_be_calibrated_is_refused(start, shape, message):
    rec, _ = load_recipe("friction", "quick")
    U = np.zeros(shape)
    with pytest.raises(UserError, match=message):
        calibrate_plant(rec, start, U, U.copy())
