"""validate on the quick scale: the report's numbers, files and figures, for both plants."""

import csv
import json
import re

import numpy as np
import pytest
import zarr

from harmonicff.recipes import load_recipe
from harmonicff.references import named_reference, reference_from_file

from .conftest import PLANTS, PLANTS_EHA_SLOW, cli


@pytest.mark.parametrize("plant", PLANTS)
def test_validate_report_files_and_numbers(quick_runs, plant):
    st, rec, results = quick_runs[plant]
    names = {"friction": ["sin7deg", "sin10deg"], "eha": ["twoharm", "threeharm", "square45mm"]}[plant]
    assert [r.summary["reference"] for r in results] == names
    for r in results:
        a = r.artifact
        for f in ["report.json", "report.md", "u.csv", "signals.zarr/zarr.json"] + [
            f"figures/{n}.png" for n in ("input_spectrum", "tracking_time", "tracking_freq", "error", "input", "bode")
        ]:
            assert a.file(f).is_file(), f
        rep = json.loads(a.file("report.json").read_text())
        m = r.summary
        # simulated data: the plant played is the one the data came from, so no note that it may not be
        assert m["data"]["source"] == "simulate" and "not of the rig" not in a.file("report.md").read_text()
        dd = rep["results"][m["input"]]
        # the constraint layer held on the plant input: at most N components, the reference's own among them
        ref = named_reference(plant, m["reference"], rec.grid)
        ref_bins = np.flatnonzero(np.hypot(ref.features[1::2], ref.features[2::2]) > 1e-9) + 1
        assert dd["input_components"] <= max(rec.generator.max_components, len(ref_bins))
        if len(ref_bins) > rec.generator.max_components:
            assert any("all 3 of the reference's are kept" in w for w in m["warnings"])
        amps = np.asarray(dd["input_amplitude_per_bin"])
        assert np.all(amps[ref_bins] > 0)
        # the time-domain error is consistent with the stored signals
        g = zarr.open_group(str(a.file("signals.zarr")), mode="r")
        spp = rec.solver.record_samples_per_period
        row = g.attrs["inputs"].index(m["input"])
        assert g.attrs["headline"] == m["input"] == "data_driven_polished"
        e = (g["y"][row, -spp:] - g["y_ref"][-spp:]) * (180 / np.pi if plant == "friction" else 1e3)
        assert np.max(np.abs(e)) == pytest.approx(m["max_abs_error"], rel=1e-9)
        # u.csv is one period of the played input at the recorded rate
        rows = list(csv.reader(a.file("u.csv").open()))
        assert rows[0] == ["t_s", {"friction": "u_V", "eha": "u_A"}[plant]] and len(rows) == spp + 1
        assert float(rows[1][1]) == pytest.approx(g["u"][row, 0], rel=1e-9)


def test_friction_truncated_analytic_benchmark(quick_runs):
    """The truncated c(v) is independent of the learning: 0.354 deg on sin10deg, 0.262 on sin7deg."""
    _, _, results = quick_runs["friction"]
    by = {r.summary["reference"]: r.summary for r in results}
    assert by["sin10deg"]["analytic_max_abs_error"] == pytest.approx(0.354, abs=0.004)
    assert by["sin7deg"]["analytic_max_abs_error"] == pytest.approx(0.262, abs=0.004)


def test_square_wave_errors_against_grid_part_and_full(quick_runs):
    _, _, results = quick_runs["eha"]
    sq = next(r.summary for r in results if r.summary["reference"] == "square45mm")
    assert sq["max_abs_error_full_reference"] > 40  # the jump dominates against the full square wave
    assert sq["max_abs_error"] < sq["max_abs_error_full_reference"]


