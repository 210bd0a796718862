"""refine (iterative learning on the plant) and export (waveform, C table, TorchScript generator)."""

import json

import numpy as np
import pytest
import torch

from harmonicff.errors import UserError
from harmonicff.integrate import simulate_periods
from harmonicff.modelio import load_generator
from harmonicff.periodic_input import SampledInput
from harmonicff.pipeline.export import run_export
from harmonicff.pipeline.refine import run_refine
from harmonicff.plants import build_plant

from .conftest import PLANTS, cli

NAMED_REFS = {"friction": "sin10deg", "eha": "twoharm"}

# the paper's per-component error figures: 1 % of them is what refine must reach. The README shows it within
# 5 trials at the laptop scale (1e-8 deg, 5e-8 mm); the quick scale's rough surrogate (800 signals) gets 8.
PAPER = {"sin10deg": 0.55, "twoharm": 1.0}
QUICK_TRIALS = 8


@pytest.mark.parametrize(
    "plant,ref",
    [
        ("friction", "sin10deg"),
        pytest.param("eha", "twoharm", marks=pytest.mark.slow),  # 9 eager EHA play-backs, ~50 s: slow
    ],
)
def test_refine_drives_input_bin_error_below_one_percent_of_paper(quick_runs, plant, ref):
    st, rec, _ = quick_runs[plant]
    r = run_refine(st, ref_name=ref, trials=QUICK_TRIALS)
    m = r.summary
    assert m["max_error_at_input_bins"] < 0.01 * PAPER[ref]
    assert m["max_error_at_input_bins"] < m["initial_max_error_at_input_bins"] / 10
    assert m["max_abs_error"] < m["initial_max_abs_error"]
    hist = json.loads(r.artifact.file("report.json").read_text())["history"]
    assert len(hist) == QUICK_TRIALS + 1 and r.artifact.file("figures/refine.png").is_file()


@pytest.mark.parametrize(
    "plant,ref,params",
    [
        ("friction", "sin10deg", {"alpha1": 0.048, "a1": 320.0}),  # +20 % Coulomb, -20 % gain
        # +20 % supply pressure (at -20 % the actuator saturates); 40 s of eager EHA play-back: slow
        pytest.param("eha", "twoharm", {"P_s": 12e6}, marks=pytest.mark.slow),
    ],
)
def test_refine_is_stable_on_a_perturbed_plant(quick_runs, plant, ref, params):
    st, _, _ = quick_runs[plant]
    m = run_refine(st, ref_name=ref, trials=QUICK_TRIALS, plant_overrides=params).summary
    assert m["plant_overrides"] == params
    assert m["max_error_at_input_bins"] < 0.1 * m["initial_max_error_at_input_bins"]
    assert m["max_error_at_input_bins"] < 0.02 * PAPER[ref]


def test_refine_refuses_unknown_plant_parameter(quick_runs):
    st, _, _ = quick_runs["friction"]
    with pytest.raises(UserError, match="unknown plant parameter"):
        run_refine(st, ref_name="sin10deg", trials=1, plant_overrides={"P_s": 1.0})


def test_validate_accepts_a_refined_input(quick_runs):
    st, _, _ = quick_runs["friction"]
    r = run_refine(st, ref_name="sin10deg", trials=5)
    p = cli("validate", "--ref", "sin10deg", "--from", r.artifact.key[:12], "--json", "--quiet", store=st.root, check=0)
    m = json.loads(p.stdout)
    assert m["input"] == "refined"
    assert m["max_abs_error"] == pytest.approx(r.summary["max_abs_error"], rel=1e-9)
    wrong = cli("validate", "--ref", "sin7deg", "--from", r.artifact.key[:12], store=st.root)
    assert wrong.returncode == 2 and "was made for reference 'sin10deg'" in wrong.stderr


