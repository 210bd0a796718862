"""The console script: stages chain on the quick scale; bad input exits 2, names the field, writes nothing."""

import json
import math
import os

import pytest

from .conftest import PLANTS, cli, dump_toml, tree_snapshot
from .test_refine_export import NAMED_REFS


# the EHA twin (eager EHA, ~17 s) covers no CLI path the friction one does not: slow
@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_simulate_then_spectra_quick(store, plant):
    p = cli("simulate", "--plant", plant, "--scale", "quick", "--samples", "60", "--quiet", store=store, check=0)
    key = p.stdout.strip().splitlines()[-1]
    assert len(key) == 64
    assert "built" in p.stderr
    p2 = cli("simulate", "--plant", plant, "--scale", "quick", "--samples", "60", "--quiet", store=store, check=0)
    assert "cache hit" in p2.stderr and p2.stdout.strip().splitlines()[-1] == key
    s = cli("spectra", "--plant", plant, "--quiet", store=store, check=0)
    skey = s.stdout.strip().splitlines()[-1]
    man = json.loads(cli("show", skey[:10], store=store, check=0).stdout)
    assert man["parents"]["simulate"] == key and man["stage"] == "spectra"
    assert f"from simulate {key[:16]} ({plant}, quick)" in s.stderr  # which one the newest was, said
    assert man["metrics"]["samples"] == 60
    assert "ok simulate/" in cli("verify", "--all", store=store, check=0).stdout


BAD = [
    # (extra args, recipe edits as TOML appended to a copy, text the message must contain)
    (["--plant", "nope"], None, "valid plants are eha, friction"),
    (["--samples", "0"], None, "excitation.samples"),
    ([], "[plant]\nkind = 'friction'\na1 = -1.0\n", "plant.friction.a1"),
    ([], "[plant]\nkind = 'eha'\nbeta = 0\n", "plant.eha.beta"),
    ([], "[plant]\nkind = 'eha'\nP_s = 1e6\nP_r = 2e6\n", "P_s"),
    ([], "[excitation]\nac_amplitude = [0.3, 0.1]\n", "ac_amplitude is inverted"),
    ([], "[excitation]\nmax_components = 9\n", "excitation.max_components"),
    ([], "[solver]\ndt_s = 0.01\n", "too large for RK4"),
    ([], "[solver]\npresettle_factor = 3\n", "presettle_factor (3) must divide the 1000 steps per period"),
    ([], "[solver]\npresettle_factor = 10\n", "coarse step 0.01 s, too large"),
    ([], "[plant]\nkind = 'bogus'\n", "plant"),
    ([], "[[[not toml", "malformed TOML"),
    (["--scale", "huge"], None, "unknown scale 'huge'"),
]


@pytest.mark.parametrize("args,toml_edit,needle", BAD)
def test_bad_input_exit_2_store_untouched(tmp_path, store, args, toml_edit, needle):
    from harmonicff.recipes import stages_dir

    cmd = ["simulate", "--quiet"]
    if toml_edit is not None:
        base = (stages_dir() / "friction.toml").read_text()
        rec = tmp_path / "r.toml"
        if toml_edit.startswith("[[["):
            rec.write_text(toml_edit)
        else:
            # replace whole sections that the edit names
            import tomllib

            raw = tomllib.loads(base)
            try:
                edit = tomllib.loads(toml_edit)
            except tomllib.TOMLDecodeError:
                edit = {}
            for sect, vals in edit.items():
                if sect == "plant":
                    raw["plant"] = vals
                else:
                    raw[sect].update(vals)
            rec.write_text(dump_toml(raw))
        cmd += ["--recipe", rec]
    else:
        cmd += ["--plant", "friction"] if "--plant" not in args else []
    before = tree_snapshot(store)
    p = cli(*cmd, *args, store=store)
    assert p.returncode == 2, p.stderr
    assert needle in " ".join(p.stderr.split()), p.stderr
    assert tree_snapshot(store) == before