def test_validate_cli_json_and_ref_file(quick_runs, tmp_path):
    st, rec, results = quick_runs["friction"]
    p = cli("validate", "--ref", "sin10deg", "--json", "--quiet", store=st.root, check=0)
    m = json.loads(p.stdout)
    assert m["reference"] == "sin10deg" and "cache hit" in p.stderr
    f = tmp_path / "r.toml"
    f.write_text('name = "mine"\n[[component]]\namplitude = 10.0\nunit = "deg"\nfrequency_hz = 1.0\nphase_rad = 0.0\n')
    p2 = cli("validate", "--ref-file", f, "--json", "--quiet", store=st.root, check=0)
    m2 = json.loads(p2.stdout)
    # the same reference as sin10deg, given by file: the same numbers
    assert m2["max_abs_error"] == pytest.approx(m["max_abs_error"], rel=1e-9)
    bad = cli("validate", "--ref", "sin99deg", store=st.root)
    assert bad.returncode == 2 and "valid: sin7deg, sin10deg" in bad.stderr
    # --no-figures: the same numbers, in an artifact of its own that holds no figure
    p3 = cli("validate", "--ref", "sin10deg", "--no-figures", "--json", "--quiet", store=st.root, check=0)
    m3 = json.loads(p3.stdout)
    plain = st.resolve(m3.pop("key"), "validate")
    assert m3 == {k: v for k, v in m.items() if k != "key"} and plain.key != m["key"] and "built" in p3.stderr
    assert not list(plain.path.glob("figures/*.png")) and not plain.file("report.html").exists()


@pytest.mark.parametrize(
    "body,needle",
    [
        ('[[component]]\namplitude = nan\nunit = "deg"\nfrequency_hz = 1.0\n', "non-finite"),
        ('[[component]]\namplitude = 1.0\nunit = "deg"\nfrequency_hz = 1.5\n', "k = 1.5"),
        ('[samples]\nunit = "deg"\nvalues = []\n', "at least 12 samples"),
        ('[samples]\nunit = "deg"\nvalues = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, inf]\n', "NaN or inf"),
        # a CSV of samples, what a motion-profile tool writes: the message shows what a reference file is
        ("t_s,y_deg\n0,0\n0.001,0.0628\n", r"malformed TOML .*a reference file is TOML, e\.g\. .*\[samples\] unit"),
    ],
)
def test_bad_reference_files_are_refused(tmp_path, body, needle):
    from harmonicff.errors import UserError

    rec, _ = load_recipe("friction", "quick")
    f = tmp_path / "r.toml"
    f.write_text(body)
    with pytest.raises(UserError, match=needle):
        reference_from_file(f, rec.grid)


def write_toml_samples(path, vals):
    path.write_text('[samples]\nunit = "deg"\nvalues = [' + ", ".join(f"{v:.17g}" for v in vals) + "]\n")
    return path


def test_sampled_reference_file_matches_components(tmp_path):
    rec, _ = load_recipe("friction", "quick")
    t = np.arange(64) / 64
    vals = 10 * np.sin(2 * np.pi * t) + 2 * np.sin(2 * np.pi * 3 * t + 0.5)
    r = reference_from_file(write_toml_samples(tmp_path / "s.toml", vals), rec.grid)
    assert np.hypot(r.features[1], r.features[2]) == pytest.approx(np.radians(10), rel=1e-12)
    assert np.hypot(r.features[5], r.features[6]) == pytest.approx(np.radians(2), rel=1e-12)


def write_csv_reference(path, t, vals, header="t_s,y_deg"):
    path.write_text(header + "\n" + "".join(f"{a:.12g},{b:.17g}\n" for a, b in zip(t, vals, strict=True)))
    return path


def test_a_csv_reference_is_the_toml_samples_bit_for_bit(tmp_path):
    """A motion-profile tool writes one period as t_s,y_deg rows: read as the same [samples] in a TOML file."""
    rec, _ = load_recipe("friction", "quick")
    t = np.arange(64) / 64
    vals = 10 * np.sin(2 * np.pi * t) + 2 * np.sin(2 * np.pi * 3 * t + 0.5)
    toml = write_toml_samples(tmp_path / "task.toml", vals)
    r_csv = reference_from_file(write_csv_reference(tmp_path / "task.csv", t, vals), rec.grid)
    r_toml = reference_from_file(toml, rec.grid)
    assert r_csv.name == "task" and np.array_equal(r_csv.features, r_toml.features)
    tt = np.linspace(0, 3, 1001)
    assert np.array_equal(r_csv.waveform(tt), r_toml.waveform(tt))
    assert np.hypot(r_csv.features[1], r_csv.features[2]) == pytest.approx(np.radians(10), rel=1e-12)
    # as a spreadsheet saves it: a byte-order mark and CRLF line ends
    excel = tmp_path / "excel.csv"
    excel.write_bytes(b"\xef\xbb\xbf" + (tmp_path / "task.csv").read_bytes().replace(b"\n", b"\r\n"))
    assert np.array_equal(reference_from_file(excel, rec.grid).features, r_toml.features)
    # the unit in the header converts: the same motion in rad
    r_rad = reference_from_file(write_csv_reference(tmp_path / "rad.csv", t, np.radians(vals), "t_s,y_rad"), rec.grid)
    assert np.allclose(r_rad.features, r_csv.features, rtol=0, atol=1e-15)


