"""Every artifact's zarr arrays open in xarray as labelled data: time in s, harmonic frequency in Hz.

The coordinates are checked against the grid (t = n T / N, f = k f0) and against the arrays the code
itself reads, for each stage that writes arrays, on both plants.
"""

import numpy as np
import pytest

from harmonicff.pipeline.importing import run_import
from harmonicff.rigfiles import write_recordings

from .conftest import PLANTS

xr = pytest.importorskip("xarray")


def _open(path):
    return xr.open_zarr(str(path), consolidated=False)


def _packed_harmonics(n_features: int) -> np.ndarray:
    """k of each packed column [DC, Re c1, Im c1, ...], written out by hand."""
    return np.array([0] + [k for k in range(1, (n_features - 1) // 2 + 1) for _ in range(2)])


@pytest.mark.parametrize("plant", PLANTS)
def test_data_spectra_and_validate_arrays_are_labelled(quick_runs, plant, tmp_path):
    st, rec, results = quick_runs[plant]
    f0, spp, h = rec.grid.f0_hz, rec.solver.record_samples_per_period, rec.grid.harmonics
    sim = st.latest("simulate", plant)
    ds = _open(sim.file("data.zarr"))
    n_rec = ds.sizes["time"]
    # t_s labels time on u and y, and is the recorded window's n T / N
    for name in ("u", "y"):
        assert ds[name].dims == ("sample", "time")
        np.testing.assert_allclose(ds[name].coords["t_s"].values, np.arange(n_rec) / (spp * f0), rtol=0, atol=1e-12)
    assert ds["amplitude"].coords["bin_frequency_hz"].values.tolist() == [k * f0 for k in rec.grid.bins]
    assert ds["bins"].values.tolist() == rec.grid.bins
    assert ds["t_s"].attrs["unit"] == "s" and ds["bin_frequency_hz"].attrs["unit"] == "Hz"
    # selecting by the coordinate gives the same numbers as the raw arrays
    i = n_rec // 3
    np.testing.assert_array_equal(
        ds["y"].swap_dims(time="t_s").sel(t_s=ds["t_s"].values[i]).values, ds["y"].values[:, i]
    )

    spec = _open(st.latest("spectra", plant).file("data.zarr"))
    k = _packed_harmonics(2 * h + 1)
    for name in ("U", "Y"):
        assert spec[name].coords["feature_harmonic"].values.tolist() == k.tolist()
        np.testing.assert_allclose(spec[name].coords["feature_frequency_hz"].values, k * f0, rtol=1e-15)
    assert spec["active"].coords["bin_frequency_hz"].values.tolist() == [k * f0 for k in rec.grid.bins]

    val = _open(results[-1].artifact.file("signals.zarr"))
    assert val["u"].dims == ("input", "time") and "t_s" in val["u"].coords and "t_s" in val["y_ref"].coords
    assert val["u_features"].coords["feature_harmonic"].values.tolist() == k.tolist()
    assert val["u"].attrs["unit"] == ("V" if plant == "friction" else "A")


@pytest.mark.parametrize("plant", PLANTS)
def test_imported_recordings_are_labelled(quick_runs, plant, tmp_path):
    st, rec, _ = quick_runs[plant]
    g = _open(st.latest("simulate", plant).file("data.zarr"))
    u, y = g["u"].values[:8], g["y"].values[:8]
    rate = rec.solver.record_samples_per_period * rec.grid.f0_hz
    t = [np.arange(u.shape[1]) / rate] * len(u)
    units = {"input_unit": g["u"].attrs["unit"], "output_unit": g["y"].attrs["unit"]}
    write_recordings(tmp_path, ids=range(len(u)), t_s=t, u=u, y=y, rate_hz=rate, **units)
    ds = _open(run_import(tmp_path, st, recipe=rec).artifact.file("data.zarr"))
    np.testing.assert_allclose(ds["u"].coords["t_s"].values, t[0], rtol=0, atol=1e-12)
    # the SNR per harmonic runs over k = 0..H, whatever the grid's design bins are
    hz = ds["snr_db_bin_y"].coords["harmonic_frequency_hz"].values
    np.testing.assert_allclose(hz, np.arange(rec.grid.harmonics + 1) * rec.grid.f0_hz, rtol=1e-15)
