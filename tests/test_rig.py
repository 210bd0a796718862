"""The test-rig workflow: excite -> files -> (rig) -> recordings -> import -> spectra.

A simulate artifact written out as recordings and imported must give the direct path's spectra exactly;
the virtual rig (the physics model behind a data logger) checks resampling, missing values, clipping,
drift and the SNR estimate against what was put in.
"""

import json

import numpy as np
import pytest

from harmonicff import virtual_rig
from harmonicff.errors import UserError
from harmonicff.pipeline.common import open_zarr
from harmonicff.pipeline.excite import run_excite
from harmonicff.pipeline.importing import run_import
from harmonicff.pipeline.simulate import run_simulate
from harmonicff.pipeline.spectra import run_spectra
from harmonicff.progress import SilentProgress
from harmonicff.recipes import load_recipe
from harmonicff.recording import condition
from harmonicff.rigfiles import write_recordings
from harmonicff.spectral import analyse, sine_features, synthesise
from harmonicff.store import Store

from .conftest import PLANTS, PLANTS_EHA_SLOW, cli, tree_snapshot

SAMPLES = {"friction": 60, "eha": 60}
# a logger rate that does not divide the period, and one that does (samples per period)
ODD_RATE = {"friction": 333.3, "eha": 1333.3}
EVEN_RATE = {"friction": 1000.0, "eha": 2000.0}
UNITS = {"friction": ("V", "rad"), "eha": ("A", "m")}


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    """simulate -> spectra for both plants (the direct path every import is compared with)."""
    out = {}
    for plant in PLANTS:
        st = Store(tmp_path_factory.mktemp(f"direct_{plant}"))
        rec, _ = load_recipe(plant, "quick", {"excitation": {"samples": SAMPLES[plant]}})
        sim = run_simulate(rec, st)
        spec = run_spectra(st, from_key=sim.artifact.key)
        out[plant] = (st, rec, sim.artifact, open_zarr(spec.artifact))
    return out


@pytest.fixture(scope="module")
def steady(direct):
    """The virtual rig's settled plant for the design's inputs (each test logs it its own way)."""
    return {p: virtual_rig.steady_state(direct[p][1], _features(direct, p)) for p in PLANTS}


def _features(direct, plant):
    return direct[plant][3]["U"][:]


def _import_spectra(st, folder, rec, **kw):
    imp = run_import(folder, st, recipe=rec, **kw)
    spec = run_spectra(st, from_key=imp.artifact.key)
    return imp, open_zarr(spec.artifact)


def _simulated_recordings(direct, plant, folder, input_gain=1.0, input_unit=None):
    """The simulate artifact's u(t), y(t) written as recordings at its own rate (u times `input_gain`, its
    unit named `input_unit`, default the plant's); returns that rate [Hz]."""
    _, rec, sim, _ = direct[plant]
    g = open_zarr(sim)
    n = rec.solver.record_samples_per_period
    rate = n * rec.grid.f0_hz
    u, y, settle = g["u"][:], g["y"][:], g["settle_periods"][:]
    t = [(settle[i] * n + np.arange(u.shape[1])) / rate for i in range(len(u))]
    iu, iy = UNITS[plant]
    write_recordings(
        folder, ids=range(len(u)), t_s=t, u=u * input_gain, y=y, rate_hz=rate, input_unit=input_unit or iu,
        output_unit=iy,
    )  # fmt: skip
    return rate


@pytest.mark.parametrize("plant", PLANTS)
def test_round_trip_simulate_files_import_is_exact(direct, plant, tmp_path):
    st, rec, _, spec = direct[plant]
    _simulated_recordings(direct, plant, tmp_path)
    imp, got = _import_spectra(st, tmp_path, rec)
    assert imp.summary["resampled"] is False
    np.testing.assert_array_equal(got["U"][:], spec["U"][:])
    np.testing.assert_array_equal(got["Y"][:], spec["Y"][:])
    # one period per record: the import cannot see drift, so the simulator's unsettled ones pass here
    assert imp.summary["drift_max"] is None and got["usable"][:].all()
    # same files again: cache hit, nothing recomputed
    assert run_import(tmp_path, st, recipe=rec).cached