def test_validate_takes_a_csv_reference_as_its_toml_samples(quick_runs, tmp_path):
    st = quick_runs["friction"][0]
    t = np.arange(200) / 200
    vals = 8 * np.sin(2 * np.pi * t) + 1.5 * np.cos(2 * np.pi * 2 * t)
    toml = write_toml_samples(tmp_path / "task.toml", vals)
    got = {}
    for f in (write_csv_reference(tmp_path / "task.csv", t, vals), toml):
        p = cli("validate", "--ref-file", f, "--no-figures", "--json", "--quiet", store=st.root, check=0)
        assert p.returncode == 0, p.stderr
        got[f.suffix] = json.loads(p.stdout)
    # the same reference and waveform by either file: the same numbers, in artifacts of their own (the key
    # covers the file's digest)
    assert got[".csv"]["key"] != got[".toml"]["key"]
    assert {k: v for k, v in got[".csv"].items() if k != "key"} == {k: v for k, v in got[".toml"].items() if k != "key"}


def csv_rows(n=64, period=1.0, start=0.0, endpoint=False):
    t = start + np.arange(n + endpoint) * period / n
    return "".join(f"{a:.12g},{np.sin(2 * np.pi * a):.17g}\n" for a in t)


@pytest.mark.parametrize(
    "body,needle",
    [
        ("", "empty"),
        ("t,y\n" + csv_rows(), "starts with t_s,y_<unit>"),
        ("t_s,y_deg,extra\n" + csv_rows(), "starts with t_s,y_<unit>"),
        ("t_s,y_furlong\n" + csv_rows(), "unknown unit 'furlong'"),
        ("t_s,y_mm\n" + csv_rows(), "length cannot be converted to angle"),
        ("t_s,y_deg\n0,nan\n" + csv_rows()[4:], "each row is two plain numbers"),
        ("t_s,y_deg\n0,1_0\n", "each row is two plain numbers"),
        ("t_s,y_deg\n0,1,2\n", "each row is two plain numbers"),
        ("t_s,y_deg\n0,__import__('os')\n", "each row is two plain numbers"),
        ("t_s,y_deg\n" + csv_rows().replace("0,0\n", "0,1e400\n", 1), "the values contain NaN or inf"),
        ("t_s,y_deg\n1e400,0\n" + csv_rows()[4:], "a time overflows"),
        ("t_s,y_deg\n" + csv_rows(start=0.5), "rise evenly from t_s = 0"),
        ("t_s,y_deg\n" + csv_rows().replace("0.5,", "0.5001,", 1), "not evenly spaced"),
        ("t_s,y_deg\n" + csv_rows(endpoint=True), "the period's end"),
        ("t_s,y_deg\n" + csv_rows(period=2.0), "give one period"),
        ("t_s,y_deg\n" + csv_rows(n=8), "at least 12 samples"),
        ("t_s,y_deg\n0,1\n", "1 row(s)"),
        ("t_s,y_deg\n" + csv_rows().replace("0,0\n", "0,1e9\n", 1), "beyond"),
    ],
)
def test_bad_csv_references_are_refused(tmp_path, body, needle):
    from harmonicff.errors import UserError

    rec, _ = load_recipe("friction", "quick")
    f = tmp_path / "r.csv"
    f.write_text(body)
    with pytest.raises(UserError, match=re.escape(needle)):
        reference_from_file(f, rec.grid, "rad")


def test_a_csv_reference_message_names_the_line_of_the_file(tmp_path):
    """Blank lines are passed over, and the line a message names is the file's own (an editor's)."""
    from harmonicff.errors import UserError

    rec, _ = load_recipe("friction", "quick")
    rows = csv_rows().splitlines()
    rows[10] = "0.16,0"  # row 10 after the header and a blank line: line 13
    f = tmp_path / "r.csv"
    f.write_text("t_s,y_deg\n\n" + "\n".join(rows) + "\n")
    with pytest.raises(UserError, match="0.16 s at line 13 against a step of 0.015625 s"):
        reference_from_file(f, rec.grid, "rad")