@pytest.mark.parametrize("plant,ref", [("friction", "sin10deg"), ("eha", "threeharm")])
def test_exported_waveform_tracks_like_validate(quick_runs, tmp_path, plant, ref):
    st, rec, results = quick_runs[plant]
    val = next(r.summary for r in results if r.summary["reference"] == ref)
    rate = 2 / rec.solver.dt_s  # the integrator's half-step grid: the CSV samples are exactly what RK4 uses
    ex = run_export(st, out=tmp_path / "ff.csv", rate_hz=rate, ref_name=ref)
    data = np.loadtxt(ex.waveform_csv, delimiter=",", skiprows=1)
    assert data.shape == (round(rate * rec.grid.period_s), 2)
    assert f"#define HARMONICFF_U_LEN {data.shape[0]}" in ex.header.read_text()
    plant_m = build_plant(rec.plant)
    v = rec.validation
    spp = rec.solver.record_samples_per_period
    y, _, _ = simulate_periods(
        plant_m,
        SampledInput(data[None, :, 1], torch.float64, "cpu"),
        dt_s=rec.solver.dt_s,
        steps_per_period=rec.steps_per_period,
        periods=v.settle_periods + v.measure_periods,
        samples_per_period=spp,
    )
    from harmonicff.references import named_reference

    t = np.arange(spp) / (spp * rec.grid.f0_hz)
    e = (y[0, -spp:] - named_reference(plant, ref, rec.grid).on_grid(rec.grid, t)) * plant_m.display_scale
    assert np.max(np.abs(e)) == pytest.approx(val["max_abs_error"], rel=1e-6)


@pytest.mark.parametrize("plant", PLANTS)
def test_exported_generator_matches_artifact(quick_runs, tmp_path, plant):
    """torch.export (.pt2) gives G bitwise; ONNX, run by onnxruntime, G to 1e-12 at batch sizes neither
    export saw; both with the reference class's spread of inputs."""
    import onnxruntime

    st, rec, _ = quick_runs[plant]
    ref = NAMED_REFS[plant]
    g, _ = load_generator(st.latest("generator").file("model.pt"))
    ex = run_export(st, out=tmp_path / "ff.csv", rate_hz=1000, ref_name=ref, generator_out=tmp_path / "g.pt2")
    program = torch.export.load(str(ex.generator)).module()
    rng = np.random.default_rng(1)
    scale = float(g.r_std.std.max())
    for b in (1, 9, 200):
        r = torch.as_tensor(rng.normal(scale=scale, size=(b, rec.grid.n_features)))
        with torch.no_grad():
            assert torch.equal(g(r), program(r))
    ex = run_export(st, out=tmp_path / "ff.csv", rate_hz=1000, ref_name=ref, generator_out=tmp_path / "g.onnx")
    session = onnxruntime.InferenceSession(str(ex.generator), providers=["CPUExecutionProvider"])
    for b in (2, 17):
        r = rng.normal(scale=scale, size=(b, rec.grid.n_features))
        with torch.no_grad():
            want = g(torch.as_tensor(r)).numpy()
        np.testing.assert_allclose(session.run(None, {"ref": r})[0], want, rtol=0, atol=1e-12 * np.abs(want).max())
    with pytest.raises(UserError, match="TorchScript export was removed"):
        run_export(st, out=tmp_path / "ff.csv", rate_hz=1000, ref_name=ref, generator_out=tmp_path / "g.pt")