def test_from_key_of_wrong_stage_or_missing(store):
    p = cli("simulate", "--plant", "friction", "--scale", "quick", "--samples", "20", "--quiet", store=store, check=0)
    key = p.stdout.strip().splitlines()[-1]
    s = cli("spectra", "--from", "deadbeef", "--quiet", store=store)
    assert s.returncode == 2 and "no artifact with key 'deadbeef'" in s.stderr
    sk = cli("spectra", "--from", key[:8], "--quiet", store=store, check=0).stdout.strip().splitlines()[-1]
    s2 = cli("spectra", "--from", sk[:8], "--quiet", store=store)
    assert s2.returncode == 2 and "is a 'spectra' artifact" in " ".join(s2.stderr.split())


@pytest.mark.parametrize("plant", ["friction", "eha"])
def test_from_and_plant_must_name_the_same_plant(quick_runs, plant, tmp_path):
    """`validate --plant eha --from <a friction generator>` validated the friction generator as if --plant
    had not been given (and fit-generator trained on it): exit 2 naming both, nothing written."""
    import shutil

    from harmonicff.store import Store

    shutil.copytree(quick_runs[plant][0].root, tmp_path / "s", symlinks=True)
    st = Store(tmp_path / "s")
    other = {"friction": "eha", "eha": "friction"}[plant]
    before = tree_snapshot(st.root)
    gen, sur = st.latest("generator", plant=plant), st.latest("surrogate", plant=plant)
    ref = {"friction": "sin7deg", "eha": "twoharm"}[plant]
    for args in (["validate", "--ref", ref, "--from", gen.key[:10]], ["fit-generator", "--from", sur.key[:10]]):
        p = cli(*args, "--plant", other, store=st.root)
        assert p.returncode == 2 and f"of plant '{plant}', but --plant says '{other}'" in p.stderr, p.stderr
    assert tree_snapshot(st.root) == before
    same = cli("validate", "--ref", ref, "--from", gen.key[:10], "--plant", plant, "--quiet", store=st.root)
    assert same.returncode == 0, same.stderr