@pytest.mark.parametrize("stem", ["task\x1b[2J", "a" * 201])
def test_a_csv_reference_whose_file_name_is_no_reference_name_is_refused(tmp_path, stem):
    """A CSV reference is named after its file: the name goes into reports, the C header and manifests, so
    it is held to what a TOML file's `name` is (printable, at most 200 characters)."""
    from harmonicff.errors import UserError

    rec, _ = load_recipe("friction", "quick")
    f = tmp_path / f"{stem}.csv"
    f.write_text("t_s,y_deg\n" + csv_rows())
    with pytest.raises(UserError, match="name must be printable text of at most 200 characters"):
        reference_from_file(f, rec.grid, "rad")


def test_a_csv_reference_that_is_no_text_is_refused(tmp_path):
    from harmonicff.errors import UserError

    rec, _ = load_recipe("friction", "quick")
    f = tmp_path / "r.csv"
    f.write_bytes(b"t_s,y_deg\n\xff\xfe\n")
    with pytest.raises(UserError, match="not UTF-8"):
        reference_from_file(f, rec.grid, "rad")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(UserError, match="is a directory"):
        reference_from_file(tmp_path / "dir.csv", rec.grid, "rad")


def test_reference_outside_training_class_is_warned_and_marked(quick_runs, tmp_path):
    st, rec, _ = quick_runs["friction"]
    f = tmp_path / "big.toml"
    f.write_text('name = "big"\n[[component]]\namplitude = 20.0\nunit = "deg"\nfrequency_hz = 1.0\n')
    p = cli("validate", "--ref-file", f, "--json", store=st.root, check=0)
    m = json.loads(p.stdout)
    assert "warning" in p.stderr and "outside the trained range" in p.stderr and "0.349" in p.stderr
    assert m["outside_training_class"] is True and any("0.349" in w for w in m["warnings"])
    # a cache hit ran nothing that warned: its "(!)" was unexplained; the recorded warnings are repeated
    again = cli("validate", "--ref-file", f, store=st.root, check=0)
    assert again.returncode == 0 and "(cache hit)" in again.stderr and "big (!)" in again.stderr, again.stderr
    assert "outside the trained range" in again.stderr and "0.349" in again.stderr
    assert "recorded by validate" in again.stderr and "recorded by" not in p.stderr
    inside = json.loads(cli("validate", "--ref", "sin10deg", "--json", "--quiet", store=st.root, check=0).stdout)
    assert inside["outside_training_class"] is False


def test_log_axes_are_labelled_in_plain_numbers_and_floored_above_round_off():
    """Math text is off in every figure (names are drawn as typed), so matplotlib's 10^k log labels used
    to be drawn as their TeX source; and a 1e-17 bar stretched the axis over 16 decades."""
    from harmonicff.report import plain_log_axis, plain_pyplot

    plt = plain_pyplot()
    fig, ax = plt.subplots()
    values = np.array([2.0, 0.3, 0.004, 1e-17])
    ax.bar(np.arange(4), values)
    plain_log_axis(ax, values)
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    plt.close(fig)
    assert labels and not any("$" in x or "mathdefault" in x for x in labels), labels
    assert all(float(x) > 0 for x in labels)
    lo, hi = ax.get_ylim()
    assert lo == pytest.approx(2.0e-6 / 2) and hi == pytest.approx(4.0)


@pytest.mark.parametrize("plant", PLANTS)
def test_fit_surrogate_draws_its_training_curves_and_parity(quick_runs, plant):
    st, _, _ = quick_runs[plant]
    sur = st.latest("surrogate", plant=plant)
    for name in ("training", "parity"):
        png = sur.file(f"figures/{name}.png")
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"figures/{name}.png" in sur.manifest["files"]


def test_the_html_report_embeds_the_figures_and_escapes_a_hostile_name(quick_runs, tmp_path):
    import base64

    from harmonicff.pipeline.validate import run_validate

    st, _, _ = quick_runs["friction"]
    f = tmp_path / "r.toml"
    f.write_text(
        'name = "<script>alert(1)</script> & <b>"\n[[component]]\namplitude = 9.0\nunit = "deg"\n'
        "frequency_hz = 1.0\nphase_rad = 0.0\n"
    )
    art = run_validate(st, ref_file=f).artifact
    page = art.file("report.html").read_text()
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt; &amp; &lt;b&gt;" in page
    imgs = page.split("src='data:image/png;base64,")[1:]
    names = ("input_spectrum", "tracking_time", "tracking_freq", "error", "input", "bode")
    assert len(imgs) == len(names)
    for name, chunk in zip(names, imgs, strict=True):
        assert base64.b64decode(chunk.split("'")[0]) == art.file(f"figures/{name}.png").read_bytes()
    assert f"{art.manifest['metrics']['max_abs_error']:.4g} deg" in page


