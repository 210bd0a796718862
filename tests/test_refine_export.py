"""refine (iterative learning on the plant) and export (waveform, C table, TorchScript generator)."""

import csv
import io
import json
import math

import numpy as np
import pytest
import torch
import zarr
from hypothesis import given
from hypothesis import strategies as hs

from harmonicff.errors import UserError
from harmonicff.feedforward import csv_column
from harmonicff.integrate import simulate_periods
from harmonicff.modelio import load_generator
from harmonicff.periodic_input import SampledInput
from harmonicff.pipeline.export import run_export
from harmonicff.pipeline.refine import refine_figure, run_refine
from harmonicff.plants import build_plant
from harmonicff.references import named_reference
from harmonicff.spectral import synthesise

from .conftest import PLANTS, cli, copy_quick_store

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
    r = run_refine(st, ref_name=ref, trials=QUICK_TRIALS, match="input-bins")
    m = r.summary
    assert m["max_error_at_input_bins"] < 0.01 * PAPER[ref]
    assert m["max_error_at_input_bins"] < m["initial_max_error_at_input_bins"] / 10
    assert m["max_abs_error"] < m["initial_max_abs_error"]
    hist = json.loads(r.artifact.file("report.json").read_text())["history"]
    assert len(hist) == QUICK_TRIALS + 1 and r.artifact.file("figures/refine.png").is_file()
    # u.csv: one period of the refined input under a header naming its unit, as export's CSV does
    rows = list(csv.reader(r.artifact.file("u.csv").open(encoding="utf-8")))
    assert rows[0] == ["t_s", {"friction": "u_V", "eha": "u_A"}[plant]]
    feats = zarr.open_group(str(r.artifact.file("input.zarr")), mode="r")["u_features"][:]
    wave = synthesise(feats[None, :], rec.grid.harmonics, rec.solver.record_samples_per_period)[0]
    np.testing.assert_allclose([float(x[1]) for x in rows[1:]], wave, rtol=1e-9, atol=1e-12)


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
    m = run_refine(st, ref_name=ref, trials=QUICK_TRIALS, plant_overrides=params, match="input-bins").summary
    assert m["plant_overrides"] == params
    assert m["max_error_at_input_bins"] < 0.1 * m["initial_max_error_at_input_bins"]
    assert m["max_error_at_input_bins"] < 0.02 * PAPER[ref]