@pytest.mark.parametrize("command", [["excite", "--export", "x"], ["acquire"], ["import", "x"], ["simulate"]])
def test_an_unknown_plant_names_the_option_that_takes_a_file(command, tmp_path):
    """excite, import and acquire said "or give --recipe FILE", an option they do not have."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    (tmp_path / "x").mkdir()
    store = [] if command[0] == "excite" else ["--store", str(tmp_path / "s")]
    p = CliRunner().invoke(app, [*command, "--plant", "nope", *store])
    assert p.exit_code == 2 and "valid plants are eha, friction" in p.output, p.output
    assert "--plant-spec" in p.output and "--recipe" in p.output


def test_schema_command_prints_json_schema():
    p = cli("schema", "eha", check=0)
    sch = json.loads(p.stdout)
    assert sch["properties"]["beta"]["default"] == 7e8 and "Pa" in sch["properties"]["beta"]["description"]
    assert cli("schema", "nope").returncode == 2


def test_version_and_help_keep_bracketed_text_and_the_store_env_var():
    from harmonicff import __version__

    assert cli("--version", check=0).stdout.strip() == f"harmonicff {__version__}"
    # rich markup used to swallow "[samples]" (and "[dB]") out of the rendered help
    help_import = " ".join(cli("import", "--help", check=0, env={"COLUMNS": "80"}).stdout.split())
    assert "filled [samples]; default 1 % of a period" in help_import
    assert "env var: HARMONICFF_STORE" in help_import
    assert "white noise on y [dB]" in " ".join(cli("acquire", "--help", check=0).stdout.split())
    assert all(
        len(line) <= 80 for line in cli("validate", "--help", check=0, env={"COLUMNS": "80"}).stdout.splitlines()
    )


def test_the_store_comes_from_harmonicff_store(quick_runs):
    st, _, _ = quick_runs["friction"]
    p = cli("ls", "--stage", "generator", env={"HARMONICFF_STORE": str(st.root)}, check=0)
    assert st.latest("generator").short in p.stdout


def test_validate_max_error_is_a_ci_gate(quick_runs):
    st, _, _ = quick_runs["friction"]
    ok = cli("validate", "--ref", "sin10deg", "--json", "--max-error", "90", store=st.root, check=0)
    e = json.loads(ok.stdout)["max_abs_error"]
    assert 0 < e < 90
    bad = cli("validate", "--ref", "sin10deg", "--max-error", f"{e / 2}", store=st.root)
    assert bad.returncode == 1 and "gate failed" in bad.stderr and f"{e:.4g} deg" in bad.stderr
    for value in ("-1", "nan", "inf"):  # inf: a gate that cannot fail; nan: one that compares false
        p = cli("validate", "--ref", "sin10deg", "--max-error", value, store=st.root)
        assert p.returncode == 2 and "give a finite number >= 0" in p.stderr, p.stderr


# each plant's report unit, another unit of its dimension, and how many of those make one report unit
OTHER_UNIT = {"friction": ("deg", "rad", math.pi / 180), "eha": ("mm", "um", 1e3)}


@pytest.mark.parametrize("plant", PLANTS)
def test_a_max_error_gate_typed_with_its_unit_is_judged_in_it(quick_runs, plant):
    """--max-error said "in the reference's unit" but compared the number with max |e| in the unit
    validate reports: 50 meant for a reference in um was a 50 mm gate, which never fails. A gate may now
    carry its unit (converted, or exit 2 for one of another dimension); a bare number is the report's
    unit, as the help says; a passed gate is said too, so a CI log shows what was checked."""
    st = quick_runs[plant][0]
    shown, other, per = OTHER_UNIT[plant]
    ref = NAMED_REFS[plant]
    e = json.loads(cli("validate", "--ref", ref, "--json", store=st.root, check=0).stdout)["max_abs_error"]

    def gate(value):
        return cli("validate", "--ref", ref, "--max-error", value, store=st.root)

    ok = gate(f"{2 * e * per!r}{other}")
    assert ok.returncode == 0 and "gate passed" in ok.stderr
    assert f"{2 * e:.6g} {shown} ({2 * e * per:g} {other})" in ok.stderr
    bad = gate(f"{0.5 * e * per!r} {other}")
    assert bad.returncode == 1 and "gate failed" in bad.stderr and f"{0.5 * e:.6g} {shown}" in bad.stderr
    assert gate(f"{2 * e!r}").returncode == 0 and gate(f"{0.5 * e!r}").returncode == 1  # bare: the report's unit
    wrong = OTHER_UNIT["eha" if plant == "friction" else "friction"][0]
    p = gate(f"1{wrong}")
    assert p.returncode == 2 and "cannot be converted" in p.stderr, p.stderr
    for value in ("1furlong", "mm", "1e400mm", "-1mm"):
        p = gate(value)
        assert p.returncode == 2 and ("unknown unit" in p.stderr or "finite number" in p.stderr), (value, p.stderr)


def test_quick_scale_figures_are_called_a_smoke_test(quick_runs):
    from harmonicff.terminal import scale_note

    st, _, _ = quick_runs["friction"]
    p = cli("validate", "--ref", "sin10deg", store=st.root, check=0)
    assert "the quick scale is a smoke test" in p.stderr
    # --json stays machine-readable: the note is for people
    assert "smoke" not in cli("validate", "--ref", "sin10deg", "--json", store=st.root, check=0).stderr
    assert scale_note({"laptop", "rig", ""}) is None and "quick" in scale_note({"quick", "laptop"})


def test_progress_in_a_log_is_plain_lines_with_a_heartbeat():
    import io
    import time

    from rich.console import Console

    from harmonicff.terminal import RichProgress

    buf = io.StringIO()
    p = RichProgress(console=Console(file=buf, width=80), every_s=0.05)
    p.start(10, "simulate")
    p.advance(3, loss=0.5)
    time.sleep(0.4)  # no advance: only the heartbeat speaks
    p.stop()
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("simulate: 0/10 traj (0 %)") and lines[0].endswith("started")
    beats = [x for x in lines[1:-1] if x.startswith("simulate: 3/10 traj (30 %)") and "loss=0.5" in x and "ETA" in x]
    assert len(beats) >= 3, lines
    assert lines[-1].startswith("simulate: 3/10 traj (30 %)") and lines[-1].endswith("done")
    assert "\x1b[" not in buf.getvalue()


def test_tables_in_a_log_are_records_nothing_cut(quick_runs):
    st, _, _ = quick_runs["friction"]
    p = cli("validate", "--ref", "sin10deg", store=st.root, check=0, env={"COLUMNS": "80"})
    assert "…" not in p.stderr and "\x1b[" not in p.stderr
    lines = p.stderr.splitlines()
    i = lines.index("sin10deg")
    assert lines[i + 1].startswith("  max |e|: ") and lines[i + 1].endswith(" deg")
    assert any(x.startswith("  class time MSE: ") for x in lines[i:])
    ls = cli("ls", store=st.root, check=0, env={"COLUMNS": "80"}).stdout
    assert "…" not in ls and "{" not in ls and f"  key: {st.latest('generator').short}" in ls
    assert all(len(x) <= 80 for x in ls.splitlines())


def test_run_refuses_a_reference_name_before_it_simulates(tmp_path):
    """`run --ref` a name the plant kind lacks: exit 2 at once, nothing simulated or trained (it ran
    every stage, minutes at the laptop scale, and failed at validate)."""
    p = cli(
        "run", "--plant", "friction", "--scale", "quick", "--ref", "sin10deg", "--ref", "sin7dg", store=tmp_path / "s"
    )
    assert p.returncode == 2 and "unknown reference 'sin7dg'" in p.stderr and "sin7deg, sin10deg" in p.stderr
    assert not (tmp_path / "s").exists()


def test_run_of_a_python_plant_with_ref_names_the_command_that_takes_a_file(tmp_path):
    """`run --recipe duffing.toml --ref x` said "use --ref-file FILE", an option run does not have."""
    from .conftest import REPO

    env = {"PYTHONPATH": str(REPO / "examples")}
    p = cli("run", "--recipe", REPO / "examples" / "duffing.toml", "--scale", "quick", "--ref", "x",
            store=tmp_path / "s", env=env)  # fmt: skip
    assert p.returncode == 2 and "run without --ref, then `harmonicff validate" in p.stderr, p.stderr
    assert not (tmp_path / "s").exists()


def test_json_of_ls_verify_gc_and_run(quick_runs):
    st, _, _ = quick_runs["friction"]
    arts = json.loads(cli("ls", "--json", store=st.root, check=0).stdout)
    assert {a["key"] for a in arts} == {a.key for a in st.artifacts()}
    assert {a["stage"] for a in arts} >= {"simulate", "spectra", "surrogate", "generator", "validate"}
    ver = json.loads(cli("verify", "--json", store=st.root, check=0).stdout)
    assert len(ver) == len(arts) and all(v["ok"] and v["files"] > 0 for v in ver)
    assert json.loads(cli("gc", "--json", "--dry-run", store=st.root, check=0).stdout) == {"dry_run": True, "items": []}
    run = json.loads(cli("run", "--plant", "friction", "--scale", "quick", "--json", store=st.root, check=0).stdout)
    val = {a.manifest["metrics"]["reference"]: a.manifest["metrics"]["max_abs_error"] for a in st.artifacts("validate")}
    assert {r["reference"]: r["max_abs_error"] for r in run} == {r["reference"]: val[r["reference"]] for r in run}


@pytest.mark.parametrize("kind", ["a file", "a link to a file", "empty", "missing"])
def test_a_store_path_that_holds_no_store_is_said_so(tmp_path, kind):
    """ls, verify and gc on a mistyped --store: a file is exit 2 naming it; an empty or missing folder is
    said so by ls, and verify, the CI gate, exits 2 rather than pass having checked nothing."""
    path = tmp_path / "store"
    if kind in ("a file", "a link to a file"):
        (tmp_path / "notes.txt").write_text("not a store")
        path.symlink_to(tmp_path / "notes.txt") if kind == "a link to a file" else path.write_text("x")
    elif kind == "empty":
        path.mkdir()
    ls, ver, gc = (cli(c, store=path) for c in ("ls", "verify", "gc"))
    if kind in ("a file", "a link to a file"):
        for p in (ls, ver, gc):
            assert p.returncode == 2 and f"store {path} is not a folder" in p.stderr, p.stderr
        return
    assert ls.returncode == 0 and ls.stdout.strip() == "" and f"no artifacts in store {path}" in ls.stderr
    assert ("no such folder" in ls.stderr) == (kind == "missing")
    where = "is empty" if kind == "empty" else "does not exist"
    assert ver.returncode == 2 and f"store {path} {where}: nothing was verified" in ver.stderr, ver.stderr
    assert gc.returncode == 0 and "removed 0 item(s)" in gc.stderr
    assert path.exists() == (kind == "empty")  # none of them made a store where there was none


QUICK_FRICTION = ["--plant", "friction", "--scale", "quick", "--samples", "4"]


@pytest.mark.parametrize("blank", ["", "  "])
@pytest.mark.parametrize(
    ("command", "option"),
    [(["ls"], "--store"), (["simulate", *QUICK_FRICTION], "--store"), (["excite", *QUICK_FRICTION], "--export")]
    + [(["acquire", *QUICK_FRICTION, "--store", "s"], "--folder")],
)
def test_an_empty_folder_option_is_refused_not_read_as_this_folder(tmp_path, monkeypatch, command, option, blank):
    """`--store "$STORE"` with STORE unset was `--store ""`, the current folder: simulate wrote its stage
    folders into the working directory, excite and acquire their signals. Exit 2 naming the option."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    monkeypatch.chdir(tmp_path)
    p = CliRunner().invoke(app, [*command, option, blank])
    assert p.exit_code == 2 and option in p.output and "is empty" in p.output, p.output
    assert list(tmp_path.iterdir()) == []