@pytest.mark.parametrize("plant", PLANTS)
def test_a_recorded_input_that_is_not_the_designed_one_is_reported_or_refused(direct, plant, tmp_path):
    """recording.json naming the input in milli-units while the column holds units imported the signals
    1000x small with nothing said: the surrogate learnt a gain 1000x off, and G's feedforward drives the
    actuator 1000x too hard. design.csv holds what was played: the recorded input is checked against it."""
    st, rec, _, _ = direct[plant]
    iu = UNITS[plant][0]

    def folder_with(name, gain, unit):
        f = tmp_path / name
        run_excite(rec, f, rate_hz=rec.solver.record_samples_per_period * rec.grid.f0_hz)
        _simulated_recordings(direct, plant, f, gain, unit)
        return f

    exact = run_import(folder_with("exact", 1.0, iu), st, recipe=rec)
    assert exact.metrics.input_gain == pytest.approx(1.0, abs=1e-9) and not exact.metrics.input_gain_off
    wrong = (("milli", 1.0, "m" + iu, 1e-3), ("fifth", 0.2, iu, 0.2), ("x57", 180 / np.pi, iu, 180 / np.pi))
    for name, gain, unit, factor in wrong:
        before = [a.key for a in st.artifacts("import")]
        with pytest.raises(UserError, match=rf"recorded input u is {factor:.4g}x the designed one") as err:
            run_import(folder_with(name, gain, unit), st, recipe=rec)
        assert "input_unit" in str(err.value) and [a.key for a in st.artifacts("import")] == before
        assert not st.broken() and not list(st.root.rglob("*.tmp*"))
    # a rig that plays 1.5x what was designed is no unit mistake: imported, measured and said
    logs = []
    off = run_import(folder_with("amplified", 1.5, iu), st, recipe=rec, progress=_Log(logs))
    assert off.metrics.input_gain == pytest.approx(1.5, abs=1e-9) and off.metrics.input_gain_off
    assert any(line.startswith("warning: the recorded input is 1.5x the designed one") for line in logs)
    p = cli("import", tmp_path / "milli", store=tmp_path / "cli")
    assert p.returncode == 2 and "0.001x the designed one" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize("plant", PLANTS)
def test_the_import_key_covers_the_design_table_and_the_excitation_file(direct, plant, tmp_path):
    """The key hashed recording.json and the recordings only: the same recordings beside another
    design.csv (whose table import writes into its artifact and checks the input against) or another
    excitation.json were a cache hit of the first import, found when a folder without design.csv had
    been imported first (input_gain None for a folder that has one)."""
    import shutil

    st, rec, _, _ = direct[plant]
    bare = tmp_path / "bare"
    rate = _simulated_recordings(direct, plant, bare)
    without = run_import(bare, st, recipe=rec)
    full = tmp_path / "full"
    run_excite(rec, full, rate_hz=rate)
    shutil.copytree(bare, full, dirs_exist_ok=True)
    designed = run_import(full, st, recipe=rec)
    assert designed.artifact.key != without.artifact.key
    assert without.metrics.input_gain is None and designed.metrics.input_gain == pytest.approx(1.0, abs=1e-9)
    # the design table says 1.25x larger amplitudes than were played: another artifact, another gain
    d = (full / "design.csv").read_text().splitlines()
    head = d[0].split(",")
    amp = [j for j, c in enumerate(head) if c.startswith("amplitude_") and c != "amplitude_0"]
    rows = [r.split(",") for r in d[1:]]
    for r in rows:
        for j in amp:
            r[j] = repr(float(r[j]) * 1.25)
    (full / "design.csv").write_text("\n".join([d[0]] + [",".join(r) for r in rows]) + "\n")
    edited = run_import(full, st, recipe=rec)
    assert edited.metrics.input_gain == pytest.approx(0.8, rel=1e-9)
    meta = json.loads((full / "excitation.json").read_text())
    meta["created"] = "2001-01-01T00:00:00+00:00"  # when it was written is no part of what import reads
    (full / "excitation.json").write_text(json.dumps(meta))
    assert run_import(full, st, recipe=rec).artifact.key == edited.artifact.key
    meta["settle_s"] += 1.0
    (full / "excitation.json").write_text(json.dumps(meta))
    again = run_import(full, st, recipe=rec)
    assert (
        not again.cached
        and len({without.artifact.key, designed.artifact.key, edited.artifact.key, again.artifact.key}) == 4
    )