@pytest.mark.parametrize("plant", PLANTS_EHA_SLOW)
def test_figures_keep_legends_off_the_data_and_draw_phase_beside_magnitude(quick_runs, plant, tmp_path, monkeypatch):
    from harmonicff import report
    from harmonicff.pipeline.task import resolve_task, task_names
    from harmonicff.pipeline.validate import _validate_into
    from harmonicff.progress import SilentProgress

    st, rec, _ = quick_runs[plant]
    ref = {"friction": "sin10deg", "eha": "twoharm"}[plant]
    task = resolve_task(st, task_names({"plant": plant, "ref_name": ref}, "validate"), stage="validate")
    figs = {}

    def keep(plt, fig, path):  # saved (the HTML report embeds the files) and kept open to measure
        figs[path.stem] = fig
        fig.savefig(path, dpi=40)

    monkeypatch.setattr(report, "save", keep)
    _validate_into(tmp_path, task, SilentProgress(), True)
    assert sorted(figs) == sorted(n for n, _ in report.FIGURES)
    for name, fig in figs.items():
        fig.canvas.draw()
        page = fig.bbox
        for ax in fig.axes:
            leg = ax.get_legend()
            if leg is None:
                continue
            box = leg.get_window_extent()
            assert not box.overlaps(ax.get_window_extent()), f"{name}: a legend covers the axes {ax.get_title()!r}"
            assert page.x0 <= box.x0 and box.x1 <= page.x1 + 1 and page.y0 <= box.y0, f"{name}: legend cut off"
    # tracking_freq: magnitude left, phase right; the reference's phase is its own
    (a1, p1), (_, p2) = np.array(figs["tracking_freq"].axes).reshape(2, 2)
    line = next(x for x in p1.get_lines() if x.get_label() == "reference")
    ph = np.asarray(line.get_ydata(), dtype=float)
    want = np.degrees(np.angle(task.reference.features[1::2] + 1j * task.reference.features[2::2]))
    amp = np.hypot(task.reference.features[1::2], task.reference.features[2::2])
    np.testing.assert_allclose(ph[1:][amp > 0.01 * amp.max()], want[amp > 0.01 * amp.max()], atol=1e-9)
    assert np.isnan(ph[1:][amp == 0]).all()  # no phase is drawn for a component that is not there
    assert "phase" in p1.get_ylabel() and "phase" in p2.get_ylabel() and "|Y|" in a1.get_ylabel()
    for fig in figs.values():
        report.plain_pyplot().close(fig)


@pytest.mark.parametrize("plant", PLANTS)
def test_validate_says_when_its_figures_are_not_of_a_steady_state(quick_runs, plant):
    """The headline output's change between the last two periods played is the stored signals' own, and
    a change of settle_tol or more is said; one settling period from rest is never a steady state."""
    from harmonicff.pipeline.validate import steadiness_warnings, tracking_metrics
    from harmonicff.playback import play
    from harmonicff.results import ClassErrors

    _, rec, results = quick_runs[plant]
    spp, tol = rec.solver.record_samples_per_period, rec.solver.settle_tol
    scale, unit = (180 / np.pi, "deg") if plant == "friction" else (1e3, "mm")
    for r in results:
        m = r.summary
        g = zarr.open_group(str(r.artifact.file("signals.zarr")), mode="r")
        y = g["y"][g.attrs["inputs"].index(m["input"])]
        change = np.max(np.abs(y[-spp:] - y[-2 * spp : -spp]))
        assert m["steady_state_change"] == pytest.approx(change * scale, rel=1e-12)
        assert any("not a steady state" in w for w in m["warnings"]) == (change >= tol)
        vr = m["validation_references"]
        assert 0 <= vr["unsettled"] <= vr["references"] and vr["steady_state_change_max"] >= 0
        assert any("class references are not at a steady state" in w for w in m["warnings"]) == (vr["unsettled"] > 0)
    # one period of settling from rest: the played output is still far from periodic
    short = rec.model_copy(update={"validation": rec.validation.model_copy(update={"settle_periods": 1})})
    ref = named_reference(plant, results[0].summary["reference"], rec.grid)
    played = play(short, g["u_features"][0], 2, spp)
    first = np.max(np.abs(played.y[0, spp:] - played.y[0, :spp]))
    tm = tracking_metrics(short, ref, played, 0, spp, scale)
    assert tm["steady_state_change"] == pytest.approx(first * scale, rel=1e-12) and first > 10 * tol
    classes = ClassErrors(unit=unit, time_mse=1.0, freq_mse=1.0, references=8, steady_state_change_max=0.5, unsettled=3)
    said = steadiness_warnings(short, first, classes, scale, unit)
    assert (
        len(said) == 2
        and f"changes by {first * scale:.3g} {unit}" in said[0]
        and f"({rec.solver.max_settle_periods}: the larger" in said[0]
    )
    assert said[1].startswith("3 of 8 class references") and f"up to 0.5 {unit}" in said[1]
    assert steadiness_warnings(short, 0.5 * tol, None, scale, unit) == []


