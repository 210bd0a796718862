"""Trust: artifacts and rig folders are data and never run code; keys cover what artifacts depend on;
no silently wrong waveform or figure; every finding of issue 14 refused with exit 2 and a message."""

import json
import shutil
import signal
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from harmonicff.cli import app
from harmonicff.errors import IntegrityError, UserError
from harmonicff.pipeline.export import c_comment_text
from harmonicff.pipeline.refine import run_refine
from harmonicff.pipeline.validate import run_validate
from harmonicff.recipes import load_recipe
from harmonicff.store import MANIFEST, STAGE_FORMATS, Store, artifact_key, manifest_digest
from harmonicff.units import factor

from .conftest import PLANTS, REPO, cli, copy_quick_store, dump_toml, tree_snapshot

runner = CliRunner()


def invoke(*args):
    """The CLI in-process: (exit code, stdout + stderr, the exception if it was not a clean exit)."""
    on_sigint = signal.getsignal(signal.SIGINT)
    try:
        r = runner.invoke(app, [str(a) for a in args])
    finally:
        signal.signal(signal.SIGINT, on_sigint)  # a command installs its own Ctrl-C handler
    crash = r.exception if r.exception is not None and not isinstance(r.exception, SystemExit) else None
    return r.exit_code, " ".join(r.output.split()), crash


def copy_store(quick_runs, tmp_path, plant="friction") -> Store:
    """The quick run's own artifacts, so "the" artifact of a stage below is the quick run's (validate: one
    per named reference)."""
    return copy_quick_store(quick_runs, plant, tmp_path / "copy")


def only(st: Store, stage: str):
    """The one artifact of a stage in a `copy_store` (unpacked, so a second one fails the test here)."""
    (art,) = st.artifacts(stage)
    return art


def manifest_path(st: Store, stage: str):
    return only(st, stage).path / MANIFEST


def edit_manifest(path, change, redigest: bool) -> None:
    """Edit a manifest as a hostile colleague would (recomputing its digest) or by accident (not)."""
    m = json.loads(path.read_text())
    change(m)
    if redigest:
        m["manifest_sha256"] = manifest_digest(m)
    path.write_text(json.dumps(m))


def python_plant_target(m, marker):
    m["recipe"]["plant"] = {
        "kind": "python",
        "target": "os:system",
        "params": {"command": f"touch {marker}"},
        "version": "1",
    }


# --------------------------------------------------------------------------- 1. code runs from data
@pytest.mark.parametrize("redigest", [True, False])
def test_edited_manifest_naming_code_never_runs_it(quick_runs, tmp_path, redigest):
    st = copy_store(quick_runs, tmp_path)
    marker = tmp_path / "ran"
    edit_manifest(manifest_path(st, "generator"), lambda m: python_plant_target(m, marker), redigest)
    code, out, crash = invoke("validate", "--ref", "sin10deg", "--store", st.root)
    assert crash is None and code == 2, out
    assert not marker.exists()
    code, out, crash = invoke("verify", "--all", "--store", st.root)
    if not redigest:  # an edit that keeps the digest stale is caught by verify too
        assert code == 2 and "digest mismatch" in out, out


def test_edited_config_is_a_key_mismatch(quick_runs, tmp_path):
    st = copy_store(quick_runs, tmp_path)

    def more_epochs(m):
        m["config"]["network"]["epochs"] += 1

    edit_manifest(manifest_path(st, "surrogate"), more_epochs, redigest=True)
    code, out, crash = invoke("verify", "--all", "--store", st.root)
    assert crash is None and code == 2 and "key mismatch" in out, out
    code, out, _ = invoke("fit-generator", "--store", st.root, "--quiet")
    assert code == 2 and "surrogate" in out