class _Log(SilentProgress):
    def __init__(self, lines):
        self.lines = lines

    def log(self, message):
        self.lines.append(message)


@pytest.mark.parametrize("plant", PLANTS)
def test_virtual_rig_at_an_odd_rate_is_resampled_onto_the_grid(direct, steady, plant, tmp_path):
    st, rec, _, spec = direct[plant]
    f = _features(direct, plant)
    vr = virtual_rig.log(rec, steady[plant], rate_hz=ODD_RATE[plant], periods=3)
    iu, iy = UNITS[plant]
    # the logger writes y in display units (deg / mm): import converts to SI
    k = {"rad": 180 / np.pi, "m": 1e3}[iy]
    yd = [y * k for y in vr.y]
    write_recordings(
        tmp_path,
        ids=range(len(f)),
        t_s=vr.t_s,
        u=vr.u,
        y=yd,
        rate_hz=ODD_RATE[plant],
        input_unit=iu,
        output_unit={"rad": "deg", "m": "mm"}[iy],
    )
    imp, got = _import_spectra(st, tmp_path, rec)
    m = imp.summary
    assert m["resampled"] is True and m["periods"] == 3
    assert m["samples_per_period"] == rec.solver.record_samples_per_period
    ok = spec["usable"][:]
    scale_y = np.abs(spec["Y"][:][ok]).max()
    # the simulator settled to settle_tol, the spline from a 1.3-3x faster logger: agreement far below both
    assert np.abs(got["U"][:] - spec["U"][:]).max() < 1e-6 * np.abs(spec["U"][:]).max()
    assert np.abs(got["Y"][:][ok] - spec["Y"][:][ok]).max() < max(2e-5 * scale_y, rec.solver.settle_tol)
    # only trajectories the simulator itself had not settled can look drifting to the import
    assert got["usable"][:][ok].all()


@pytest.mark.parametrize("plant", PLANTS)
def test_snr_estimate_matches_the_noise_put_in(direct, steady, plant, tmp_path):
    st, rec, _, spec = direct[plant]
    f = _features(direct, plant)
    vr = virtual_rig.log(rec, steady[plant], rate_hz=EVEN_RATE[plant], periods=6, snr_db=30.0, seed=3)
    iu, iy = UNITS[plant]
    write_recordings(
        tmp_path, ids=range(len(f)), t_s=vr.t_s, u=vr.u, y=vr.y, rate_hz=EVEN_RATE[plant], input_unit=iu, output_unit=iy
    )
    imp, got = _import_spectra(st, tmp_path, rec)
    m = imp.summary
    assert m["snr_db_y_median"] == pytest.approx(30.0, abs=0.5)
    assert m["snr_db_u_median"] > 100  # the input was recorded clean
    # noise is not drift: no recording is flagged for it
    assert m["drifting"] == 0
    # averaging 6 periods: the coefficient error is the noise std * sqrt(2 / (6 N)), not more
    ok = spec["usable"][:]
    n = m["samples_per_period"]
    err = (got["Y"][:] - spec["Y"][:])[ok][:, 1:]
    expect = np.sqrt(2.0 / (6 * n)) * vr.noise_std[ok][:, None]
    ratio = np.sqrt(np.mean((err / expect) ** 2))
    assert 0.8 < ratio < 1.25