@pytest.mark.parametrize("plant", PLANTS_EHA_SLOW)
def test_validate_plays_on_until_the_output_is_steady_as_one_run_would(plant):
    """play(..., until_steady=True) goes on, STEADY_CHUNK periods at a time, to the first chunk where
    every output's last two periods agree within settle_tol, never past steady_limit; its record is
    bitwise that of one run as long; a tolerance nothing meets plays to the limit."""
    from harmonicff.playback import STEADY_CHUNK, last_period_change, play, steady_limit

    rec, _ = load_recipe(plant, "quick")
    spp, tol = rec.solver.record_samples_per_period, rec.solver.settle_tol
    u = np.zeros((3, rec.grid.n_features))
    amp = 0.3 if plant == "friction" else 0.05  # V, A: inside the class's input range
    u[0, 1], u[1, 0], u[1, 2], u[2, 3] = amp, amp, amp, amp
    p = play(rec, u, 1, spp, until_steady=True)
    assert 1 < p.periods <= steady_limit(rec) and (p.periods - 1) % STEADY_CHUNK in (0, steady_limit(rec) - 1)
    assert p.y.shape == (3, p.periods * spp) and p.t.size == p.periods * spp
    assert np.all(last_period_change(p.y, spp) < tol)
    before = last_period_change(p.y[:, : (p.periods - STEADY_CHUNK) * spp], spp)
    assert not np.all(before < tol)  # one chunk fewer was not yet steady (a single period never is)
    one = play(rec, u, p.periods, spp)
    assert np.array_equal(one.y, p.y) and all(np.array_equal(one.faults[k], p.faults[k]) for k in one.faults)
    never = rec.model_copy(update={"solver": rec.solver.model_copy(update={"settle_tol": 0.0})})  # even 0 change fails
    assert play(never, u[:1], 1, spp, until_steady=True).periods == steady_limit(never)


def test_validate_measures_the_same_with_or_without_its_figures(quick_runs, tmp_path):
    """figures=False draws nothing and measures what figures=True measured, bit for bit: the candidates,
    the Bode view's perturbations and the class are played the same way either way. Its artifact has
    another key (its files differ), so a validate that wants the figures, later in the same store, makes
    the artifact with them instead of finding the one without."""
    import shutil

    from harmonicff.pipeline.validate import run_validate
    from harmonicff.store import Store

    st, _, results = quick_runs["friction"]
    drawn = results[0].artifact
    copy = tmp_path / "store"
    shutil.copytree(st.root, copy, ignore=shutil.ignore_patterns("validate"))
    plain = run_validate(
        Store(copy),
        ref_name=drawn.manifest["metrics"]["reference"],
        from_key=drawn.manifest["parents"]["generator"],
        figures=False,
    ).artifact
    assert (
        plain.key != drawn.key and not list(plain.path.glob("figures/*.png")) and not plain.file("report.md").exists()
    )
    assert plain.manifest["config"] == {**drawn.manifest["config"], "figures": False}
    assert plain.manifest["metrics"] == drawn.manifest["metrics"]
    both = [json.loads(a.file("report.json").read_text()) for a in (drawn, plain)]
    assert both[0]["local_gains"] == both[1]["local_gains"] and both[0]["results"] == both[1]["results"]
    again = run_validate(
        Store(copy),
        ref_name=drawn.manifest["metrics"]["reference"],
        from_key=drawn.manifest["parents"]["generator"],
    )
    assert not again.cached and again.artifact.key == drawn.key and list(drawn.path.glob("figures/*.png"))
    assert sorted(p.name for p in again.artifact.path.glob("figures/*.png")) == sorted(
        p.name for p in drawn.path.glob("figures/*.png")
    )