@pytest.mark.slow  # 22-28 s; the default run stays under 10 minutes
def test_refine_over_component_sets_keeps_the_set_the_plant_tracks_best(quick_runs):
    """--sets 3: the first set refined is the refine of one set, bit for bit; the sets are F's three
    lowest J_FF in order; the winner is the set whose best trial has the lowest max |e|, and validate
    measures that input's max |e| on the plant. (The EHA's quick grid leaves twoharm one set.)"""
    st, ref = quick_runs["friction"][0], "sin10deg"
    trials = 2
    one = run_refine(st, ref_name=ref, trials=trials, match="input-bins")
    three = run_refine(st, ref_name=ref, trials=trials, sets=3, match="input-bins")
    assert three.artifact.key != one.artifact.key
    h1 = json.loads(one.artifact.file("report.json").read_text())["history"]
    h3 = json.loads(three.artifact.file("report.json").read_text())["history"]
    assert [h["trial"] for h in h3] == list(range(3 * (trials + 1)))
    first = [{k: v for k, v in h.items() if k != "set"} for h in h3[: trials + 1]]
    assert first == [{k: v for k, v in h.items() if k != "set"} for h in h1]
    m = three.metrics
    assert m.sets[0].bins == one.metrics.input_bins and len({tuple(s.bins) for s in m.sets}) == 3
    assert [s.j_ff for s in m.sets] == sorted(s.j_ff for s in m.sets)
    best = min(m.sets, key=lambda s: s.max_abs_error_from_harmonics)
    assert m.input_bins == best.bins and m.max_abs_error_from_harmonics == best.max_abs_error_from_harmonics
    for s in m.sets:  # each set's best: its lowest error at its bins among its first and kept trials
        mine = [h for h in h3 if h["input_bins"] == s.bins and (h["step"] == 0.0 or h.get("kept"))]
        assert s.max_error_at_input_bins == min(h["max_error_at_input_bins"] for h in mine)
    p = cli("validate", "--ref", ref, "--from", three.artifact.key[:12], "--json", "--quiet", store=st.root, check=0)
    assert json.loads(p.stdout)["max_abs_error"] == pytest.approx(m.max_abs_error, rel=1e-9)
    # the error from the harmonics, independently: the winner played again, its error low-passed to the grid
    rec = quick_runs["friction"][1]
    u = json.loads(three.artifact.file("report.json").read_text())["u_features"]
    h, spp, v = rec.grid.harmonics, rec.solver.record_samples_per_period, rec.validation
    n_in = round(2 / rec.solver.dt_s * rec.grid.period_s)  # the integrator's half-step grid
    wave = synthesise(np.asarray(u)[None, :], h, n_in)
    y, _, _ = simulate_periods(
        build_plant(rec.plant),
        SampledInput(wave, torch.float64, "cpu"),
        dt_s=rec.solver.dt_s,
        steps_per_period=rec.steps_per_period,
        periods=v.settle_periods + v.measure_periods,
        samples_per_period=spp,
    )
    t = np.arange(spp) / (spp * rec.grid.f0_hz)
    e = y[0, -spp:] - named_reference("friction", ref, rec.grid).on_grid(rec.grid, t)
    spectrum = np.fft.rfft(e)
    spectrum[h + 1 :] = 0
    e_grid = np.fft.irfft(spectrum, n=spp) * build_plant(rec.plant).display_scale
    assert m.max_abs_error_from_harmonics == pytest.approx(np.max(np.abs(e_grid)), rel=1e-3)


@pytest.mark.parametrize(
    "plant,ref",
    [
        ("friction", "sin7deg"),
        pytest.param("eha", "twoharm", marks=pytest.mark.slow),  # 12 eager EHA play-backs: slow
    ],
)
def test_refine_matching_the_grid_lowers_the_plants_j_ff_below_matching_the_input_bins(quick_runs, plant, ref):
    """--match grid: least squares over every bin (J_FF on the plant), not zero error at the input's bins;
    every trial's J_FF is sum_k w_k |E_k|^2 / (2H+1) of its own error amplitudes, the kept trials lower
    it, and from the same start they end below what --match input-bins leaves. What it returns is the
    trial with the lowest max |e| of all played (on the plant, the time-domain one), its input and its
    figures, whichever trial J_FF kept last."""
    st, rec, _ = quick_runs[plant]
    at_bins = run_refine(st, ref_name=ref, trials=5, match="input-bins")
    on_grid = run_refine(st, ref_name=ref, trials=5)  # the default
    assert on_grid.artifact.key != at_bins.artifact.key and on_grid.metrics.match == "grid"
    hist = json.loads(on_grid.artifact.file("report.json").read_text())["history"]
    w = np.array([rec.generator.bin_weights.get(k, 1.0) for k in range(rec.grid.harmonics + 1)])
    for h in hist:
        e = np.asarray(h["error_per_bin"])
        assert h["j_ff_measured"] == pytest.approx(np.sum(w * e**2) / (2 * rec.grid.harmonics + 1), rel=1e-9)
    kept = [hist[0]["j_ff_measured"]] + [h["j_ff_measured"] for h in hist[1:] if h["kept"]]
    assert kept == sorted(kept, reverse=True) and len(kept) > 1
    assert on_grid.metrics.initial_j_ff_measured == kept[0]
    assert on_grid.metrics.initial_j_ff_measured == at_bins.metrics.initial_j_ff_measured  # the same start
    assert kept[-1] < at_bins.metrics.j_ff_measured
    m = on_grid.metrics
    returned = min(range(len(hist)), key=lambda i: hist[i]["max_abs_error"])
    assert m.result_trial == hist[returned]["trial"] and m.max_abs_error == hist[returned]["max_abs_error"]
    assert m.max_abs_error_resolved == m.max_abs_error and m.j_ff_measured == hist[returned]["j_ff_measured"]
    report = json.loads(on_grid.artifact.file("report.json").read_text())
    assert report["u_features"] == hist[returned]["u_features"]
    assert f"(trial {m.result_trial} returned)" in m.headline()
    # the headline says what the trials lowered; matching bins, it says nothing of it
    assert f"J_FF {m.initial_j_ff_measured:.3g} -> {m.j_ff_measured:.3g} {m.unit}^2" in m.headline()
    assert "J_FF" not in at_bins.metrics.headline()
    # the figure draws what the trials lowered, sqrt(J_FF) per trial in the unit; matching bins, it does not
    drawn = {ln.get_label(): ln for ln in refine_figure(hist, "u", ref, "grid").axes[0].get_lines()}
    rms = drawn["sqrt(J_FF) measured (what --match grid lowers)"]
    np.testing.assert_array_equal(rms.get_xdata(), [h["trial"] for h in hist])
    np.testing.assert_allclose(rms.get_ydata(), [math.sqrt(h["j_ff_measured"]) for h in hist], rtol=1e-12)
    # the returned trial ringed where it was picked: its trial, its max |e|
    lines = refine_figure(hist, "u", ref, "grid", hist[returned]).axes[0].get_lines()
    (ring,) = [ln for ln in lines if ln.get_label() == "returned: the lowest max |e|"]
    assert list(ring.get_xdata()) == [m.result_trial] and list(ring.get_ydata()) == [m.max_abs_error_resolved]
    hist_bins = json.loads(at_bins.artifact.file("report.json").read_text())["history"]
    assert not any(
        "J_FF" in ln.get_label() for ln in refine_figure(hist_bins, "u", ref, "input-bins").axes[0].get_lines()
    )
    p = cli("refine", "--ref", ref, "--trials", "1", "--match", "bins", store=st.root)
    assert p.returncode == 2 and "'bins' is not one of" in p.stderr


