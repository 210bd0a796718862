"""The Bode view of a design: the BLA of a data set, and local gains dY_k/dU_k of the surrogate and the
plant, checked against a linear system's frequency response and against independent differences."""

import json

import numpy as np
import pytest
import torch
import zarr

from harmonicff.linear_gains import (
    best_linear_approximation,
    bla_of_sums,
    bla_sums,
    complex_linear_part,
    finite_difference_gain,
    perturbed_inputs,
    surrogate_local_gain,
)
from harmonicff.modelio import load_surrogate
from harmonicff.pipeline.common import open_zarr
from harmonicff.playback import play
from harmonicff.recipes import load_recipe
from harmonicff.spectral import analyse, from_complex, sine_features, to_complex

from .conftest import PLANTS


def _random_spectra(rng, n=400, h=5):
    cu = (rng.normal(size=(n, h)) + 1j * rng.normal(size=(n, h))) * (rng.random((n, h)) < 0.5)
    return from_complex(rng.normal(size=n), cu)


def test_the_bla_of_a_linear_map_is_its_gain_and_adds_over_blocks():
    rng = np.random.default_rng(0)
    U = _random_spectra(rng)
    g = rng.normal(size=5) + 1j * rng.normal(size=5)
    dc, cu = to_complex(U)
    Y = from_complex(2.0 * dc, g * cu)
    gain, signals = best_linear_approximation(U, Y)
    np.testing.assert_allclose(gain, g, rtol=1e-13)
    assert signals.tolist() == (np.abs(cu) > 0).sum(axis=0).tolist()
    parts = [bla_sums(U[lo : lo + 77], Y[lo : lo + 77]) for lo in range(0, len(U), 77)]
    blocked, _ = bla_of_sums(*(np.sum(p, axis=0) for p in zip(*parts, strict=True)))
    np.testing.assert_allclose(blocked, gain, rtol=1e-13)
    # a harmonic no signal has: no gain, not a zero one
    U[:, 3:5] = 0.0
    gain, signals = best_linear_approximation(U, Y)
    assert np.isnan(gain[1]) and signals[1] == 0


def test_the_complex_linear_part_of_a_block():
    g = 0.3 - 1.7j  # multiplication by g is [[Re g, -Im g], [Im g, Re g]]
    assert complex_linear_part(np.array([[g.real, -g.imag], [g.imag, g.real]])) == pytest.approx(g, abs=1e-15)
    # a block that answers Re u only: half of it is what a complex scalar can say of it
    assert complex_linear_part(np.array([[1.0, 0.0], [0.0, 0.0]])) == pytest.approx(0.5)


def test_the_plant_local_gain_of_a_linear_friction_motor_is_its_frequency_response():
    """With no Coulomb or Stribeck friction, x'' = a1 u - a1 alpha3 x' - a2 x is linear:
    G(j w) = a1 / (a2 - w^2 + j w a1 alpha3) at every input, whatever the step."""
    rec, _ = load_recipe("friction", "quick", {"plant": {"alpha1": 0.0, "alpha2": 0.0}})
    p, h = rec.plant, rec.grid.harmonics
    u = sine_features(h, [(1, 0.2, 0.3), (3, 0.05, -1.0)])
    step = 0.01 * 0.2
    v, spp = rec.validation, rec.solver.record_samples_per_period
    played = play(rec, np.vstack([u, perturbed_inputs(u, step)]), v.settle_periods + v.measure_periods, spp)
    ys = analyse(played.y[:, -v.measure_periods * spp :], h, v.measure_periods)
    got = finite_difference_gain(ys[0], ys[1:], step)
    w = 2 * np.pi * rec.grid.f0_hz * np.arange(1, h + 1)
    want = p.a1 / (p.a2 - w**2 + 1j * w * p.a1 * p.alpha3)
    np.testing.assert_allclose(got, want, rtol=2e-4)


@pytest.mark.parametrize("plant", PLANTS)
def test_validate_reports_the_bla_and_both_local_gains(quick_runs, plant):
    st, rec, results = quick_runs[plant]
    art = results[0].artifact
    rep = json.loads(art.file("report.json").read_text())
    lg, unit = rep["local_gains"], rep["unit"]
    assert art.file("figures/bode.png").is_file()
    h = rec.grid.harmonics
    assert lg["frequency_hz"] == pytest.approx(list(np.arange(1, h + 1) * rec.grid.f0_hz))
    # the BLA is that of the surrogate's whole spectra artifact
    sur_art = st.resolve(rep["surrogate"], "surrogate")
    spec = open_zarr(st.resolve(sur_art.manifest["parents"]["spectra"], "spectra"))
    ok = spec["usable"][:]
    bla, n = best_linear_approximation(spec["U"][:][ok], spec["Y"][:][ok])
    sur, sp = load_surrogate(sur_art.file("model.pt"))
    s = float(sp["display_scale"])
    np.testing.assert_allclose(lg["bla"]["magnitude"], np.abs(bla) * s, rtol=1e-10)
    assert lg["bla"]["signals"] == n.tolist()
    # the surrogate's dF/dU (autograd) against central differences of F
    g = zarr.open_group(str(art.file("signals.zarr")), mode="r")
    u = g["u_features"][g.attrs["inputs"].index(lg["input"])]
    eps = 1e-6 * max(1.0, float(np.abs(u).max()))
    with torch.no_grad():
        f = lambda x: sur(torch.as_tensor(x[None, :])).numpy()[0]  # noqa: E731
        jac = np.stack([(f(u + eps * e) - f(u - eps * e)) / (2 * eps) for e in np.eye(u.size)], axis=1)
    blocks = np.array([[jac[2 * k + 1 + i, 2 * k + 1 + j] for i in range(2) for j in range(2)] for k in range(h)])
    fd = complex_linear_part(blocks.reshape(h, 2, 2))
    np.testing.assert_allclose(surrogate_local_gain(sur, u), fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())
    np.testing.assert_allclose(lg["surrogate"]["magnitude"], np.abs(fd) * s, rtol=1e-5)
    # the plant's local gain is measured, finite, and where the input acts of the surrogate's size
    plant_mag = np.asarray(lg["plant"]["magnitude"])
    assert np.all(np.isfinite(plant_mag)) and np.all(plant_mag > 0)
    assert 0.2 < plant_mag[0] / (np.abs(fd[0]) * s) < 5.0, (plant_mag, np.abs(fd) * s, unit)