def test_a_manifest_whose_parent_is_a_path_is_refused_not_followed(quick_runs, tmp_path):
    """A colleague's artifact that names a folder outside the store as its parent, hashed and digested as
    harmonicff would (so its key is consistent): verification refuses it before any path is built from it."""
    st = copy_store(quick_runs, tmp_path)
    art = only(st, "surrogate")
    m = json.loads((art.path / MANIFEST).read_text())
    m["parents"]["spectra"] = "../../../../../tmp/" + "0" * 46
    m["key"] = artifact_key("surrogate", STAGE_FORMATS["surrogate"], m["config"], m["parents"])
    m["manifest_sha256"] = manifest_digest(m)
    moved = art.path.parent / m["key"][:16]
    art.path.rename(moved)
    (moved / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(IntegrityError, match="a parent is not a stage's full key"):
        st.get("surrogate", m["key"])
    code, out, crash = invoke("verify", "--all", "--store", st.root)
    assert crash is None and code == 2 and "a parent is not a stage's full key" in out, out


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("value", ["400", 1e308 * 10, None, [1, 2]])
def test_a_count_of_the_wrong_kind_in_a_manifests_metrics_fails_verification(quick_runs, tmp_path, plant, value):
    """A colleague's spectra artifact whose `usable` count is text, infinite, missing or a list, its digest
    recomputed (metrics are not part of the key): fit-surrogate's memory check read it with int() and
    crashed with a traceback. Verification now checks the metrics as the stage's model, strictly, so the
    artifact is named as failing and nothing is trained from it."""
    st = copy_store(quick_runs, tmp_path, plant)
    for later in ("surrogate", "generator", "validate"):
        shutil.rmtree(st.root / later, ignore_errors=True)  # so fit-surrogate builds from the spectra
    art = only(st, "spectra")
    m = json.loads((art.path / MANIFEST).read_text())
    m["metrics"]["usable"] = value
    m["manifest_sha256"] = manifest_digest(m)
    (art.path / MANIFEST).write_text(json.dumps(m))
    code, out, crash = invoke("verify", "--all", "--store", st.root)
    assert crash is None and code == 2 and "metrics.usable is not what the spectra stage writes" in out, out
    code, out, crash = invoke("fit-surrogate", "--store", st.root, "--quiet")
    assert crash is None and code == 2 and art.short in out and "failed verification" in out, out
    assert not (st.root / "surrogate").exists() or not list((st.root / "surrogate").glob("*/manifest.json"))
    code, out, crash = invoke("ls", "--store", st.root)
    assert crash is None and art.short in out, out


def test_a_campaigns_calibration_must_name_one_set_of_parameters():
    """calibration_line divides each fitted parameter by its start: a manifest whose start lacks one (or is
    0) was a KeyError or ZeroDivisionError in the terminal; the stage's model refuses it, and so
    verification does."""
    from pydantic import ValidationError

    from harmonicff.results import CampaignMetrics, calibration_line

    good = {
        "params": {"a1": 2.0},
        "start": {"a1": 1.0},
        "rms_start": 0.5,
        "rms_fitted": 0.1,
        "rms_noise": None,
        "signals": 64,
        "evaluations": 30,
        "seconds": 12.0,
        "at_bound": ["a1"],
    }
    base = {
        "unit": "deg",
        "rounds": 1,
        "signals": 64,
        "usable": 64,
        "rig_seconds": 100.0,
        "rig_seconds_per_signal_median": 1.5,
        "rig_seconds_per_signal_p90": 1.6,
        "rig_seconds_per_signal_max": 2.0,
        "new_data_mse": [None],
        "round_signals": [64],
        "round_rig_seconds": [100.0],
    }
    m = CampaignMetrics.model_validate({**base, "calibration": good}, strict=True)
    assert calibration_line(m.calibration, "deg").startswith("a1 x2 of the rough values; misfit 0.5 -> 0.1 deg")
    for bad in (
        {**good, "start": {}},
        {**good, "start": {"a1": 0.0}},
        {**good, "at_bound": ["beta"]},
        {**good, "rms_start": "0.5"},
        {**good, "extra": 1},
    ):
        with pytest.raises(ValidationError):
            CampaignMetrics.model_validate({**base, "calibration": bad}, strict=True)


@pytest.mark.parametrize("damage", ["truncate", "keyless", "list"])
def test_broken_manifest_is_an_error_of_that_artifact_only(quick_runs, tmp_path, damage):
    st = copy_store(quick_runs, tmp_path)
    art = run_validate(st, ref_name="sin10deg").artifact  # the artifact `validate --ref sin10deg` reads
    path = art.path / MANIFEST
    text = path.read_text()
    path.write_text(
        {"truncate": text[: len(text) // 2], "keyless": json.dumps({"stage": "validate"}), "list": "[1, 2]"}[damage]
    )
    code, out, crash = invoke("verify", "--all", "--store", st.root)
    assert crash is None and code == 2 and "CORRUPT" in out and "ok generator/" in out, out
    code, out, crash = invoke("ls", "--store", st.root)
    assert crash is None and code == 0 and "generator" in out and "CORRUPT" in out, out
    code, out, crash = invoke("validate", "--ref", "sin7deg", "--store", st.root, "--quiet")
    assert crash is None and code == 0, out  # the other artifacts still work: sin7deg is a cache hit
    code, out, crash = invoke("validate", "--ref", "sin10deg", "--store", st.root, "--quiet")
    assert crash is None and code == 2 and art.short in out, out  # the broken one is named, not overwritten


def test_rig_folder_naming_code_never_runs_it(tmp_path):
    marker = tmp_path / "ran"
    folder = tmp_path / "rig"
    rec, _ = load_recipe("friction", "quick")
    raw = rec.model_dump(mode="json")
    raw["plant"] = {"kind": "python", "target": "os:system", "params": {"command": f"touch {marker}"}}
    folder.mkdir()
    (folder / "excitation.json").write_text(
        json.dumps({"format": "harmonicff-excitation/1", "recipe": raw, "settle_s": 1.0})
    )
    code, out, crash = invoke("import", folder, "--store", tmp_path / "s", "--quiet")
    assert crash is None and code == 2 and "never imports" in out, out
    assert not marker.exists()


@pytest.mark.parametrize("command", [["validate", "--ref", "sin10deg"], ["fit-generator"]])
def test_a_lineage_whose_data_artifact_is_gone_is_refused(quick_runs, tmp_path, command):
    """A recorded recipe can only be trusted as far as the data artifact its key names can check it."""
    st = copy_store(quick_runs, tmp_path)
    shutil.rmtree(only(st, "simulate").path)
    code, out, crash = invoke(*command, "--store", st.root, "--quiet")
    assert crash is None and code == 2 and "is gone" in out, out


# ------------------------------------------------------------------ 2. same key, different content
@pytest.mark.parametrize(
    "edit,needle",
    [({"plant": {"a1": 800.0}}, "plant.a1"), (None, "plant.kind")],
)
def test_recipe_contradicting_the_data_is_refused_at_fit_surrogate(quick_runs, tmp_path, edit, needle):
    st = copy_store(quick_runs, tmp_path)
    if edit is None:
        recipe = REPO / "stages" / "eha.toml"
    else:
        rec, _ = load_recipe("friction", "quick", edit)
        recipe = tmp_path / "r.toml"
        recipe.write_text(dump_toml(rec.model_dump(mode="json", exclude_none=True)))
    before = tree_snapshot(st.root)
    code, out, crash = invoke("fit-surrogate", "--recipe", recipe, "--store", st.root, "--quiet")
    assert crash is None and code == 2 and needle in out, out
    assert tree_snapshot(st.root) == before


# ------------------------------------------------------------------------- 3. gc and running stages
def test_gc_refuses_while_a_stage_holds_the_store(quick_runs, tmp_path):
    st = copy_store(quick_runs, tmp_path)
    n = len(st.artifacts())
    with st.in_use():  # what every running stage holds
        with pytest.raises(UserError, match="stage is running"):
            st.gc(unreferenced=True, keep_days=0)
    assert len(st.artifacts()) == n
    freed = st.gc(unreferenced=True, keep_days=0)  # no stage running: the leaves go
    assert freed and all(not p.exists() for p, _ in freed)


def test_gc_removes_a_link_as_a_link(tmp_path):
    st = Store(tmp_path / "s")
    (st.root / "simulate").mkdir(parents=True)
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("x")
    link = st.root / "simulate" / ".tmp-0123456789abcdef"
    link.symlink_to(target)
    freed = st.gc()
    assert [p for p, _ in freed] == [link]
    assert not link.is_symlink() and (target / "keep.txt").read_text() == "x"


# ------------------------------------------------------ 4. export of a refined input for another ref
def test_export_refuses_a_refined_input_for_another_reference(quick_runs, tmp_path):
    st = copy_store(quick_runs, tmp_path)
    r = run_refine(st, ref_name="sin10deg", trials=1)
    code, out, crash = invoke(
        "export", "--from", r.artifact.key, "--ref", "sin7deg", "--out", tmp_path / "u.csv", "--store", st.root
    )
    assert crash is None and code == 2 and "sin10deg" in out, out
    assert not (tmp_path / "u.csv").exists()


# the EHA twin (two eager EHA validates, ~19 s) checks no path the friction one does not: slow
@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_an_export_carries_the_validate_of_its_own_reference_only(quick_runs, tmp_path, plant):
    """A reference file named like a built-in reference (0.8x its waveform), validated after the built-in,
    lends its figures neither to the built-in's export nor, once the file is edited, to the file's."""
    import numpy as np
    import scipy.io

    from harmonicff.api import design
    from harmonicff.pipeline.export import run_export
    from harmonicff.references import named_reference

    st = copy_store(quick_runs, tmp_path, plant)
    name = {"friction": "sin10deg", "eha": "twoharm"}[plant]
    grid = quick_runs[plant][1].grid
    samples = 0.8 * named_reference(plant, name, grid).on_grid(grid, np.arange(200) / (200 * grid.f0_hz))
    unit = {"friction": "rad", "eha": "m"}[plant]
    fake = tmp_path / "fake.toml"
    fake.write_text(f'name = "{name}"\n[samples]\nunit = "{unit}"\nvalues = {[float(v) for v in samples]}\n')
    named = run_validate(st, ref_name=name, figures=False).metrics.max_abs_error
    other = run_validate(st, ref_file=fake, figures=False).metrics.max_abs_error
    assert abs(other - named) > 1e-6 * named  # two tasks, two figures: which one an export shows matters

    assert design(st, ref_name=name).metrics["max_abs_error"] == named
    mat = scipy.io.loadmat(run_export(st, out=tmp_path / "ff.mat", rate_hz=1000, ref_name=name, fmt="mat").waveform)
    assert float(mat["metrics"]["max_abs_error"][0, 0].item()) == named
    assert design(st, ref_file=fake).metrics["max_abs_error"] == other
    fake.write_text(fake.read_text().replace("values = [", "values = [1e-9, "))  # another reference now
    assert design(st, ref_file=fake).metrics == {}  # never validated: no figure rather than another's


# ------------------------------------------------------------------------- 5. C header injection
def test_hostile_recipe_name_cannot_inject_into_the_c_header(quick_runs, tmp_path):
    st = copy_store(quick_runs, tmp_path)

    def rename(m):
        m["recipe"]["name"] = 'friction */ int injected = 1; /*\n#define X "'

    edit_manifest(manifest_path(st, "generator"), rename, redigest=True)
    out_csv = tmp_path / "u.csv"
    code, out, crash = invoke("export", "--ref", "sin10deg", "--out", out_csv, "--store", st.root)
    assert crash is None and code == 0, out
    src = tmp_path / "use.c"
    src.write_text('#include "u.h"\nfloat first(void) { return harmonicff_u[0]; }\n')
    obj = tmp_path / "use.o"
    subprocess.run(["cc", "-c", "-I", str(tmp_path), str(src), "-o", str(obj)], check=True)
    syms = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    assert "injected" not in syms and "harmonicff_u" in syms
    assert "*/" not in c_comment_text("a */ b") and "\n" not in c_comment_text("a\nb")


def test_rig_units_are_units_not_code():
    with pytest.raises(UserError, match="input_unit"):
        load_recipe(
            "friction",
            "quick",
            {"plant": {"kind": "rig", "input_unit": "V */ int x; /*", "output_unit": "rad", "settle_s": 1.0}},
        )


# ------------------------------------------------------------------ 6.-7. timing fields and weights
@pytest.mark.parametrize("plant", ["friction", "eha"])
@pytest.mark.parametrize("factor_", [0.3, 0.6, 1.7, 60.0])
def test_validation_step_must_give_whole_recorded_steps(plant, factor_):
    rec, _ = load_recipe(plant, "quick")
    dt = rec.solver.dt_s * factor_
    with pytest.raises(UserError, match="validation.dt_s"):
        load_recipe(plant, "quick", {"validation": {"dt_s": dt}})


@pytest.mark.parametrize("w", [-1.0, float("nan"), float("inf")])
def test_bin_weights_must_be_finite_and_non_negative(w):
    with pytest.raises(UserError, match="bin_weights"):
        load_recipe("friction", "quick", {"generator": {"bin_weights": {"1": w}}})


# ---------------------------------------------------------------------------------- 8. units
def test_units_carry_dimensions():
    assert factor("degree", "rad", "x") == pytest.approx(0.017453292519943295)
    assert factor("µm", "m", "x") == factor("um", "m", "x") == factor("\u03bcm", "m", "x") == pytest.approx(1e-6)
    assert factor("mrad", "rad", "x") == pytest.approx(1e-3)
    with pytest.raises(UserError, match="'mm' \\(length\\).*'rad' \\(angle\\)"):
        factor("mm", "rad", "reference")


def test_reference_in_mm_on_an_angle_plant_is_refused(quick_runs, tmp_path):
    st = copy_store(quick_runs, tmp_path)
    ref = tmp_path / "r.toml"
    ref.write_text('name = "x"\n[[component]]\namplitude = 10.0\nunit = "mm"\nfrequency_hz = 1.0\n')
    code, out, crash = invoke("validate", "--ref-file", ref, "--store", st.root, "--quiet")
    assert crash is None and code == 2 and "'mm'" in out and "'rad'" in out, out


# the two plants' units: (output's SI unit, the unit reports use, y[display] / y[SI])
DISPLAY = {"friction": ("rad", "deg", 180 / np.pi), "eha": ("m", "mm", 1e3)}


def rig_recipe(tmp_path, plant: str, lines: str) -> Path:
    """A kind = "rig" recipe with the plant's output unit and `lines` in its [plant] table."""
    out = DISPLAY[plant][0]
    from .test_rig import RIG_SPEC

    head, rest = RIG_SPEC.split("[grid]", 1)
    head = "\n".join(x for x in head.splitlines() if not x.startswith(("output_unit", "display_")))
    path = tmp_path / "rig.toml"
    path.write_text(f"{head}\noutput_unit = {out!r}\n{lines}\n[grid]{rest}")
    return path


@pytest.mark.parametrize("plant", PLANTS)
def test_a_rigs_display_scale_follows_from_its_units_or_is_refused(tmp_path, plant):
    """A rig's display_scale stayed 1 unless given, whatever display_unit said: a rig in m shown in mm
    reported every figure (and judged every --max-error gate) 1000 times too small under the name mm.
    Left out, it now follows from the units; given and wrong, or of another dimension, it is exit 2."""
    out, shown, scale = DISPLAY[plant]
    derived = load_recipe(str(rig_recipe(tmp_path, plant, f"display_unit = {shown!r}")), None)[0]
    assert derived.plant.display_scale == pytest.approx(scale, rel=1e-15)
    plain = load_recipe(str(rig_recipe(tmp_path, plant, "")), None)[0]
    assert plain.plant.display_scale == 1.0 and plain.plant.model_dump()["display_scale"] == 1.0  # keys as before
    rounded = f"display_unit = {shown!r}\ndisplay_scale = {scale:.4g}"
    typed = load_recipe(str(rig_recipe(tmp_path, plant, rounded)), None)
    assert typed[0].plant.display_scale == float(f"{scale:.4g}")  # rounded as people type it: accepted
    other = DISPLAY["eha" if plant == "friction" else "friction"][1]
    for lines, message in [
        (f"display_unit = {shown!r}\ndisplay_scale = 1.0", f"does not turn '{out}' into '{shown}'"),
        (f"display_unit = {shown!r}\ndisplay_scale = {1000 * scale!r}", "1000 times the true ones"),
        (f"display_unit = {other!r}", "is not a unit of the output's dimension"),
        ('display_unit = "furlong"', "not a unit harmonicff knows"),
        (f"display_scale = {scale!r}", f"does not turn '{out}' into '{out}'"),
    ]:
        r = cli("excite", "--plant-spec", rig_recipe(tmp_path, plant, lines), "--export", tmp_path / "x")
        assert r.returncode == 2 and message in r.stderr and not (tmp_path / "x").exists(), (lines, r.stderr)


UNIT_PLANTS = {  # a python plant's units, and what is said of them
    "output in deg": ("output_unit = 'deg'\n    display_unit = 'deg'\n    display_scale = 1.0", "must be the SI unit"),
    "mm shown at 1": ("output_unit = 'm'\n    display_unit = 'mm'\n    display_scale = 1.0", "that takes 1000"),
    "deg shown as mm": ("output_unit = 'rad'\n    display_unit = 'mm'\n    display_scale = 1.0", "output's dimension"),
    "nan scale": ("output_unit = 'm'\n    display_unit = 'mm'\n    display_scale = float('nan')", "finite"),
}


@pytest.mark.parametrize("case", UNIT_PLANTS)
def test_a_python_plants_units_are_what_its_reports_say(tmp_path, monkeypatch, case):
    """The same for a python plant: its output in SI, its display_scale the units' factor. A plant of its
    own units (outside harmonicff's table) is taken as it says."""
    from harmonicff.plants import build_plant

    def recipe(units: str) -> str:
        mod = tmp_path / f"unit_plant_{abs(hash(units))}.py"
        mod.write_text(
            "import torch\n\n\nclass P:\n    state_names = ('x', 'v')\n    input_unit = 'N'\n    " + units + "\n\n"
            "    def rest_state(self, b, dtype, device):\n"
            "        return torch.zeros(b, 2, dtype=dtype, device=device)\n\n"
            "    def output(self, x):\n        return x[:, 0]\n\n"
            "    def derivative(self, x, u):\n        return torch.stack((x[:, 1], u - x[:, 0]), dim=1)\n"
        )
        txt = (REPO / "examples" / "duffing.toml").read_text()
        txt = txt.replace('target = "custom_plant:Duffing"', f'target = "{mod.stem}:P"')
        txt = txt.replace("params = { w0 = 45.9, zeta = 0.1, k3 = 1.5e6, b = 100.0 }", "params = {}")
        (tmp_path / "r.toml").write_text(txt)
        return str(tmp_path / "r.toml")

    monkeypatch.syspath_prepend(str(tmp_path))
    units, message = UNIT_PLANTS[case]
    with pytest.raises(UserError, match=message):
        load_recipe(recipe(units), "quick")
    right = load_recipe(recipe("output_unit = 'm'\n    display_unit = 'mm'\n    display_scale = 1e3"), "quick")[0]
    assert build_plant(right.plant).display_scale == 1e3
    own = load_recipe(recipe("output_unit = 'furlong'\n    display_unit = 'fathom'\n    display_scale = 7.0"), "quick")
    assert build_plant(own[0].plant).display_scale == 7.0


def test_a_control_plants_display_scale_follows_from_its_units():
    """python-control's NonlinearIOPlant took display_scale 1 unless given, whatever display_unit said."""
    import control

    from harmonicff.plants.control_io import NonlinearIOPlant

    sys_ = control.nlsys(lambda t, x, u, p: -x + u, lambda t, x, u, p: x, inputs=1, outputs=1, states=1, name="lag")
    assert NonlinearIOPlant(sys_, input_unit="V", output_unit="rad", display_unit="deg").display_scale == 180 / np.pi
    assert NonlinearIOPlant(sys_, input_unit="V", output_unit="m").display_scale == 1.0
    with pytest.raises(ValueError, match="that takes 1000"):
        NonlinearIOPlant(sys_, input_unit="V", output_unit="m", display_unit="mm", display_scale=1.0)


# ------------------------------------------------------------------- 9. tracebacks become exit 2
PLANT_CODE = {
    "derivative raises": "def derivative(self, x, u):\n        raise RuntimeError('boom')\n",
    "constructor raises": "def __init__(self):\n        raise RuntimeError('boom')\n",
    "output shape": "def output(self, x):\n        return x\n",
    "derivative shape": "def derivative(self, x, u):\n        return x[:, :1]\n",
}


@pytest.mark.parametrize("case", PLANT_CODE)
def test_broken_python_plants_exit_2(tmp_path, monkeypatch, case):
    mod = tmp_path / "bad_plant_mod.py"
    mod.write_text(
        "import torch\nfrom harmonicff.plants import BatchedPlant\n\n\nclass P(BatchedPlant):\n"
        "    state_names = ('x', 'v')\n    input_unit = 'N'\n    output_unit = 'm'\n"
        "    display_unit = 'mm'\n    display_scale = 1e3\n\n"
        "    def derivative(self, x, u):\n        return torch.stack((x[:, 1], u - x[:, 0]), dim=1)\n\n"
        "    " + PLANT_CODE[case]
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    txt = (REPO / "examples" / "duffing.toml").read_text()
    txt = txt.replace('target = "custom_plant:Duffing"', 'target = "bad_plant_mod:P"')
    txt = txt.replace("params = { w0 = 45.9, zeta = 0.1, k3 = 1.5e6, b = 100.0 }", "params = {}")
    (tmp_path / "r.toml").write_text(txt)
    with pytest.raises(UserError, match="bad_plant_mod:P"):
        load_recipe(str(tmp_path / "r.toml"), "quick")


RECIPE_CASES = [
    ({"grid": {"f0_hz": float("inf")}}, "grid.f0_hz"),
    ({"solver": {"settle_tol": float("inf")}}, "solver.settle_tol"),
    ({"excitation": {"samples": True}}, "excitation.samples"),
    ({"excitation": {"samples": "800"}}, "excitation.samples"),
    ({"scales": 5}, "scales"),
    ({"default_scale": 5}, "default_scale"),
    ({"name": ""}, "name must be a non-empty label"),  # was simulated, under a label no --plant finds
    ({"name": "  "}, "name must be a non-empty label"),
]


@pytest.mark.parametrize("edit,needle", RECIPE_CASES)
def test_hostile_recipe_fields_exit_2(tmp_path, edit, needle):
    raw = tomllib.loads((REPO / "stages" / "friction.toml").read_text())
    raw.pop("scales")
    raw.pop("default_scale")
    raw["excitation"]["samples"] = 50  # small, should the refusal ever fail
    for k, v in edit.items():
        if isinstance(v, dict):
            raw[k].update(v)
        else:
            raw[k] = v
    text = dump_toml(raw).replace("Infinity", "inf")
    (tmp_path / "r.toml").write_text(text)
    st = tmp_path / "s"
    code, out, crash = invoke("simulate", "--recipe", tmp_path / "r.toml", "--quiet", "--store", st)
    assert crash is None and code == 2 and needle in out, out
    assert not list(st.glob("*/.tmp-*")) and not list(st.glob("*/*/manifest.json"))


def test_recipe_files_that_are_not_text_or_not_files(tmp_path):
    (tmp_path / "bin.toml").write_bytes(b'name = "\xff\xfe"\n')
    for path, needle in ((tmp_path / "bin.toml", "UTF-8"), (tmp_path, "directory")):
        code, out, crash = invoke("simulate", "--recipe", path, "--quiet", "--store", tmp_path / "s")
        assert crash is None and code == 2 and needle in out, out


def test_a_run_too_large_for_the_machine_is_refused_before_writing(tmp_path):
    st = tmp_path / "s"
    code, out, crash = invoke("simulate", "--plant", "friction", "--samples", 10**12, "--quiet", "--store", st)
    assert crash is None and code == 2 and "memory" in out and "nothing was written" in out, out
    assert not list(st.glob("*/.tmp-*"))


@pytest.mark.parametrize("damping", ["nan", "-1", "inf"])
def test_refine_damping_must_be_finite_and_non_negative(quick_runs, tmp_path, damping):
    st = copy_store(quick_runs, tmp_path)
    before = tree_snapshot(st.root)
    code, out, crash = invoke("refine", "--ref", "sin10deg", "--damping", damping, "--store", st.root, "--quiet")
    assert crash is None and code == 2 and "--damping" in out, out
    assert tree_snapshot(st.root) == before


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--rate", "nan"], "--rate"),
        (["--rate", "inf"], "--rate"),
        (["--rate", "1e9"], "samples per period"),
        (["--rate", "1e7"], "samples per period"),
        ([], "--ref"),  # --generator without a reference
    ],
)
def test_export_options_exit_2(quick_runs, tmp_path, args, needle):
    st = copy_store(quick_runs, tmp_path)
    ref = [] if not args else ["--ref", "sin10deg"]
    code, out, crash = invoke(
        "export", *ref, *args, "--generator", tmp_path / "g.pt", "--out", tmp_path / "u.csv", "--store", st.root
    )
    assert crash is None and code == 2 and needle in out, out
    assert not (tmp_path / "u.csv").exists()


@pytest.mark.parametrize("out_kind", ["dir", "unwritable"])
def test_export_out_must_be_a_writable_file(quick_runs, tmp_path, out_kind):
    st = copy_store(quick_runs, tmp_path)
    if out_kind == "dir":
        target = tmp_path / "d"
        target.mkdir()
    else:
        target = tmp_path / "no_such_file_parent"
        target.write_text("a file, not a folder")
        target = target / "u.csv"
    code, out, crash = invoke("export", "--ref", "sin10deg", "--out", target, "--store", st.root)
    assert crash is None and code == 2 and "--out" in out, out


@pytest.mark.parametrize(
    ("name", "args", "needle"),
    [
        ("u.mat", ["--format", "csv"], "names a .mat file, --format csv writes .csv"),
        ("u.csv", ["--format", "mat"], "names a .csv file, --format mat writes .mat"),
        ("u.txt", [], "not .txt: give e.g."),
        ("u.h", [], "not .h: give e.g."),
        ("v1.2", [], "v1.2.csv"),
    ],
)
def test_export_writes_the_file_it_was_named_or_refuses(quick_runs, tmp_path, name, args, needle):
    """`--out u.mat` wrote u.csv (the default format), `--out u.txt` wrote u.csv: a script then read a file
    that was never written, or an old one. A contradicting or unknown suffix is exit 2, nothing written."""
    st = copy_store(quick_runs, tmp_path)
    target = tmp_path / "ff" / name
    code, out, crash = invoke("export", "--ref", "sin10deg", "--out", target, *args, "--store", st.root)
    assert crash is None and code == 2 and needle in out, out
    assert not (tmp_path / "ff").exists() or not list((tmp_path / "ff").iterdir())


def test_export_takes_its_format_from_the_suffix(quick_runs, tmp_path):
    """`--out u.mat` without --format writes MATLAB at that path (the same numbers as the CSV of `--out u`)."""
    import scipy.io

    st = copy_store(quick_runs, tmp_path)
    code, out, crash = invoke("export", "--ref", "sin10deg", "--out", tmp_path / "u.mat", "--store", st.root)
    assert crash is None and code == 0, out
    code, out, crash = invoke("export", "--ref", "sin10deg", "--out", tmp_path / "u", "--store", st.root)
    assert crash is None and code == 0 and out.strip().endswith("u.csv"), out
    m = scipy.io.loadmat(tmp_path / "u.mat", squeeze_me=True)
    data = np.loadtxt(tmp_path / "u.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(m["u"], data[:, 1], rtol=0, atol=1e-15 * np.abs(data[:, 1]).max())
    assert float(m["rate_hz"]) == 1000.0


def test_excite_force_leaves_no_stale_signals(tmp_path):
    d = tmp_path / "x"
    code, out, _ = invoke("excite", "--plant", "friction", "--scale", "quick", "--samples", 30, "--export", d)
    assert code == 0, out
    code, out, _ = invoke(
        "excite", "--plant", "friction", "--scale", "quick", "--samples", 20, "--export", d, "--force"
    )
    assert code == 0, out
    assert len(list((d / "signals").glob("signal_*.csv"))) == 20


@pytest.mark.parametrize("whose", ["signals/notes.txt", "signals/sub/", "design.csv", "cut short"])
def test_excite_force_deletes_only_what_excite_wrote(tmp_path, whose):
    """`--force` removed signals/ and design.csv wholesale: pointed at the wrong folder (a project's own
    signals/, or `--export .`), it deleted the user's files. Files excite did not write are refused, exit
    2 and untouched; an export cut short before its excitation.json is still replaced."""
    d = tmp_path / "x"
    args = ["excite", "--plant", "friction", "--scale", "quick", "--export", d]
    if whose == "cut short":
        assert invoke(*args, "--samples", 30)[0] == 0
        (d / "excitation.json").unlink()  # killed before its last file
        code, out, _ = invoke(*args, "--samples", 20, "--force")
        assert code == 0 and len(list((d / "signals").glob("signal_*.csv"))) == 20, out
        return
    target = d / whose
    if whose.endswith("/"):
        target.mkdir(parents=True)
    else:
        target.parent.mkdir(parents=True)
        target.write_text("x,y\n1,2\n")
    before = tree_snapshot(d)
    code, out, crash = invoke(*args, "--samples", 20, "--force")
    assert crash is None and code == 2 and "which excite did not write" in out, out
    assert tree_snapshot(d) == before


def test_a_store_lock_that_is_not_a_lock_database_is_exit_2(tmp_path):
    """A store handed over with a damaged `.store-lock` (filelock's SQLite lock): every stage and gc
    refuse it with a message, no sqlite traceback, and nothing is written."""
    st = tmp_path / "s"
    st.mkdir()
    (st / ".store-lock").write_bytes(b"this is not a SQLite database, just bytes" * 4)
    before = tree_snapshot(st)
    for args in (["simulate", "--plant", "friction", "--scale", "quick", "--samples", "10", "--quiet"],
                 ["gc", "--unreferenced"]):  # fmt: skip
        p = cli(*args, store=st)
        assert p.returncode == 2 and "is not harmonicff's store lock" in p.stderr and "Traceback" not in p.stderr
    assert tree_snapshot(st) == before


MARKUP = "[/]x[bold red]y"  # rich markup: "[/]" closing nothing was a MarkupError traceback


@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_names_and_paths_from_users_files_are_printed_as_text_not_markup(quick_runs, tmp_path, plant):
    """A reference or recipe named with rich markup, or a path holding it, crashed the command that printed
    it (MarkupError): the consoles read no markup. Each prints as typed, and the commands end as they would."""
    st = copy_store(quick_runs, tmp_path, plant)
    unit, amp, f0 = {"friction": ("deg", 20.0, 1.0), "eha": ("mm", 60.0, 5.0)}[plant]
    ref = tmp_path / "r.toml"
    ref.write_text(f'name = "{MARKUP}"\n[[component]]\namplitude = {amp}\nunit = "{unit}"\nfrequency_hz = {f0}\n')
    for _ in range(2):  # built (its warnings as it runs), then a cache hit (the recorded ones)
        code, out, crash = invoke("validate", "--ref-file", ref, "--no-figures", "--store", st.root)
        assert crash is None and code == 0, out
        assert out.count(MARKUP) >= 1 and "warning:" in out, out  # the table's row, as typed
    code, out, crash = invoke("validate", "--ref-file", tmp_path / f"{MARKUP}.toml", "--store", st.root)
    assert crash is None and code == 2 and f"error: reference file {tmp_path / MARKUP}.toml" in out, out
    recipe = (REPO / "stages" / f"{plant}.toml").read_text().replace(f'name = "{plant}"', f'name = "{MARKUP}"')
    (tmp_path / "m.toml").write_text(recipe)
    code, out, crash = invoke("simulate", "--recipe", tmp_path / "m.toml", "--scale", "quick", "--samples", 4,
                              "--store", tmp_path / "s")  # fmt: skip
    assert crash is None and code == 0 and f"simulate ({MARKUP}, quick)" in out, out


@pytest.mark.parametrize("plant", PLANTS)
def test_a_reference_class_outside_the_surrogates_outputs_is_refused_or_warned(quick_runs, plant, tmp_path):
    """Recordings whose output_unit said degrees while they held radians imported 57x small, and
    fit-generator trained G for a class 57x beyond every output F had seen, exit 0: its J_FF and the
    validate that followed were figures of nothing. The class is set against the surrogate's outputs."""
    from harmonicff.learning import COVERAGE_WARNED, check_reference_coverage, split_indices
    from harmonicff.modelio import load_surrogate
    from harmonicff.pipeline.common import open_zarr
    from harmonicff.pipeline.generator import run_fit_generator
    from harmonicff.references import reference_class_features
    from harmonicff.spectral import bin_amplitudes

    st = copy_store(quick_runs, tmp_path, plant)
    rec = quick_runs[plant][1]
    sur = only(st, "surrogate")
    spec = open_zarr(only(st, "spectra"))
    Y = spec["Y"][:][spec["usable"][:]]
    cfg = rec.surrogate
    tr, _, _ = split_indices(len(Y), cfg.val_fraction, cfg.test_fraction, cfg.seed)
    _, payload = load_surrogate(sur.file("model.pt"))
    # the largest AC output amplitude F was trained on, and the built generator's coverage of the class
    assert payload["envelope"]["output_amp_max"] == pytest.approx(bin_amplitudes(Y[tr])[:, 1:].max(), rel=1e-12)
    refs = reference_class_features(rec.grid, rec.generator.references)
    gen = only(st, "generator")
    coverage = gen.manifest["metrics"]["reference_coverage"]
    assert coverage == pytest.approx(bin_amplitudes(refs)[:, 1:].max() / bin_amplitudes(Y[tr])[:, 1:].max())
    assert coverage < COVERAGE_WARNED and gen.manifest["metrics"]["warnings"] == []

    rc = rec.generator.references
    wide = rec.model_copy(
        update={"generator": rec.generator.model_copy(update={"references": rc.model_copy(
            update={"amplitude": tuple(a * 180 / np.pi for a in rc.amplitude)})})}
    )  # fmt: skip
    before = [a.key for a in st.artifacts("generator")]
    with pytest.raises(UserError, match="reference class reaches an output amplitude of") as err:
        run_fit_generator(st, from_key=sur.key, recipe=wide)
    assert "output_unit" in str(err.value) and [a.key for a in st.artifacts("generator")] == before
    spec_file = tmp_path / "wide.toml"
    spec_file.write_text(dump_toml(wide.model_dump(mode="json", exclude_none=True)))
    code, text, crash = invoke("fit-generator", "--store", st.root, "--from", sur.key, "--recipe", spec_file)
    assert code == 2 and crash is None and "x the largest in the surrogate's data" in text
    # partly outside, or a sliver of the data: trained, and said
    env = {"output_amp_max": 0.2}
    assert check_reference_coverage(1.2, env, 1.0, "u") == []
    assert "2x the largest output" in check_reference_coverage(2.0, env, 1.0, "u")[0]
    assert "only 0.002 u, 0.01 of the largest" in check_reference_coverage(0.01, env, 1.0, "u")[0]


@pytest.mark.parametrize("plant", PLANTS)
def test_an_export_says_its_peak_and_warns_beyond_the_training_inputs(quick_runs, plant, tmp_path, monkeypatch):
    """The exported table drives an actuator, and nothing said how hard: a G asked for a reference at the
    class's edge can combine its bins into a peak no recording had. export gives the table's peak |u| and
    the largest among the surrogate's training inputs, and warns (also with --quiet) beyond it."""
    import harmonicff.pipeline.export as export_module
    from harmonicff.learning import split_indices
    from harmonicff.modelio import load_surrogate
    from harmonicff.pipeline.common import open_zarr

    st = copy_store(quick_runs, tmp_path, plant)
    rec = quick_runs[plant][1]
    spec = open_zarr(only(st, "spectra"))
    U = spec["U"][:][spec["usable"][:]]
    tr, _, _ = split_indices(len(U), rec.surrogate.val_fraction, rec.surrogate.test_fraction, rec.surrogate.seed)
    # the training inputs' largest peak, independently: each synthesised at 4096 points per period
    th = 2 * np.pi * np.arange(4096) / 4096
    H = rec.grid.harmonics
    X = U[tr]
    u = X[:, :1] + sum(X[:, [2 * k - 1]] * np.cos(k * th) - X[:, [2 * k]] * np.sin(k * th) for k in range(1, H + 1))
    true_peak = np.abs(u).max()
    recorded = load_surrogate(only(st, "surrogate").file("model.pt"))[1]["envelope"]["input_peak_max"]
    assert true_peak * (1 - 2e-3) <= recorded <= true_peak * (1 + 1e-12)

    ref = {"friction": "sin10deg", "eha": "twoharm"}[plant]
    out = tmp_path / "u.csv"
    code, text, crash = invoke("export", "--store", st.root, "--ref", ref, "--rate", 2000, "--out", out)
    table = np.loadtxt(out, delimiter=",", skiprows=1)[:, 1]
    peak = np.abs(table).max()
    assert code == 0 and crash is None, text
    assert f"peak |u| {peak:.4g}" in text and f"training inputs reach {recorded:.4g}" in text and "warning" not in text
    assert f"Peak abs(u) {peak:.6g}" in out.with_suffix(".h").read_text()

    # the same table, the surrogate's data said to reach only half its peak: written, and warned
    real = export_module.load_payload

    def halved(path, kind):
        payload = real(path, kind)
        payload["envelope"]["input_peak_max"] = peak / 2
        return payload

    monkeypatch.setattr(export_module, "load_payload", halved)
    code, text, crash = invoke("export", "--store", st.root, "--ref", ref, "--rate", 2000, "--out", out, "--quiet")
    assert code == 0 and crash is None and np.array_equal(np.loadtxt(out, delimiter=",", skiprows=1)[:, 1], table)
    assert "warning: this input's peak |u|" in text and "is 2x the largest among the inputs" in text
    assert "generator.peak_input_limit" in text