@pytest.mark.parametrize("plant", PLANTS)
def test_refine_refuses_more_component_sets_than_the_reference_has(quick_runs, plant):
    st, _, _ = quick_runs[plant]
    ref = NAMED_REFS[plant]
    gen, _ = load_generator(st.latest("generator").file("model.pt"))
    layer = gen.constraint
    allowed = [k for k in range(layer.h + 1) if bool(layer.allowed[k])]
    feats = torch.as_tensor(named_reference(plant, ref, quick_runs[plant][1].grid).features[None, :])
    own = [k for k in allowed if bool(layer.reference_bins(feats)[0, k])]
    count = math.comb(len(allowed) - len(own), max(0, layer.n - len(own)))
    p = cli("refine", "--ref", ref, "--trials", "1", "--sets", str(count + 1), store=st.root)
    assert p.returncode == 2 and f"--sets {count + 1}: {ref} has {count} candidate component set" in p.stderr
    p = cli("refine", "--ref", ref, "--trials", "1", "--sets", "0", store=st.root)
    assert p.returncode == 2 and "--sets must be at least 1" in p.stderr
    assert all(a.manifest["config"].get("sets") != count + 1 for a in st.artifacts("refine"))  # none made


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
    assert not any("was refined on" in w for w in m["warnings"])  # refined on the plant validated: no warning
    # refined on a perturbed plant, validated on the recipe's: its trials' errors are not validate's, and it says so
    off = run_refine(st, ref_name="sin10deg", trials=1, plant_overrides={"a1": 300.0})
    p = cli(
        "validate", "--ref", "sin10deg", "--from", off.artifact.key[:12], "--json", "--quiet", store=st.root, check=0
    )
    said = [w for w in json.loads(p.stdout)["warnings"] if "was refined on the plant with a1=300.0" in w]
    assert len(said) == 1 and "validated here on the recipe's plant model" in said[0], p.stdout