def test_quiet_commands_print_their_result_and_nothing_else(quick_runs, tmp_path):
    """--quiet on the commands that make no stage artifact too: a CI script passes it to every command."""
    st, _, _ = quick_runs["friction"]
    u = tmp_path / "u.csv"
    p = cli("export", "--ref", "sin10deg", "--out", u, "--quiet", store=st.root, check=0)
    assert (p.stdout.strip(), p.stderr) == (str(u), "") and u.is_file()
    loud = cli("export", "--ref", "sin10deg", "--out", tmp_path / "v.csv", store=st.root, check=0)
    assert loud.stderr.startswith("export: ") and loud.stdout.strip() == str(tmp_path / "v.csv")
    gen = st.latest("generator").key
    val = next(a for a in st.artifacts("validate") if a.manifest["config"]["reference"] == "sin10deg"
               and a.manifest["parents"] == {"generator": gen})  # fmt: skip
    assert f"validated on the plant: max |e| {val.manifest['metrics']['max_abs_error']:.4g} deg" in loud.stderr
    ref = tmp_path / "never.toml"
    ref.write_text('name = "never"\n[[component]]\namplitude = 6.0\nunit = "deg"\nfrequency_hz = 1.0\n')
    never = cli("export", "--ref-file", ref, "--out", tmp_path / "w.csv", store=st.root, check=0)
    assert "warning: this input was never validated on the plant" in never.stderr, never.stderr
    assert (tmp_path / "v.csv").read_bytes() == u.read_bytes()
    ex = tmp_path / "rig_run"
    p = cli("excite", "--plant", "friction", "--scale", "quick", "--export", ex, "--quiet", check=0)
    assert (p.stdout.strip(), p.stderr) == (str(ex), "") and (ex / "excitation.json").is_file()
    p = cli("gc", "--dry-run", "--quiet", store=st.root, check=0)
    assert (p.stdout, p.stderr) == ("", "")


