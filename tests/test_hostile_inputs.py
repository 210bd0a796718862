"""Property-based hostile inputs (hypothesis) for every parser a user's file or option reaches.

Each property generates hostile values and shapes and asserts: exit 2 (or a clean success where the
value happens to be valid), a message naming the field or file, no traceback, and the store unchanged.
The default profile keeps CI short; `HYPOTHESIS_PROFILE=long pytest tests/test_hostile_inputs.py` runs
300 examples per property.
"""

import json
import os
import shutil
import signal
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from harmonicff.cli import app
from harmonicff.errors import UserError
from harmonicff.pipeline.campaign import campaign_plan
from harmonicff.recipes import load_recipe
from harmonicff.references import reference_from_file
from harmonicff.schemas import Campaign

from .conftest import REPO, dump_toml, lineage, tree_snapshot

settings.register_profile(
    "ci", max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile("long", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

runner = CliRunner()

HOSTILE = st.one_of(
    st.sampled_from([float("inf"), float("-inf"), float("nan"), -1, 0, -1e308, 1e308, 2**63, True, False]),
    st.text(max_size=12),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
    st.floats(),
    st.integers(),
)


def invoke(*args):
    on_sigint = signal.getsignal(signal.SIGINT)
    try:
        r = runner.invoke(app, [str(a) for a in args])
    finally:
        signal.signal(signal.SIGINT, on_sigint)  # a command installs its own Ctrl-C handler
    crash = r.exception if r.exception is not None and not isinstance(r.exception, SystemExit) else None
    return r.exit_code, " ".join(r.output.split()), crash


def toml_value(v) -> str:
    if isinstance(v, float) and not np.isfinite(v):
        return "nan" if np.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 2**63:
        return json.dumps(str(v))
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(v)


# ------------------------------------------------------------------------------------ recipe TOML
FRICTION = tomllib.loads((REPO / "stages" / "friction.toml").read_text())
FIELDS = [
    (s, k)
    for s, sect in FRICTION.items()
    if isinstance(sect, dict) and s != "scales"
    for k in sect
    if not isinstance(sect[k], dict)
]


@given(field=st.sampled_from(FIELDS), value=HOSTILE)
def test_recipe_fields(field, value):
    sect, key = field
    with tempfile.TemporaryDirectory() as d:
        raw = json.loads(json.dumps(FRICTION))
        raw.pop("scales")
        raw.pop("default_scale")
        raw["excitation"]["samples"] = 20
        body = dump_toml({k: v for k, v in raw.items() if k != sect})
        sect_raw = dict(raw[sect])
        sect_raw.pop(key)
        text = body + f"\n[{sect}]\n{key} = {toml_value(value)}\n" + dump_toml(sect_raw, sect + ".").split("\n", 1)[-1]
        path = Path(d) / "r.toml"
        path.write_text(text)
        try:
            load_recipe(str(path))
            return  # a valid value: nothing to refuse
        except UserError:
            pass
        store = Path(d) / "s"
        code, out, crash = invoke("simulate", "--recipe", path, "--quiet", "--store", store)
        assert crash is None and code == 2, out
        assert "r.toml" in out
        assert not store.exists() or not list(store.rglob("manifest.json"))


RIG_PLANT_FIELDS = ["input_unit", "output_unit", "display_unit", "display_scale", "settle_s", "label"]


@given(field=st.sampled_from(RIG_PLANT_FIELDS), value=HOSTILE, drop=st.booleans())
def test_rig_plant_fields(field, value, drop):
    """A kind = "rig" recipe's [plant] fields (the units and display scale its reports follow): a hostile
    value, or the field left out, loads or is exit 2 naming the file; never another exception."""
    from .test_rig import RIG_SPEC

    head, rest = RIG_SPEC.split("[grid]", 1)
    lines = [x for x in head.splitlines() if not x.startswith(field + " ")]
    text = "\n".join(lines) + ("" if drop else f"\n{field} = {toml_value(value)}") + "\n[grid]" + rest
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "r.toml"
        path.write_text(text)
        code, out, crash = invoke("excite", "--plant-spec", path, "--export", Path(d) / "x", "--samples", "3")
        assert crash is None and code in (0, 2), out
        if code == 2:
            assert "r.toml" in out or "--" in out, out


CAMPAIGN_KEYS = st.one_of(st.sampled_from(sorted(Campaign.model_fields)), st.text(max_size=8))


@given(table=st.one_of(HOSTILE, st.dictionaries(CAMPAIGN_KEYS, HOSTILE, max_size=3)))
def test_recipe_campaign_tables(table):
    """A recipe's [campaign] table (acquire --budget's defaults): refused with exit 2 naming the file
    before anything is played, or a plan the schema accepts."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "r.toml"
        # a top-level key: before the file's first table
        path.write_text(f"campaign = {toml_value(table)}\n" + (REPO / "stages" / "friction.toml").read_text())
        try:
            tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError:
            return  # keys toml cannot spell: the TOML reader's own tests cover malformed files
        try:
            rec, _ = load_recipe(str(path), "quick")
        except UserError as exc:
            assert "r.toml" in str(exc) and "campaign" in str(exc)
        else:
            assert isinstance(campaign_plan(600.0, recipe=rec), Campaign)
            return
        store = Path(d) / "s"
        code, out, crash = invoke(
            "acquire", "--plant-spec", path, "--scale", "quick", "--budget", "1h", "--store", store
        )
        assert crash is None and code == 2, out
        assert "r.toml" in out
        assert not store.exists() or not list(store.rglob("manifest.json"))


# ---------------------------------------------------------------------------------- reference TOML
REF_SHAPES = st.one_of(
    st.fixed_dictionaries({"name": HOSTILE}),
    st.fixed_dictionaries({"component": HOSTILE}),
    st.fixed_dictionaries(
        {
            "component": st.lists(
                st.dictionaries(
                    st.sampled_from(["amplitude", "unit", "frequency_hz", "phase_rad", "x"]), HOSTILE, max_size=5
                ),
                max_size=3,
            )
        }
    ),
    st.fixed_dictionaries({"samples": HOSTILE}),
    st.fixed_dictionaries({"samples": st.fixed_dictionaries({"unit": HOSTILE, "values": HOSTILE})}),
    st.fixed_dictionaries(
        {"samples": st.fixed_dictionaries({"unit": st.just("deg"), "values": st.lists(HOSTILE, max_size=30)})}
    ),
)


def toml_doc(d: dict) -> str:
    lines = []
    for k, v in d.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                lines.append(f"[[{k}]]")
                lines += [f"{json.dumps(a)} = {toml_value(b)}" for a, b in x.items()]
        else:
            lines.insert(0, f"{json.dumps(k)} = {toml_value(v)}")
    return "\n".join(lines) + "\n"


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(doc=REF_SHAPES)
def test_reference_files(quick_runs, doc):
    st_, rec, _ = quick_runs["friction"]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "ref.toml"
        path.write_text(toml_doc(doc))
        try:
            reference_from_file(path, rec.grid, "rad")
            return
        except UserError:
            pass
        before = tree_snapshot(st_.root)
        code, out, crash = invoke("validate", "--ref-file", path, "--store", st_.root, "--quiet")
        assert crash is None and code == 2 and "ref.toml" in out, out
        assert tree_snapshot(st_.root) == before


# ----------------------------------------------------------------- recording folder and excitation.json
def rig_folder(d: Path) -> Path:
    """A small, valid recording folder of the friction quick recipe (3 signals, 2 periods at 200 Hz)."""
    f = d / "rig"
    (f / "recordings").mkdir(parents=True)
    t = np.arange(400) / 200.0
    for i in range(3):
        u = 0.2 * np.sin(2 * np.pi * t + i)
        y = 0.05 * np.sin(2 * np.pi * t + i - 0.3)
        np.savetxt(
            f / "recordings" / f"signal_{i:06d}.csv",
            np.column_stack([t, u, y]),
            delimiter=",",
            header="t_s,u,y",
            comments="",
        )
    (f / "recording.json").write_text(json.dumps({"sample_rate_hz": 200.0, "input_unit": "V", "output_unit": "rad"}))
    return f


CELL = st.sampled_from(["abc", "inf", "-inf", "1e999", "", "nan", "0x10", "1,2", "\u00ff", " "])
META_KEY = st.sampled_from(["sample_rate_hz", "input_unit", "output_unit", "u_range", "y_range", "bogus"])


@st.composite
def damaged_folder(draw):
    kinds = ["cell", "meta", "meta_shape", "header", "name", "bytes", "link", "zarr", "design"]
    kind = draw(st.sampled_from(kinds))
    return kind, draw(CELL), draw(META_KEY), draw(HOSTILE), draw(st.integers(0, 2))


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(case=damaged_folder())
def test_recording_folders(case):
    kind, cell, meta_key, value, row = case
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        f = rig_folder(d)
        rec_file = f / "recordings" / "signal_000001.csv"
        if kind == "cell":
            lines = rec_file.read_text().splitlines()
            parts = lines[row + 1].split(",")
            parts[1] = cell
            lines[row + 1] = ",".join(parts)
            rec_file.write_text("\n".join(lines) + "\n")
        elif kind == "meta":
            m = json.loads((f / "recording.json").read_text())
            m[meta_key] = value
            (f / "recording.json").write_text(json.dumps(m))
        elif kind == "meta_shape":
            (f / "recording.json").write_bytes([b"[1, 2]", b"\xff\xfe{", b"{", b"null"][row % 4])
        elif kind == "header":
            rec_file.write_text("t_s,u,y\n")
        elif kind == "name":
            shutil.copy(rec_file, f / "recordings" / ["signal_1.csv", "signal_000001.csv.bak", "signal_1.csv"][row])
        elif kind == "bytes":
            rec_file.write_bytes(b"t_s,u,y\n\xff\xfe,1,2\n")
        elif kind == "link":
            rec_file.unlink()
            rec_file.symlink_to(["/dev/zero", str(f / "recordings"), str(rec_file)][row])
        elif kind == "design":  # a design.csv that is not the table excite writes
            cols = ["signal", "combination", "active_1", "amplitude_1", "phase_rad_1"][: 2 + 3 * (row % 2)]
            rows = [
                ["0", "1", "1", "0.2", "0"],
                ["1", cell, "1", "0.2", "1"],
                ["0" if row == 2 else "2", "1", "1", "0", "2"],
            ]
            lines = [",".join(cols)] + [",".join(r[: len(cols)]) for r in rows]
            (f / "design.csv").write_text("\n".join(lines) + "\n")
        else:
            shutil.rmtree(f / "recordings")
            import zarr

            g = zarr.open_group(str(f / "recordings.zarr"), mode="w")
            shape = [(0, 400), (3, 0), (3, 400)][row]
            data = np.zeros(shape)
            if row == 2:
                data[1, 7] = np.inf
            g.create_array("u", data=data)
            g.create_array("y", data=np.zeros(shape))
        store = d / "s"
        spec = REPO / "stages" / "friction.toml"
        code, out, crash = invoke("import", f, "--plant-spec", spec, "--scale", "quick", "--store", store, "--quiet")
        assert crash is None and code in (0, 2), out
        if code == 2:
            assert str(f) in out or "recording" in out or "--" in out, out
            assert not store.exists() or not list(store.rglob("manifest.json"))


@pytest.mark.parametrize("target", ["/dev/zero", "a folder", "itself", "a file outside"])
def test_a_design_table_that_is_no_file_of_the_folder_is_refused(target, tmp_path):
    """design.csv is read (hashed for the key) before any recording is imported: a link to a device, a
    folder, a loop or a file outside the folder is refused with exit 2 naming it, and nothing is stored."""
    f = rig_folder(tmp_path)
    design = f / "design.csv"
    outside = tmp_path / "elsewhere.csv"
    outside.write_text("signal,combination\n0,1\n")
    to = {
        "/dev/zero": "/dev/zero",
        "a folder": str(f / "recordings"),
        "itself": str(design),
        "a file outside": str(outside),
    }
    design.symlink_to(to[target])
    store = tmp_path / "s"
    spec = REPO / "stages" / "friction.toml"
    code, out, crash = invoke("import", f, "--plant-spec", spec, "--scale", "quick", "--store", store, "--quiet")
    assert crash is None and code == 2 and "design.csv" in out, out
    assert not store.exists() or not list(store.rglob("manifest.json"))


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(key=st.sampled_from(["format", "recipe", "settle_s"]), value=HOSTILE)
def test_excitation_json(key, value):
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        f = rig_folder(d)
        rec, _ = load_recipe("friction", "quick")
        meta = {"format": "harmonicff-excitation/1", "recipe": rec.model_dump(mode="json"), "settle_s": 1.0}
        meta[key] = value
        (f / "excitation.json").write_text(json.dumps(meta))
        store = d / "s"
        code, out, crash = invoke("import", f, "--store", store, "--quiet")
        assert crash is None and code in (0, 2), out
        if code == 2:
            assert "excitation.json" in out, out
            assert not store.exists() or not list(store.rglob("manifest.json"))


# ---------------------------------------------------------------------------------- CLI numeric options
BAD_NUMBERS = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "-1", "1e400", "abc", ""]),
    st.floats(max_value=-1e-9).map(repr),
)


def assert_option_refused(store: Path, option: str, value: str) -> None:
    """`harmonicff <command> <its other arguments> <option> <value>` on `store`: exit 2 naming the option (or
    the field it sets), no crash, and the store unchanged."""
    cmd, opt = option.split()
    with tempfile.TemporaryDirectory() as d:
        extra = {
            "export": ["--ref", "sin10deg", "--out", Path(d) / "u.csv"],
            "validate": ["--ref", "sin10deg", "--quiet"],
            "refine": ["--ref", "sin10deg", "--quiet"],
            "gc": ["--unreferenced", "--dry-run"],
            "import": [rig_folder(Path(d)), "--plant-spec", REPO / "stages" / "friction.toml", "--quiet"],
            "simulate": ["--plant", "friction", "--quiet"],
            "acquire": ["--plant", "friction", "--scale", "quick", "--rig", "command", "--rig-command", "false"],
        }[cmd]
        before = tree_snapshot(store)
        code, out, crash = invoke(cmd, *extra, opt, value, "--store", store)
        assert crash is None and code == 2, out
        names = {"--samples": ("--samples", "excitation.samples", "signals"), "--periods": ("--periods", "periods")}
        assert any(n in out for n in names.get(opt, (opt,))) or "Invalid value" in out, out
        assert tree_snapshot(store) == before


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    option=st.sampled_from(
        [
            "export --rate",
            "refine --damping",
            "refine --trials",
            "gc --keep-days",
            "import --max-gap",
            "import --periods",
            "simulate --samples",
            "validate --max-error",
        ]
    ),
    value=BAD_NUMBERS,
)
def test_numeric_options(quick_runs, option, value):
    assert_option_refused(quick_runs["friction"][0].root, option, value)


@given(text=st.one_of(st.text(max_size=30), st.builds(lambda x, u: f"{x!r}{u}", st.floats(), st.text(max_size=8))))
def test_a_max_error_gate_is_a_finite_number_and_a_known_unit_or_refused(text):
    """Whatever is typed after --max-error: a gate of a finite number >= 0 in a unit of the table (or in
    the report's), or typer's BadParameter (exit 2 naming the option); never another exception."""
    import math

    import typer

    from harmonicff.cli_options import _gate_value
    from harmonicff.units import UNITS

    try:
        gate = _gate_value(text)
    except typer.BadParameter:
        return
    assert math.isfinite(gate.value) and gate.value >= 0 and (gate.unit is None or gate.unit in UNITS)


HUGE_NUMBERS = st.one_of(
    st.sampled_from(["1e19", "1e30", "1e300", str(10**20)]),
    st.floats(min_value=1e15, max_value=1e300).map(repr),
    st.integers(min_value=10**15, max_value=10**40).map(str),
)


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    option=st.sampled_from(
        ["export --rate", "refine --trials", "gc --keep-days", "import --periods", "simulate --samples"]
        + ["acquire --timeout"]
    ),
    value=HUGE_NUMBERS,
)
def test_huge_numeric_options_are_refused_not_crashed(quick_runs, option, value):
    """A finite number too large for what it counts (1e30 days, a timeout the OS cannot wait for): exit 2
    naming the option, never an OverflowError, and the store unchanged."""
    assert_option_refused(quick_runs["friction"][0].root, option, value)


@pytest.mark.slow
@pytest.mark.parametrize("n", [1_000_000])
def test_a_long_sampled_reference_is_inside_its_class(quick_runs, tmp_path, n):
    """One period of a 10 deg sine in 1e6 samples: the grid part alone, not content at other harmonics."""
    from harmonicff.pipeline.validate import envelope_check

    _, rec, _ = quick_runs["friction"]
    vals = 10.0 * np.sin(2 * np.pi * np.arange(n) / n)
    path = tmp_path / "r.toml"
    path.write_text('name = "long"\n[samples]\nunit = "deg"\nvalues = [' + ",".join(f"{v:.17g}" for v in vals) + "]\n")
    ref = reference_from_file(path, rec.grid, "rad")
    assert ref.features[2] == pytest.approx(-np.deg2rad(10.0), rel=1e-9)
    assert envelope_check(rec, ref) == []


def test_a_zarr_recording_of_strings_is_refused(tmp_path):
    import zarr

    f = rig_folder(tmp_path)
    shutil.rmtree(f / "recordings")
    g = zarr.open_group(str(f / "recordings.zarr"), mode="w")
    g.create_array("u", data=np.array([["1.0", "2.0"], ["3.0", "x"]]))
    g.create_array("y", data=np.zeros((2, 2)))
    spec = REPO / "stages" / "friction.toml"
    code, out, crash = invoke("import", f, "--plant-spec", spec, "--scale", "quick", "--store", tmp_path / "s")
    assert crash is None and code == 2 and "recordings.zarr/u" in out and "numeric" in out, out
    assert not (tmp_path / "s").exists() or not list((tmp_path / "s").rglob("manifest.json"))


@pytest.mark.parametrize("plant", ["friction", "eha"])
def test_a_network_or_data_set_that_cannot_fit_in_memory_is_refused_before_training(quick_runs, tmp_path, plant):
    """A recipe with surrogate hidden = [1e8] was killed by the OS for memory (exit 137, the machine
    stalled); 1e9 generator references died with a MemoryError traceback. Each is a UserError naming the
    network before a weight is allocated, the store unchanged; the count of weights is a real network's."""
    from harmonicff.api import fit_surrogate
    from harmonicff.nets import Surrogate
    from harmonicff.pipeline.generator import run_fit_generator
    from harmonicff.pipeline.surrogate import run_fit_surrogate
    from harmonicff.resources import mlp_weights
    from harmonicff.store import Store

    st0, rec, _ = quick_runs[plant]
    shutil.copytree(st0.root, tmp_path / "s", symlinks=True)
    st = Store(tmp_path / "s")
    before = tree_snapshot(st.root)
    nf = rec.grid.n_features
    huge_f = rec.model_copy(update={"surrogate": rec.surrogate.model_copy(update={"hidden": [10**8]})})
    refs = rec.generator.references.model_copy(update={"samples": 10**9})
    huge_g = rec.model_copy(update={"generator": rec.generator.model_copy(update={"references": refs})})
    spectra, surrogate = st.latest("spectra", plant=plant).key, st.latest("surrogate", plant=plant).key
    with pytest.raises(UserError, match=rf"training the surrogate \(1 x {mlp_weights([nf, 10**8, nf]):,} weights"):
        run_fit_surrogate(st, from_key=spectra, recipe=huge_f)
    with pytest.raises(UserError, match=r"training the generator .* on 1,100,000,000 rows"):
        run_fit_generator(st, from_key=surrogate, recipe=huge_g)
    with pytest.raises(UserError, match="training the surrogate"):
        fit_surrogate(np.zeros((20, nf)), np.zeros((20, nf)), huge_f)
    after = tree_snapshot(st.root)
    locks = {k for k in after if "/.lock-" in k}  # each stage's lock, taken before it knows whether to build
    assert {k: v for k, v in after.items() if k not in locks} == {k: v for k, v in before.items() if k not in locks}
    # the estimate counts the weights of the residual MLP harmonicff builds
    net = Surrogate(nf, rec.surrogate.hidden, rec.surrogate.activation)
    assert sum(p.numel() for p in net.net.parameters()) == mlp_weights([nf, *rec.surrogate.hidden, nf])


@pytest.mark.parametrize(("gap", "ok"), [(20, True), (21, False), (10**8, False)])
def test_import_fills_gaps_of_at_most_a_tenth_of_a_period(tmp_path, gap, ok):
    """--max-gap 1e8 let a cubic spline bridge gaps longer than a period (200 samples at 200 Hz): the
    "filled" samples were invented. At most a tenth of a period (20 here); more is exit 2 naming it."""
    f = rig_folder(tmp_path)
    spec = REPO / "stages" / "friction.toml"
    store = tmp_path / "s"
    code, out, crash = invoke("import", f, "--plant-spec", spec, "--scale", "quick", "--max-gap", gap, "--store", store)
    assert crash is None and code == (0 if ok else 2), out
    if not ok:
        assert "--max-gap" in out and "more than a tenth of a period (20 of 200 samples" in out, out
        assert not store.exists() or not list(store.rglob("manifest.json"))


# ------------------------------------------------------------------------------------ a store's manifests
def _keep_only(stage_folder: Path, name: str) -> None:
    """Remove every artifact folder of a stage but `name` (a copied store other tests of this worker added
    to), so the next command reads the artifact a test made hostile and no other of its stage."""
    for other in stage_folder.iterdir():
        if other.is_dir() and other.name != name:
            shutil.rmtree(other)


MANIFEST_FIELDS = ["key", "stage", "config", "parents", "manifest_sha256", "files", "metrics", "recipe", "plant"]


@pytest.mark.parametrize("rehash", [False, True])
@given(field=st.sampled_from(MANIFEST_FIELDS), value=HOSTILE)
def test_store_manifests(quick_runs, rehash, field, value):
    """A surrogate manifest of someone else's store with one field hostile, its digest (and, where its
    config and parents are still tables, its key and folder) recomputed to match or not: verify, ls and
    fit-generator read it as data: no traceback; an artifact that fails verification is named (exit 2)
    and never read; one a hostile parent list names a path is refused, not followed."""
    from harmonicff.store import MANIFEST, STAGE_FORMATS, artifact_key, manifest_digest

    src, _, results = quick_runs["friction"]
    made = lineage(src, results[0].artifact)["surrogate"]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "store"
        shutil.copytree(src.root, root, symlinks=True)
        _keep_only(root / "surrogate", made.path.name)  # the one fit-generator reads, whatever else this worker made
        art = root / "surrogate" / made.path.name
        m = json.loads((art / MANIFEST).read_text())
        m[field] = value
        folder = art
        if rehash:
            if field not in ("key", "stage") and isinstance(m["config"], dict) and isinstance(m["parents"], dict):
                m["key"] = artifact_key("surrogate", STAGE_FORMATS["surrogate"], m["config"], m["parents"])
                folder = art.parent / m["key"][:16]
                art.rename(folder)
            m["manifest_sha256"] = manifest_digest(m)
        (folder / MANIFEST).write_text(json.dumps(m))
        code, out, crash = invoke("verify", "--all", "--store", root)
        assert crash is None and code in (0, 2), out
        if field == "parents" and not (isinstance(value, dict) and not value):
            assert code == 2, out  # no hostile value here is a table of stages' full keys
        code_ls, out_ls, crash = invoke("ls", "--store", root)
        assert crash is None and code_ls in (0, 2), out_ls
        code_fg, out_fg, crash = invoke("fit-generator", "--store", root, "--quiet")
        assert crash is None and code_fg in (0, 2), out_fg
        if code == 2:
            assert code_fg == 2 and folder.name in out_fg, out_fg  # never trained from, and named


# a figure of each stage's metrics that a later reader computes from or formats (`stage`, path in metrics)
METRIC_FIGURES = [
    ("spectra", "usable"),
    ("spectra", "offgrid_energy_y_max"),
    ("surrogate", "unit"),
    ("surrogate", "test_mse"),
    ("generator", "warnings"),
    ("generator", "reference_coverage"),
    ("validate", "max_abs_error"),
    ("validate", "warnings"),
    ("validate", "data"),
    ("validate", "data.signals"),
    ("validate", "polish"),
]
NEXT_STAGE = {
    "spectra": ["fit-surrogate"],
    "surrogate": ["fit-generator"],
    "generator": ["validate", "--ref", "sin10deg"],
    "validate": ["validate", "--ref", "sin10deg"],  # the reference quick_runs validated: a cache hit
}


@given(where=st.sampled_from(METRIC_FIGURES), value=HOSTILE)
def test_store_manifest_metrics(quick_runs, where, value):
    """One figure of a colleague's manifest's metrics hostile and its digest recomputed (metrics are not in
    the key, so key and folder still hold): verify, ls, the next stage (building from it, or validate's
    cache hit reading it back) and export read it as data: no traceback; an artifact that fails
    verification is named (exit 2) and never built from."""
    from harmonicff.store import MANIFEST, manifest_digest

    stage, path = where
    src, _, results = quick_runs["friction"]
    # the quick run's own artifact of the stage (for validate, sin10deg's): the store other tests of this
    # worker have added to may hold more of that stage, and the next command must read this one
    validated = next(r.artifact for r in results if r.metrics.reference == "sin10deg")
    made = lineage(src, validated)[stage]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "store"
        shutil.copytree(src.root, root, symlinks=True)
        _keep_only(root / stage, made.path.name)
        if stage != "validate":  # so the next stage builds from the hostile artifact
            order = list(NEXT_STAGE)
            for later in order[order.index(stage) + 1 :]:
                shutil.rmtree(root / later, ignore_errors=True)
        art = root / stage / made.path.name
        m = json.loads((art / MANIFEST).read_text())
        *outer, name = path.split(".")
        table = m["metrics"]
        for k in outer:
            table = table[k]
        table[name] = value
        m["manifest_sha256"] = manifest_digest(m)
        (art / MANIFEST).write_text(json.dumps(m))
        code, out, crash = invoke("verify", "--all", "--store", root)
        assert crash is None and code in (0, 2), out
        code_ls, out_ls, crash = invoke("ls", "--store", root)
        assert crash is None and code_ls in (0, 2), out_ls
        code_next, out_next, crash = invoke(*NEXT_STAGE[stage], "--store", root, "--quiet")
        assert crash is None and code_next in (0, 2), out_next
        if code == 2:
            assert code_next == 2 and art.name in out_next, out_next  # never built from, and named
        code_ex, out_ex, crash = invoke("export", "--out", Path(tmp) / "ff.csv", "--store", root)
        assert crash is None and code_ex in (0, 2), out_ex