@given(hs.text(max_size=12))
def test_the_csv_header_names_any_printable_unit_as_a_csv_reader_reads_it(unit):
    """A python plant's unit is its own string: whatever it holds, the header is one CSV row of two cells,
    the second u_<unit> as written (quoted where it holds a comma or a quote), or u where it cannot be."""
    header = f"t_s,{csv_column('u', unit)}"
    assert "\n" not in header and "\r" not in header
    cells = next(csv.reader(io.StringIO(header + "\n")))
    assert cells == ["t_s", f"u_{unit}" if unit and unit.isprintable() else "u"]


@pytest.mark.parametrize("plant,ref", [("friction", "sin10deg"), ("eha", "threeharm")])
def test_exported_waveform_tracks_like_validate(quick_runs, tmp_path, plant, ref):
    st, rec, results = quick_runs[plant]
    val = next(r.summary for r in results if r.summary["reference"] == ref)
    rate = 2 / rec.solver.dt_s  # the integrator's half-step grid: the CSV samples are exactly what RK4 uses
    ex = run_export(st, out=tmp_path / "ff.csv", rate_hz=rate, ref_name=ref)
    # the file that drives the actuator says what u is in: V for the motor, A for the valve's coil
    assert ex.waveform_csv.read_text().splitlines()[0] == {"friction": "t_s,u_V", "eha": "t_s,u_A"}[plant]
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
def test_a_generator_with_an_actuator_limit_exports_to_onnx_and_keeps_it(quick_runs, tmp_path, plant):
    """A G with generator.peak_input_limit could not be exported to ONNX: the limit's Python-float
    constants went into the ONNX graph as float32, and the model came out 1.3e-9 of G's scale off, so the
    export's own check refused it. Now both exports give G (ONNX to 1e-12), under the limit."""
    from harmonicff.pipeline.export import _Generator, check_onnx, export_onnx

    st, rec, _ = quick_runs[plant]
    g, _ = load_generator(st.latest("generator").file("model.pt"))
    H, n = rec.grid.harmonics, rec.grid.n_features
    mean, std = g.r_std.mean.numpy(), g.r_std.std.numpy()
    refs = torch.as_tensor(mean + std * np.random.default_rng(2).normal(size=(64, n)))
    with torch.no_grad():
        free = peak_of(g(refs).numpy(), H)
    g.constraint.peak_limit = limit = 0.5 * float(np.median(free))
    module = _Generator(g).eval()
    example = torch.zeros(3, n, dtype=torch.float64)
    example[:, 1] = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    dynamic = {"ref": {0: torch.export.Dim("batch", min=1)}}
    with torch.no_grad():
        export_onnx(module, example, dynamic, tmp_path / "g.onnx")
        check_onnx(module, tmp_path / "g.onnx", mean, std)  # raised "differs from G" before
        program = torch.export.export(module, (example,), dynamic_shapes=dynamic).module()
        want = module(refs)
        assert torch.equal(program(refs), want)
    import onnxruntime

    session = onnxruntime.InferenceSession(str(tmp_path / "g.onnx"), providers=["CPUExecutionProvider"])
    got = session.run(None, {"ref": refs.numpy()})[0]
    np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=1e-12 * float(want.abs().max()))
    assert (free > limit).sum() > 20 and (peak_of(want.numpy(), H) <= limit).all()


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


def test_refine_on_a_rig_refuses_more_logged_periods_than_a_rig_logs(quick_runs):
    """--rig-periods 1e9: exit 2 naming the bound, before a trial is exported (the rig process refused it after)."""
    st = quick_runs["friction"][0]
    before = {a.key for a in st.artifacts("import")}
    exported = set(st.root.glob("rig-runs/refine-*/trial_*/excitation.json"))
    p = cli(
        "refine", "--ref", "sin10deg", "--trials", "1", "--rig", "virtual", "--rig-periods", "1000000000", store=st.root
    )
    assert p.returncode == 2 and "--rig-periods must be at most 1000 per trial" in p.stderr, p.stderr
    assert {a.key for a in st.artifacts("import")} == before
    assert set(st.root.glob("rig-runs/refine-*/trial_*/excitation.json")) == exported


