"""The console script: stages chain on the quick scale; bad input exits 2, names the field, writes nothing."""

import json

import pytest

from .conftest import cli, dump_toml, tree_snapshot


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


def test_schema_command_prints_json_schema():
    p = cli("schema", "eha", check=0)
    sch = json.loads(p.stdout)
    assert sch["properties"]["beta"]["default"] == 7e8 and "Pa" in sch["properties"]["beta"]["description"]
    assert cli("schema", "nope").returncode == 2