@pytest.mark.parametrize("plant", PLANTS)
def test_missing_values_are_filled_or_rejected_and_counted(direct, steady, plant, tmp_path):
    st, rec, _, spec = direct[plant]
    f = _features(direct, plant)
    rate = ODD_RATE[plant]
    vr = virtual_rig.log(rec, steady[plant], rate_hz=rate, periods=3, drop_fraction=0.02, seed=5)
    y = [v.copy() for v in vr.y]
    y[0][len(y[0]) // 2] = np.nan  # an empty cell as well as absent rows
    gap = slice(len(y[1]) // 3, len(y[1]) // 3 + int(0.2 * rate / rec.grid.f0_hz))
    y[1][gap] = np.nan  # a fifth of a period lost: too long to fill
    iu, iy = UNITS[plant]
    write_recordings(tmp_path, ids=range(len(f)), t_s=vr.t_s, u=vr.u, y=y, rate_hz=rate, input_unit=iu, output_unit=iy)
    imp, got = _import_spectra(st, tmp_path, rec)
    m = imp.summary
    assert m["rejected_missing"] == 1 and m["filled_samples"] > 0
    usable = got["usable"][:]
    settled = spec["usable"][:]  # what the simulator settled (the others may drift)
    assert not usable[1] and usable[settled & (np.arange(len(f)) != 1)].all()
    keep = usable & spec["usable"][:]
    scale_y = np.abs(spec["Y"][:][keep]).max()
    assert np.abs(got["Y"][:][keep] - spec["Y"][:][keep]).max() < max(1e-4 * scale_y, rec.solver.settle_tol)


@pytest.mark.parametrize("plant", PLANTS)
def test_clipping_is_detected_with_or_without_the_stated_range(direct, steady, plant, tmp_path):
    st, rec, _, spec = direct[plant]
    f = _features(direct, plant)
    vr = virtual_rig.log(rec, steady[plant], rate_hz=EVEN_RATE[plant], periods=2)
    peaks = np.array([np.abs(y).max() for y in vr.y])
    full = float(np.quantile(peaks, 0.7))  # the converter saturates the 30 % largest outputs
    clipped = [np.clip(y, -full, full) for y in vr.y]
    expect = int(np.sum(peaks > full * (1 + 1e-6)))
    iu, iy = UNITS[plant]
    for stated, sub in ((None, "plateau"), ((-full, full), "range")):
        folder = tmp_path / sub
        write_recordings(
            folder,
            ids=range(len(f)),
            t_s=vr.t_s,
            u=vr.u,
            y=clipped,
            rate_hz=EVEN_RATE[plant],
            input_unit=iu,
            output_unit=iy,
            y_range=stated,
        )
        imp, got = _import_spectra(st, folder, rec)
        m = imp.summary
        if stated is None:  # from the flat tops alone: every plateau of >= 1 % of a period is found
            # cut by 2 % of their peak or more, and not flat all along (a record stuck at full scale looks
            # like a constant output: only the stated range tells them apart)
            flat = np.array([np.ptp(y) == 0 for y in clipped])
            deep = int(np.sum((peaks > full * 1.02) & ~flat))
            assert deep <= m["rejected_clipped"] <= expect and deep > 0.1 * len(f)
        else:  # anything reaching the stated full scale
            assert m["rejected_clipped"] >= expect
        assert got["usable"][:].sum() == len(f) - m["rejected_clipped"]


def test_drift_is_flagged_but_noise_is_not():
    """An output still creeping by 3 % of its amplitude per period is drift; 30 dB noise alone is not."""
    h, n, p = 5, 200, 4
    x = synthesise(sine_features(h, [(1, 1.0, 0.3), (3, 0.2, 1.0)]), h, n, p)
    idx = np.arange(x.size)
    rng = np.random.default_rng(0)
    kw = dict(rate_hz=200.0, period_s=1.0, harmonics=h, periods=p, samples_per_period=n, settle_tol=1e-6, max_gap=2)
    sigma = np.sqrt(np.var(x) / 1e3)
    noisy = [condition(idx, x, x + sigma * rng.standard_normal(x.size), **kw) for _ in range(50)]
    assert sum(not c.settled for c in noisy) == 0
    creep = x * (1 + 0.03 * idx / n)
    c = condition(idx, x, creep + sigma * rng.standard_normal(x.size), **kw)
    assert not c.settled and c.drift == pytest.approx(0.09 * np.abs(x[:n]).max(), rel=0.15)
    # the creep is not counted as noise: the SNR estimate stays at the 30 dB put in
    assert c.snr_db_y == pytest.approx(30.0, abs=0.7)
    # one clean period per record: exact coefficients, no SNR or drift to estimate
    c1 = condition(np.arange(n), x[:n], x[:n], **dict(kw, periods=1))
    np.testing.assert_allclose(analyse(c1.y, h, 1), analyse(x[:n], h, 1), atol=1e-14)
    assert np.isnan(c1.snr_db_y) and c1.settled


@pytest.mark.parametrize("plant", PLANTS)
def test_excite_writes_the_simulated_design_and_refuses_bad_rates(direct, plant, tmp_path):
    _, rec, sim, spec = direct[plant]
    res = run_excite(rec, tmp_path / "x", rate_hz=EVEN_RATE[plant])
    meta = json.loads((tmp_path / "x" / "excitation.json").read_text())
    assert meta["samples_per_period"] == round(EVEN_RATE[plant] / rec.grid.f0_hz) == res.samples_per_period
    assert meta["settle_s"] == rec.solver.max_settle_periods * rec.grid.period_s
    row = np.loadtxt(tmp_path / "x" / "signals" / "signal_000007.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(analyse(row[:, 1], rec.grid.harmonics, 1), spec["U"][7], atol=1e-12)
    d = np.genfromtxt(tmp_path / "x" / "design.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(d["combination"], open_zarr(sim)["combination"][:])
    bad = tmp_path / "bad"
    p = cli("excite", "--plant", plant, "--scale", "quick", "--export", bad, "--rate", "1234.5")
    assert p.returncode == 2 and "samples per period" in p.stderr and not bad.exists()
    p = cli("excite", "--plant", plant, "--scale", "quick", "--export", tmp_path / "x")
    assert p.returncode == 2 and "not empty" in p.stderr


RIG_SPEC = """
name = "bench_rig"
[plant]
kind = "rig"
input_unit = "V"
output_unit = "rad"
display_unit = "deg"
display_scale = 57.29577951308232
settle_s = 12.0
[grid]
f0_hz = 1.0
harmonics = 5
[excitation]
min_components = 3
max_components = 3
dc_amplitude = [0.0, 0.1]
ac_amplitude = [0.0, 0.35]
samples = 200
[solver]
dt_s = 0.005
settle_tol = 1.745e-5
record_periods = 3
record_samples_per_period = 200
[surrogate]
hidden = [64, 64]
epochs = 30
batch_size = 64
lr = 3e-3
lr_schedule = "onecycle"
[generator]
max_components = 3
[generator.network]
hidden = [32, 32]
epochs = 10
batch_size = 128
[generator.references]
fundamental = 1
amplitude = [0.1, 0.22]
samples = 500
"""


def test_a_rig_without_a_simulator_runs_excite_import_spectra_surrogate(tmp_path):
    """kind = "rig": excite and import work, simulate and validate are refused with exit 2."""
    spec = tmp_path / "rig.toml"
    spec.write_text(RIG_SPEC)
    store = tmp_path / "store"
    p = cli("simulate", "--recipe", spec, store=store)
    assert p.returncode == 2 and "no simulator" in p.stderr and "excite" in p.stderr
    assert tree_snapshot(store) == {}
    run = tmp_path / "run"
    cli("excite", "--plant-spec", spec, "--export", run, "--format", "zarr", check=0)
    meta = json.loads((run / "excitation.json").read_text())
    assert meta["settle_s"] == 12.0 and meta["play_periods"] == 15
    # the "rig" is the friction model behind a 30 dB logger at 1 kHz
    import zarr

    u_period = zarr.open_group(str(run / "inputs.zarr"), mode="r")["u"][:]
    fric, _ = load_recipe("friction", "quick")
    truth = virtual_rig.steady_state(fric, analyse(u_period, 5, 1))
    vr = virtual_rig.log(fric, truth, rate_hz=1000.0, periods=3, snr_db=30.0)
    write_recordings(
        run,
        ids=range(len(u_period)),
        t_s=vr.t_s,
        u=vr.u,
        y=[y * 180 / np.pi for y in vr.y],
        rate_hz=1000.0,
        input_unit="V",
        output_unit="deg",
    )
    p = cli("import", run, store=store, check=0)
    assert "estimated SNR of y: median 3" in p.stderr
    cli("spectra", store=store, check=0)
    st = Store(store)
    got = open_zarr(st.latest("spectra"))
    # imported Y_hat (rad) against the plant's true steady state: off by the averaged noise, no more
    y_true = analyse(truth.y_period, 5, 1)
    coef_std = vr.noise_std[:, None] * np.sqrt(2.0 / (3 * 1000))
    assert got["usable"][:].all()
    assert np.max(np.abs(got["Y"][:] - y_true)[:, 1:] / coef_std) < 5.0
    cli("fit-surrogate", store=store, check=0)
    sur = st.latest("surrogate")
    assert sur.manifest["metrics"]["signals_used"] == 200
    cli("fit-generator", store=store, check=0)
    p = cli("validate", "--ref", "sin10deg", store=store)
    assert p.returncode == 2 and "no simulator" in p.stderr
    p = cli("export", "--ref", "sin10deg", "--out", tmp_path / "ff.csv", store=store)
    assert p.returncode == 2 and "plant kind 'rig' has no named references" in p.stderr and "--ref-file" in p.stderr
    ref = tmp_path / "task.toml"
    ref.write_text('name = "task"\n[[component]]\namplitude = 8.0\nunit = "deg"\nfrequency_hz = 1.0\n')
    p = cli("export", "--ref-file", ref, "--out", tmp_path / "ff.csv", store=store, check=0)
    assert "no simulator to validate this input on: `harmonicff refine --rig`" in p.stderr, p.stderr


def test_the_noise_allowance_is_what_noise_alone_gives():
    """Two noisy looks at one settled period: the largest change of its harmonic coefficients exceeds the
    allowance about as often as the false-alarm rate says (Monte Carlo against the formula)."""
    import torch

    from harmonicff.settling import JUDGE_FALSE_ALARM, _coefficients, noise_allowance

    g = torch.Generator().manual_seed(7)
    n, h, trials, sigma = 400, 6, 40000, 0.3
    theta = 2 * np.pi * torch.arange(n, dtype=torch.float64) / n
    y = (1.0 + torch.sin(theta) + 0.2 * torch.cos(3 * theta)).expand(trials, n)
    look = [_coefficients(y + sigma * torch.randn(trials, n, generator=g, dtype=torch.float64), h) for _ in range(2)]
    change = (look[0] - look[1]).abs().amax(dim=1)
    rate = float((change > noise_allowance(torch.tensor(sigma), n, h)).double().mean())
    # the union bound over H + 1 coefficients, the mean's tighter: a little under the nominal rate
    assert 0.4 * JUDGE_FALSE_ALARM < rate <= 1.2 * JUDGE_FALSE_ALARM, rate
    # the coefficients are those of the packing: a unit sine is c_1 = -j
    np.testing.assert_allclose(_coefficients(torch.sin(theta)[None, :], 2)[0].numpy(), [0, -1j, 0], atol=1e-12)


@pytest.mark.parametrize("plant", PLANTS_EHA_SLOW)
def test_settling_judged_from_the_noisy_output_ends_within_the_noise(direct, plant):
    """A rig sees only its noisy output: judged that way, each signal settles sooner on average (the
    noise hides changes below it), and what it records is the model-judged steady state to within a few
    times the tolerance plus the noise's allowance."""
    import torch

    from harmonicff.settling import noise_allowance

    _, rec, _, spec = direct[plant]
    u = spec["U"][:16]
    model = virtual_rig.steady_state(rec, u)
    noisy = virtual_rig.steady_state(rec, u, judge_snr_db=30.0, judge_seed=3)
    h = rec.grid.harmonics
    assert model.settle_periods.min() >= 1 and noisy.settle_periods.min() >= 1
    assert noisy.settle_periods.mean() <= model.settle_periods.mean()
    err = np.abs(analyse(model.y_period, h, 1) - analyse(noisy.y_period, h, 1)).max(axis=1)
    sigma = torch.as_tensor(np.sqrt(model.y_period.var(axis=1) / 1e3))
    bound = rec.solver.settle_tol + noise_allowance(sigma, rec.solver.record_samples_per_period, h).numpy()
    assert np.all(err <= 4 * bound), (err / bound).max()


def test_a_settling_judgement_the_rig_cannot_make_is_refused(direct, tmp_path):
    from harmonicff.errors import UserError

    _, rec, _, spec = direct["friction"]
    kw = dict(rate_hz=1000.0, periods=2, start_s=0.0)
    with pytest.raises(UserError, match="needs an SNR"):
        virtual_rig.record_to_zarr(tmp_path, rec, spec["U"][:2], judge="noisy", **kw)
    with pytest.raises(UserError, match="'model' or 'noisy'"):
        virtual_rig.record_to_zarr(tmp_path, rec, spec["U"][:2], snr_db=30.0, judge="oracle", **kw)
    assert not (tmp_path / "recordings.zarr").exists()  # refused before anything is written


# the allowance (max_settle_periods) under which some of the first 16 design inputs do not settle: the
# friction motor settles in 2-3 periods, so it gets 3; the EHA's slow DC mode outlasts its quick 10
SHORT_ALLOWANCE = {"friction": 3, "eha": 10}


@pytest.mark.parametrize("plant", PLANTS_EHA_SLOW)
def test_a_signal_the_virtual_rig_did_not_see_settle_is_listed_unsettled_and_not_used(direct, plant, tmp_path):
    """The virtual rig logs one settled period over and over, so its log cannot show the drift a real
    rig's would: a signal not judged settled within the allowance is named in recording.json's
    `unsettled`, and import counts it and leaves it out."""
    st, rec, _, spec = direct[plant]
    rec = rec.model_copy(
        update={"solver": rec.solver.model_copy(update={"max_settle_periods": SHORT_ALLOWANCE[plant]})}
    )
    u = spec["U"][:16]
    expected = np.flatnonzero(~virtual_rig.steady_state(rec, u).converged)
    assert 0 < len(expected) < len(u)
    folder = tmp_path / "rec"
    logged = virtual_rig.record_to_zarr(folder, rec, u, rate_hz=EVEN_RATE[plant], periods=3, start_s=0.0, snr_db=40.0)
    assert np.array_equal(np.flatnonzero(~logged.converged), expected)
    assert json.loads((folder / "recording.json").read_text())["unsettled"] == expected.tolist()
    imp = run_import(folder, Store(tmp_path / "s"), recipe=rec, periods=3)
    assert imp.metrics.rig_unsettled == len(expected) and imp.metrics.usable == len(u) - len(expected)
    converged = open_zarr(imp.artifact)["converged"][:]
    assert np.array_equal(np.flatnonzero(~converged), expected)


@pytest.mark.parametrize("plant", PLANTS_EHA_SLOW)
def test_a_long_log_of_few_signals_is_chunked_by_bytes_not_by_8192_rows(direct, plant, tmp_path, monkeypatch):
    """zarr writes whole chunks: 8192 rows of a long log (3 signals at 1 MHz, 4 periods) asked for a 262 GB
    buffer and died with MemoryError. A chunk is now at most MAX_CHUNK_BYTES; a usual log keeps its 8192
    rows (the same bytes as before), and the values do not depend on the chunking."""
    import zarr

    _, rec, _, spec = direct[plant]
    u = spec["U"][:5]
    kw = {"rate_hz": EVEN_RATE[plant], "periods": 2, "start_s": 0.0, "snr_db": 40.0}
    virtual_rig.record_to_zarr(tmp_path / "usual", rec, u, **kw)
    usual = zarr.open_group(str(tmp_path / "usual" / "recordings.zarr"), mode="r")
    m = usual["u"].shape[1]
    assert usual["u"].chunks == (virtual_rig.RECORD_CHUNK, m)
    monkeypatch.setattr(virtual_rig, "MAX_CHUNK_BYTES", 2 * 8 * m + 7)  # room for two rows of a signal
    virtual_rig.record_to_zarr(tmp_path / "long", rec, u, **kw)
    long = zarr.open_group(str(tmp_path / "long" / "recordings.zarr"), mode="r")
    assert long["u"].chunks == (2, m) and long["y"].chunks == (2, m)
    for name in ("u", "y"):
        assert np.array_equal(long[name][:], usual[name][:])