def test_refine_on_a_rig_refuses_fewer_than_two_logged_periods(quick_runs):
    """--rig-periods 1 (or 0, or negative): exit 2 naming what is needed, before the rig plays anything."""
    st = quick_runs["friction"][0]
    before = {a.key for a in st.artifacts("import")}
    for periods in ("1", "0", "-3"):
        p = cli(
            "refine", "--ref", "sin10deg", "--trials", "1", "--rig", "virtual", "--rig-periods", periods, store=st.root
        )
        assert p.returncode == 2 and "--rig-periods must be at least 2" in p.stderr, p.stderr
    assert {a.key for a in st.artifacts("import")} == before  # no trial was played or imported


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--rig-periods", "16"], "--rig-periods"),
        (["--endpoint", "opc.tcp://127.0.0.1:4840"], "--endpoint"),
        (["--snr", "20", "--rig-periods", "8"], "--snr, --rig-periods"),
    ],
)
def test_refine_refuses_rig_options_without_a_rig(quick_runs, args, named):
    """A rig's options on a refine that plays the physics plant would do nothing: exit 2 naming them,
    before any trial is played (no refine artifact), instead of a refine that ignored them."""
    st = quick_runs["friction"][0]
    before = {a.key for a in st.artifacts("refine")}
    p = cli("refine", "--ref", "sin10deg", "--trials", "1", *args, store=st.root)
    assert p.returncode == 2 and f"{named} set how refine reaches a rig: give --rig too" in p.stderr, p.stderr
    assert {a.key for a in st.artifacts("refine")} == before


def test_run_refine_refuses_rig_periods_without_a_rig(quick_runs):
    """The library refuses what the CLI does: logged periods for a refine that plays the physics plant."""
    from harmonicff.errors import UserError
    from harmonicff.pipeline.refine import run_refine

    st = quick_runs["friction"][0]
    before = {a.key for a in st.artifacts("refine")}
    with pytest.raises(UserError, match="--rig-periods sets how many periods a rig logs per trial: give --rig"):
        run_refine(st, ref_name="sin10deg", trials=1, rig_periods=8)
    assert {a.key for a in st.artifacts("refine")} == before