def test_threads_come_from_the_cores_that_are_free(monkeypatch):
    """With one of two cores busy, torch gets one thread (a second would wait on the busy core)."""
    from harmonicff import resources

    samples = iter([(1000, 4000), (1050, 4100)])  # idle share over the window: 50 of 100 jiffies
    monkeypatch.setattr(resources, "_cpu_times", lambda: next(samples))
    monkeypatch.setattr(resources.os, "cpu_count", lambda: 2)
    assert resources.free_cores(sample_s=0.0) == 1
    samples = iter([(1000, 4000), (1099, 4100)])
    assert resources.free_cores(sample_s=0.0) == 2
    samples = iter([(1000, 4000), (1000, 4100)])  # every core taken: still one thread
    assert resources.free_cores(sample_s=0.0) == 1
    monkeypatch.setattr(resources, "_cpu_times", lambda: None)  # nothing to measure: every core
    assert resources.free_cores(sample_s=0.0) == 2


def test_a_heavy_command_sets_its_threads_unless_the_user_did(monkeypatch):
    import sys

    from harmonicff import cli as cli_mod

    monkeypatch.setattr(cli_mod, "free_cores", lambda: 1)
    monkeypatch.setattr(cli_mod, "app", lambda: None)
    for argv, preset, want in (
        (["harmonicff", "simulate"], None, "1"),
        (["harmonicff", "ls"], None, None),
        (["harmonicff", "simulate"], "3", "3"),
    ):
        monkeypatch.setattr(sys, "argv", argv)
        if preset is None:
            monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        else:
            monkeypatch.setenv("OMP_NUM_THREADS", preset)
        cli_mod.main()
        assert os.environ.get("OMP_NUM_THREADS") == want