def test_the_transient_left_is_the_geometric_tail_of_the_changes():
    """An output settling on one mode, y_p(t) = s(t) + c rho^p g(t): its last period is c rho^N max|g| from
    the steady state, and transient_left says so exactly from the last three periods; a change that does
    not shrink is unbounded, too few periods unknown, no change none."""
    from harmonicff.playback import transient_left

    n, periods = 50, 9
    t = np.arange(n) / n
    s, g = np.sin(2 * np.pi * t), 0.3 + np.cos(6 * np.pi * t)
    for c, rho in [(0.2, 0.75), (-1.5, 0.4), (3.0, 0.95)]:
        y = np.concatenate([s + c * rho**p * g for p in range(periods)])
        left = transient_left(np.stack([y, -2 * y]), n)
        true = abs(c) * rho ** (periods - 1) * np.max(np.abs(g))
        np.testing.assert_allclose(left, [true, 2 * true], rtol=1e-9)
    rounding = np.concatenate([s + (-1) ** p * 1e-15 * g for p in range(periods)])  # settled: rounding's jitter
    assert transient_left(rounding, n)[0] == 0.0
    growing = np.concatenate([s + 0.1 * 1.1**p * g for p in range(periods)])
    assert transient_left(growing, n)[0] == np.inf
    assert np.isnan(transient_left(np.tile(s, 3), n)[0]) and transient_left(np.tile(s, 4), n)[0] == 0.0
    # from rest, the modes mixed: the larger of the last two ratios, not the last alone
    mixed = np.concatenate([s + c * g for c in (1.0, 0.5, 0.1, 0.06)])  # changes 0.5, 0.4, 0.04 of max|g|
    np.testing.assert_allclose(transient_left(mixed, n), 0.04 * 0.8 / 0.2 * np.max(np.abs(g)), rtol=1e-9)


def test_validate_plays_on_until_its_max_error_is_measured_to_five_percent():
    """With a settle_tol so loose that the period-to-period rule stops at the first periods, an error
    measured there is off by more than 5 % of itself; play_to_steady given the references plays on until
    the transient left is under 5 % of each max |e|, and the max |e| then is the one a long play measures,
    within that. The rows without a reference (NaN) do not hold the batch. The EHA only: the friction
    plant is within 1e-8 rad of its steady state after three periods, under any error its content off the
    grid leaves (1e-3 rad here)."""
    plant = "eha"
    from harmonicff.playback import TRANSIENT_SHARE, play, play_to_steady, transient_left
    from harmonicff.spectral import analyse, synthesise

    rec, _ = load_recipe(plant, "quick")
    spp, h = rec.solver.record_samples_per_period, rec.grid.harmonics
    loose = rec.model_copy(update={"solver": rec.solver.model_copy(update={"settle_tol": 1.0})})
    loose = loose.model_copy(update={"validation": rec.validation.model_copy(update={"settle_periods": 2})})
    u = np.zeros((2, rec.grid.n_features))
    amp = 0.3 if plant == "friction" else 0.05  # V, A: inside the class's input range
    u[:, 1] = amp
    steady = play(rec, u[:1], 20, spp).y[0, -spp:]  # within 1e-8 m of its steady state
    ref = analyse(steady[None, :], h, 1)[0] * 1.02  # a reference 2 % off what the input tracks
    yr = synthesise(ref, h, spp)
    truth = np.max(np.abs(steady - yr))

    def max_e(y):
        return np.max(np.abs(y[-spp:] - yr))

    early = play_to_steady(loose, u)
    assert early.periods == loose.validation.settle_periods + loose.validation.measure_periods
    assert abs(max_e(early.y[0]) - truth) > TRANSIENT_SHARE * truth  # the loose rule's figure is off
    refs = np.stack([ref, np.full_like(ref, np.nan)])
    p = play_to_steady(loose, u, refs)
    assert p.periods > early.periods
    assert transient_left(p.y[:1], spp)[0] <= TRANSIENT_SHARE * max_e(p.y[0])
    assert abs(max_e(p.y[0]) - truth) <= TRANSIENT_SHARE * truth
    assert play_to_steady(loose, u, np.full_like(refs, np.nan)).periods == early.periods