def test_a_rig_trial_measures_its_noise_from_the_spread_between_its_periods(quick_runs, tmp_path):
    """A rig trial's standard error per feature is the spread of the logged periods' own spectra over
    sqrt(periods), computed again here with numpy's FFT from the import's record; it is the rig's noise:
    20 dB more SNR gives 10x less (within the spread of 8 periods' estimates). A refine whose error at
    its bins is within 2x that noise says so; one well above it does not."""
    from harmonicff.adapters import virtual_adapter
    from harmonicff.pipeline.common import open_zarr
    from harmonicff.pipeline.refine import noise_floor_warnings
    from harmonicff.pipeline.rig_trial import RigTrials
    from harmonicff.spectral import sine_features

    st, rec, _ = quick_runs["friction"]
    h, periods = rec.grid.harmonics, 8
    u = sine_features(h, [(1, 0.1, 0.0), (3, 0.02, 0.5)])
    se = {}
    for snr in (30.0, 50.0):
        trial = RigTrials(virtual_adapter(snr_db=snr, chains=None), rec, st, tmp_path / f"snr{snr:g}", periods=periods)
        t = trial(0, u)
        y = open_zarr(st.get("import", t.import_key))["y"][0].reshape(periods, -1)
        c = np.fft.rfft(y, axis=1)[:, : h + 1] / y.shape[1]
        per_period = np.concatenate(
            [c[:, :1].real, np.stack([2 * c[:, 1:].real, 2 * c[:, 1:].imag], -1).reshape(periods, -1)], 1
        )
        np.testing.assert_allclose(t.features_se, per_period.std(0, ddof=1) / np.sqrt(periods), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(t.features, per_period.mean(0), rtol=1e-9, atol=1e-15)
        se[snr] = t.features_se
    ratio = np.sqrt(np.mean(se[30.0] ** 2) / np.mean(se[50.0] ** 2))
    assert 7 < ratio < 14, ratio
    best = {"max_error_at_input_bins": 0.03, "noise_at_input_bins": 0.02}
    (w,) = noise_floor_warnings(best, "deg", 4)
    assert "0.03 deg" in w and "0.02 deg" in w and "--rig-periods 16" in w
    assert noise_floor_warnings(dict(best, max_error_at_input_bins=0.05), "deg", 4) == []
    assert noise_floor_warnings({"max_error_at_input_bins": 0.0}, "deg", 4) == []  # on the plant: no noise


@pytest.mark.slow  # 20 s: four rig processes and two validates
def test_refine_on_a_rig_plays_each_trial_once_and_its_input_tracks_better_on_the_plant(quick_runs, tmp_path):
    """refine --rig: every trial is a batch the virtual rig process plays (30 dB noise) and an import
    artifact; the refined input, played on the noise-free plant by validate, tracks better at its bins
    than the starting one. A refine started again finds every trial recorded and plays none (a rig
    command that would fail is never run)."""
    import shlex
    import sys

    from harmonicff.adapters import CommandAdapter, virtual_adapter
    from harmonicff.pipeline.common import open_zarr
    from harmonicff.pipeline.rig_trial import RigTrials
    from harmonicff.pipeline.validate import run_validate

    st, rec, _ = quick_runs["friction"]
    rig = virtual_adapter(snr_db=30.0, chains=None)
    r = run_refine(st, ref_name="sin10deg", trials=3, rig=rig, match="input-bins")
    m = r.metrics
    hist = json.loads(r.artifact.file("report.json").read_text())["history"]
    assert m.adapter == "virtual" and m.rig_seconds == pytest.approx(sum(h["rig_seconds"] for h in hist))
    assert r.artifact.manifest["config"]["rig"]["adapter"] == "virtual" and len(hist) == 4
    assert len({h["import"] for h in hist}) == 4 and not any(h["recorded_before"] for h in hist)
    for h in hist:  # each trial's noise at its bins: the largest of its bins' standard errors
        assert h["noise_at_input_bins"] == max(h["noise_per_bin"][k] for k in h["input_bins"]) > 0
    # the tracking a trial is judged by: its error's harmonics up to the record's Nyquist, the grid's and
    # those above over 3 standard errors of the spread between the logged periods, computed again here
    scale = build_plant(rec.plant).display_scale
    ref_f = named_reference("friction", "sin10deg", rec.grid).features
    for h in hist:
        y = open_zarr(st.get("import", h["import"]))["y"][0].reshape(4, -1)
        n = y.shape[1]
        c = np.fft.rfft(y, axis=1)[:, 1 : (n - 1) // 2 + 1] / n * 2
        mean_c, se_c = c.mean(0), np.hypot(c.real.std(0, ddof=1), c.imag.std(0, ddof=1)) / 2
        e_c = mean_c.copy()
        e_c[: rec.grid.harmonics] -= ref_f[1::2][: rec.grid.harmonics] + 1j * ref_f[2::2][: rec.grid.harmonics]
        keep = np.abs(e_c) > 3 * se_c
        keep[: rec.grid.harmonics] = True
        dc = y.mean() - ref_f[0]
        e = dc + np.real(
            np.sum(
                (e_c * keep)[:, None] * np.exp(1j * np.outer(np.arange(1, len(e_c) + 1), 2 * np.pi * np.arange(n) / n)),
                0,
            )
        )
        assert h["max_abs_error_resolved"] == pytest.approx(np.max(np.abs(e)) * scale, rel=1e-9)
        assert h["harmonics_resolved_above_grid"] == int(keep[rec.grid.harmonics :].sum())
    kept = [h for h in hist if h["step"] == 0.0 or h.get("kept")][-1]
    assert m.noise_at_input_bins == kept["noise_at_input_bins"]
    assert bool(m.warnings) == (m.max_error_at_input_bins <= 2 * m.noise_at_input_bins)
    start = run_validate(st, ref_name="sin10deg").metrics.max_error_at_input_bins
    refined = run_validate(st, ref_name="sin10deg", from_key=r.artifact.key).metrics.max_error_at_input_bins
    assert refined < 0.5 * start
    # the same trials again on the same rig: all recorded, nothing played (its process would fail if it
    # were asked). The rig is the one that recorded them: another rig's recordings are never its own.
    root = next((st.root / "rig-runs").glob(f"refine-{r.artifact.key[:16]}"))
    never = virtual_adapter(snr_db=30.0, chains=None)
    never.argv, never.command = [sys.executable, "-c", "raise SystemExit(7)"], "a rig that fails if asked"
    assert never.identity() == rig.identity()
    again = RigTrials(never, rec, st, root, periods=4)
    for h in hist:
        t = again(h["trial"], np.asarray(h["u_features"]))
        assert t.replayed and t.import_key == h["import"]
    with pytest.raises(UserError, match="exit code 7"):  # a new input is played: the rig is asked
        again(len(hist), np.asarray(hist[0]["u_features"]) * 1.01)
    elsewhere = CommandAdapter(shlex.join([sys.executable, "-c", "raise SystemExit(7)"]))
    with pytest.raises(UserError, match="exit code 7"):  # another rig: the recordings are not its own
        RigTrials(elsewhere, rec, st, root, periods=4)(hist[0]["trial"], np.asarray(hist[0]["u_features"]))
    with pytest.raises(UserError, match="a rig is what it is"):
        run_refine(st, ref_name="sin10deg", trials=1, rig=rig, plant_overrides={"a1": 300.0})


def peak_of(u_features: np.ndarray, harmonics: int) -> np.ndarray:
    """max |u(t)| of packed features, each synthesised at 8192 points a period (within 1e-6 of the peak)."""
    return np.abs(synthesise(np.atleast_2d(u_features), harmonics, 8192)).max(axis=-1)


@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_the_actuator_limit_holds_for_the_polished_the_refined_and_the_exported_input(quick_runs, plant, tmp_path):
    """generator.peak_input_limit capped G's own output only: the polish (on by default) moved the input
    within the envelope alone, so what validate played, export wrote and refine tried on the plant (or a
    rig) went past the actuator limit the user gave, 1.33x here. Every one of them now keeps to it."""
    import zarr

    from harmonicff.pipeline.generator import run_fit_generator
    from harmonicff.pipeline.validate import run_validate

    st = copy_quick_store(quick_runs, plant, tmp_path / "s")
    rec = quick_runs[plant][1]
    H, ref = rec.grid.harmonics, NAMED_REFS[plant]
    free = zarr.open_group(str(run_validate(st, ref_name=ref).artifact.path / "signals.zarr"), mode="r")
    limit = 0.75 * float(peak_of(free["u_features"][list(free.attrs["inputs"]).index("data_driven_polished")], H)[0])
    limited = rec.model_copy(update={"generator": rec.generator.model_copy(update={"peak_input_limit": limit})})
    (sur,) = st.artifacts("surrogate")
    gen = run_fit_generator(st, from_key=sur.key, recipe=limited).artifact

    art = run_validate(st, ref_name=ref, from_key=gen.key).artifact
    played = zarr.open_group(str(art.path / "signals.zarr"), mode="r")
    names = list(played.attrs["inputs"])
    ours = [i for i, n in enumerate(names) if n in ("data_driven", "data_driven_polished")]
    assert len(ours) == 2 and played.attrs["headline"] == "data_driven_polished"
    # at every instant, not only on the 256 samples a period the constraint layer looks at
    assert (peak_of(played["u_features"][ours], H) <= limit).all()

    r = run_refine(st, ref_name=ref, from_key=gen.key, trials=3)
    tried = np.array([h["u_features"] for h in json.loads(r.artifact.file("report.json").read_text())["history"]])
    assert len(tried) == 4 and (peak_of(tried, H) <= limit).all()

    out = tmp_path / "u.csv"
    ex = run_export(st, out=out, rate_hz=1000.0 * rec.grid.f0_hz, ref_name=ref, from_key=gen.key)
    table = np.loadtxt(out, delimiter=",", skiprows=1)[:, 1]
    assert ex.peak_limit == limit and ex.peak_input == np.abs(table).max() <= limit
    assert ex.peak_warning is None