def test_a_missing_recipe_file_and_an_empty_store_say_what_to_do(tmp_path):
    p = cli("simulate", "--recipe", tmp_path / "nope.toml", store=tmp_path / "st")
    assert p.returncode == 2 and "nope.toml does not exist" in p.stderr and "unknown plant" not in p.stderr
    p = cli("validate", "--ref", "sin10deg", store=tmp_path / "st")
    assert p.returncode == 2 and "harmonicff fit-generator" in p.stderr and "harmonicff run" in p.stderr


def test_an_option_group_is_spread_into_options_and_gathered_back():
    """A command's dataclass parameter stands for its fields on the command line: typer sees the fields
    in their place (keyword-only, their own defaults), and the body gets the group rebuilt from them."""
    import inspect
    from dataclasses import dataclass

    from typer.testing import CliRunner

    from harmonicff.cli_app import app, command, spread_groups
    from harmonicff.cli_options import Design, PlantOpt, RefOpt

    def body(first: int = 1, design: Design = Design(), last: PlantOpt = None):
        return design

    signature, groups = spread_groups(body)
    assert list(signature.parameters) == ["first", "ref", "ref_file", "from_", "plant", "last"]
    assert {p.kind for p in signature.parameters.values()} == {inspect.Parameter.KEYWORD_ONLY}
    assert groups == {"design": (Design, ["ref", "ref_file", "from_", "plant"])}
    assert signature.parameters["ref"].annotation == RefOpt

    @dataclass(frozen=True)
    class Pair:
        ref: RefOpt = None
        plant: PlantOpt = "friction"

    seen = []

    @command("group-probe")
    def probe(pair: Pair = Pair()):
        seen.append(pair)

    try:
        assert CliRunner().invoke(app, ["group-probe", "--ref", "twoharm"]).exit_code == 0
        assert seen == [Pair(ref="twoharm", plant="friction")]
        assert Design(ref="a", from_="3fa2").selection() == {
            "ref_name": "a", "ref_file": None, "from_key": "3fa2", "plant": None
        }  # fmt: skip
    finally:
        app.registered_commands[:] = [c for c in app.registered_commands if c.name != "group-probe"]
