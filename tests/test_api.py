"""The Python API: `import harmonicff` stays light, `fit_surrogate` on arrays is the fit-surrogate stage to
the bit, and `design` gives the input export writes and validate played, as an object."""

import subprocess
import sys

import numpy as np
import pytest

import harmonicff as hff
from harmonicff.pipeline.common import open_zarr

from .conftest import PLANTS

NAMED = {"friction": "sin10deg", "eha": "twoharm"}


def test_import_harmonicff_does_not_import_torch_and_names_the_api():
    code = "import sys, harmonicff as h; print('torch' in sys.modules, callable(h.design), 'torch' in sys.modules)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.stdout.split() == ["False", "True", "True"], p.stdout + p.stderr
    assert {"design", "fit_surrogate", "run_all", "run_validate", "Feedforward"} <= set(dir(hff))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        hff.nope  # noqa: B018


@pytest.mark.parametrize("plant", PLANTS)
def test_fit_surrogate_on_arrays_is_the_stage_bit_for_bit(quick_runs, plant):
    st, rec, _ = quick_runs[plant]
    stage = st.latest("surrogate", plant=plant)
    g = open_zarr(st.latest("spectra", plant=plant))
    ok = g["usable"][:]
    fit = hff.fit_surrogate(g["U"][:][ok], g["Y"][:][ok], rec)
    m = stage.manifest["metrics"]
    assert fit.metrics.test_mse == m["test_mse"] and fit.metrics.train_mse == m["train_mse"]
    assert fit.metrics.unit == {"friction": "deg", "eha": "mm"}[plant]
    # the test signals one by one, recomputed from the held-out rows: the mean of them is test_mse
    scale = float(g.attrs["display_scale"])
    each = np.mean(((fit.test_prediction - g["Y"][:][ok][fit.test_rows]) * scale) ** 2, axis=1)
    assert np.mean(each) == pytest.approx(fit.metrics.test_mse, rel=1e-12)
    assert fit.metrics.test_mse_median_signal == pytest.approx(np.median(each), rel=1e-12)
    assert len(each) >= 10  # else [-0:] below would be every signal: the tenth is at least one signal
    tenth = np.sort(each)[-max(1, len(each) // 10) :]
    assert fit.metrics.test_worst_tenth_share == pytest.approx(tenth.sum() / each.sum(), rel=1e-12)
    assert m["test_mse_median_signal"] == fit.metrics.test_mse_median_signal
    from harmonicff.modelio import load_surrogate

    model, _ = load_surrogate(stage.file("model.pt"))
    U = g["U"][:][ok][:5]
    import torch

    saved = model.state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in fit.model.state_dict().items())  # the same weights, bitwise
    with torch.no_grad():
        np.testing.assert_allclose(fit.predict(U), model(torch.as_tensor(U)).numpy(), rtol=1e-13, atol=0)


def test_fit_surrogate_refuses_arrays_that_do_not_fit(quick_runs):
    _, rec, _ = quick_runs["friction"]
    nf = rec.grid.n_features
    with pytest.raises(hff.UserError, match=f"must both be \\(N, {nf}\\)"):
        hff.fit_surrogate(np.zeros((20, nf + 1)), np.zeros((20, nf + 1)), rec)
    U = np.random.default_rng(0).normal(size=(20, nf))
    with pytest.raises(hff.UserError, match="must both be"):
        hff.fit_surrogate(U, U[:10], rec)
    bad = U.copy()
    bad[3, 2] = np.nan
    with pytest.raises(hff.UserError, match="1 row\\(s\\) of U or Y hold NaN"):
        hff.fit_surrogate(bad, U, rec)
    with pytest.raises(hff.UserError, match="at least 10"):
        hff.fit_surrogate(U[:5], U[:5], rec)
    with pytest.raises(hff.UserError, match="U and Y must be arrays of numbers"):  # was numpy's ValueError
        hff.fit_surrogate(np.full((20, nf), "a", dtype=object), U, rec)
    with pytest.raises(hff.UserError, match="U and Y must be arrays of numbers"):
        hff.fit_surrogate(U, [[1.0], [1.0, 2.0]], rec)  # ragged


@pytest.mark.parametrize("plant", PLANTS)
def test_design_is_the_input_export_writes_and_validate_played(quick_runs, tmp_path, plant):
    import matplotlib

    matplotlib.use("Agg")
    from harmonicff.pipeline.export import run_export

    st, rec, results = quick_runs[plant]
    ref = NAMED[plant]
    ff = hff.design(st, ref_name=ref)
    val = next(r for r in results if r.metrics.reference == ref)
    assert ff.metrics["max_abs_error"] == val.metrics.max_abs_error and ff.reference.name == ref
    # the input validate played: its u.csv is one period at the recorded rate
    spp = rec.solver.record_samples_per_period
    played = np.loadtxt(val.artifact.file("u.csv"), delimiter=",", skiprows=1)
    np.testing.assert_allclose(
        ff.waveform(spp * rec.grid.f0_hz)[1], played[:, 1], rtol=0, atol=1e-9 * np.abs(played).max()
    )
    t, u = ff.waveform(1000.0)
    ex = run_export(st, out=tmp_path / "u.csv", rate_hz=1000.0, ref_name=ref)
    data = np.loadtxt(ex.waveform, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(data[:, 0], t)
    np.testing.assert_allclose(data[:, 1], u, rtol=1e-15, atol=1e-15 * np.abs(u).max())
    assert len(t) == 1000 / rec.grid.f0_hz and ff.input_unit == {"friction": "V", "eha": "A"}[plant]
    fig = ff.plot()
    assert len(fig.axes) == 2 and ref in fig.axes[1].get_ylabel()
    with pytest.raises(hff.UserError, match="whole number of samples"):
        ff.waveform(1234.5)


def test_the_api_reference_builds_from_the_docstrings(tmp_path):
    """What CI publishes: pdoc's pages of the API, each public function with its numpydoc parameters."""
    pytest.importorskip("pdoc")
    mods = ["harmonicff.api", "harmonicff.feedforward", "harmonicff.results", "harmonicff.plants.control_io"]
    p = subprocess.run([sys.executable, "-m", "pdoc", *mods, "-o", str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    api = (tmp_path / "harmonicff" / "api.html").read_text()
    for name in ("fit_surrogate", "design", "run_all", "run_validate", "Feedforward"):
        assert f'id="{name}"' in api, name
    assert "Parameters" in api and "SurrogateFit" in api
    ff = (tmp_path / "harmonicff" / "feedforward.html").read_text()
    assert all(f'id="Feedforward.{m}"' in ff for m in ("waveform", "to_csv", "to_mat", "to_c_header", "plot"))


@pytest.mark.parametrize("call", ["design", "run_validate", "run_refine", "run_export"])
def test_a_task_is_named_by_exactly_one_reference_and_known_keywords_only(tmp_path, call):
    """The four names of a task are one declaration (TaskNames): a misspelt keyword is the TypeError Python
    gives any function, not a name silently dropped; no reference, or two, is a UserError saying so."""
    from harmonicff.pipeline.refine import run_refine
    from harmonicff.store import Store

    fn = {"design": hff.design, "run_validate": hff.run_validate, "run_refine": run_refine}.get(call)
    extra = {}
    if fn is None:
        from harmonicff.pipeline.export import run_export as fn

        extra = {"out": tmp_path / "u.csv", "rate_hz": 1000.0}
    store = Store(tmp_path / "empty")
    with pytest.raises(TypeError, match="unexpected keyword argument 'ref'"):
        fn(store, ref="sin10deg", **extra)
    with pytest.raises(hff.UserError, match="give exactly one of --ref NAME or --ref-file FILE"):
        fn(store, **extra)
    with pytest.raises(hff.UserError, match="give exactly one of --ref NAME or --ref-file FILE"):
        fn(store, ref_name="sin10deg", ref_file=tmp_path / "r.toml", **extra)
    assert not (tmp_path / "empty").exists() or not any((tmp_path / "empty").rglob("manifest.json"))