@pytest.mark.parametrize("plant", PLANTS)
def test_mat_export_holds_the_waveform_the_reference_and_the_metrics(quick_runs, tmp_path, plant):
    import scipy.io

    st, rec, _ = quick_runs[plant]
    ref = NAMED_REFS[plant]
    csv = run_export(st, out=tmp_path / "ff.csv", rate_hz=1000, ref_name=ref)
    mat = run_export(st, out=tmp_path / "ff", rate_hz=1000, ref_name=ref, fmt="mat")
    assert mat.waveform == tmp_path / "ff.mat"
    m = scipy.io.loadmat(mat.waveform, squeeze_me=True)
    data = np.loadtxt(csv.waveform, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(m["t"], np.arange(data.shape[0]) / 1000)
    np.testing.assert_allclose(m["u"], data[:, 1], rtol=0, atol=1e-15 * np.abs(data[:, 1]).max())
    from harmonicff.references import named_reference

    np.testing.assert_allclose(m["y_ref"], named_reference(plant, ref, rec.grid).on_grid(rec.grid, m["t"]), atol=1e-12)
    assert (
        str(m["u_unit"]) == {"friction": "V", "eha": "A"}[plant]
        and str(m["y_unit"]) == {"friction": "rad", "eha": "m"}[plant]
    )
    assert float(m["rate_hz"]) == 1000 and float(m["f0_hz"]) == rec.grid.f0_hz
    gen = st.latest("generator", plant=plant).key  # the validate of G's input, not of a refined one
    val = next(
        a
        for a in st.artifacts("validate")
        if a.manifest["metrics"]["reference"] == ref and a.manifest["parents"] == {"generator": gen}
    )
    assert float(m["metrics"]["max_abs_error"]) == val.manifest["metrics"]["max_abs_error"]
    assert str(m["metrics"]["unit"]) == val.manifest["metrics"]["unit"]


def test_export_refuses_a_rate_that_does_not_fit_the_period(quick_runs, tmp_path):
    st, _, _ = quick_runs["friction"]
    with pytest.raises(UserError, match="whole number of samples per period"):
        run_export(st, out=tmp_path / "x.csv", rate_hz=1234.5, ref_name="sin10deg")


@pytest.mark.slow  # 20 s: four rig processes and two validates
def test_refine_on_a_rig_plays_each_trial_once_and_its_input_tracks_better_on_the_plant(quick_runs, tmp_path):
    """refine --rig: every trial is a batch the virtual rig process plays (30 dB noise) and an import
    artifact; the refined input, played on the noise-free plant by validate, tracks better at its bins
    than the starting one. A refine started again finds every trial recorded and plays none (a rig
    command that would fail is never run)."""
    import shlex
    import sys

    from harmonicff.adapters import CommandAdapter, virtual_adapter
    from harmonicff.pipeline.rig_trial import RigTrials
    from harmonicff.pipeline.validate import run_validate

    st, rec, _ = quick_runs["friction"]
    rig = virtual_adapter(snr_db=30.0, chains=None)
    r = run_refine(st, ref_name="sin10deg", trials=3, rig=rig)
    m = r.metrics
    hist = json.loads(r.artifact.file("report.json").read_text())["history"]
    assert m.adapter == "virtual" and m.rig_seconds == pytest.approx(sum(h["rig_seconds"] for h in hist))
    assert r.artifact.manifest["config"]["rig"]["adapter"] == "virtual" and len(hist) == 4
    assert len({h["import"] for h in hist}) == 4 and not any(h["recorded_before"] for h in hist)
    start = run_validate(st, ref_name="sin10deg").metrics.max_error_at_input_bins
    refined = run_validate(st, ref_name="sin10deg", from_key=r.artifact.key).metrics.max_error_at_input_bins
    assert refined < 0.5 * start
    # the same trials again: all recorded, nothing played (this rig would fail if it were asked)
    root = next((st.root / "rig-runs").glob(f"refine-{r.artifact.key[:16]}"))
    never = CommandAdapter(shlex.join([sys.executable, "-c", "raise SystemExit(7)"]))
    again = RigTrials(never, rec, st, root, periods=4)
    for h in hist:
        t = again(h["trial"], np.asarray(h["u_features"]))
        assert t.replayed and t.import_key == h["import"]
    with pytest.raises(UserError, match="exit code 7"):  # a new input is played: the rig is asked
        again(len(hist), np.asarray(hist[0]["u_features"]) * 1.01)
    with pytest.raises(UserError, match="a rig is what it is"):
        run_refine(st, ref_name="sin10deg", trials=1, rig=rig, plant_overrides={"a1": 300.0})
