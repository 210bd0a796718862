"""Content-hashed artifacts: same inputs -> same key and a cache hit; any change -> a new key."""

import json

import numpy as np
import pytest
import zarr

from harmonicff.errors import IntegrityError, UserError
from harmonicff.pipeline.simulate import run_simulate, simulate_config
from harmonicff.pipeline.spectra import run_spectra
from harmonicff.recipes import load_recipe
from harmonicff.store import STAGE_FORMATS, Store, artifact_key


def small(plant):
    ov = {"excitation": {"samples": 24}, "solver": {"chunk_size": 16}}
    if plant == "eha":
        ov["solver"].update(max_settle_periods=3)
    return load_recipe(plant, "quick", ov)[0]


def test_key_is_canonical():
    a = artifact_key("simulate", 1, {"b": 1, "a": [1, 2]}, {})
    b = artifact_key("simulate", 1, {"a": [1, 2], "b": 1}, {})
    assert a == b and len(a) == 64
    assert artifact_key("simulate", 2, {"b": 1, "a": [1, 2]}, {}) != a


# the EHA twin simulates twice (~13 s) for the same store logic: slow; its artifact contents stay below
@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_same_recipe_same_key_and_cache_hit(tmp_path, plant):
    st = Store(tmp_path)
    rec = small(plant)
    r1 = run_simulate(rec, st)
    r2 = run_simulate(rec, st)
    assert not r1.cached and r2.cached and r1.artifact.key == r2.artifact.key
    assert st.verify(r1.artifact) == []
    # design identical across runs: a fresh store gives the same bytes
    st2 = Store(tmp_path / "other")
    r3 = run_simulate(rec, st2)
    assert r3.artifact.key == r1.artifact.key
    assert r3.artifact.manifest["files"] == r1.artifact.manifest["files"]
    # one changed parameter -> a new key
    if plant == "friction":
        changed = rec.model_copy(update={"plant": rec.plant.model_copy(update={"alpha1": 0.05})})
    else:
        changed = rec.model_copy(update={"plant": rec.plant.model_copy(update={"P_s": 11e6})})
    # (the key is computed before anything runs: compare keys, no third simulation needed)
    assert artifact_key("simulate", STAGE_FORMATS["simulate"], simulate_config(changed), {}) != r1.artifact.key
    s1 = run_spectra(st, from_key=r1.artifact.key)
    s2 = run_spectra(st, from_key=r1.artifact.key)
    assert s2.cached and s1.artifact.key == s2.artifact.key
    assert s1.artifact.manifest["parents"] == {"simulate": r1.artifact.key}


# the EHA twin (~6 s eager EHA) checks the same artifact layout: slow
@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_simulate_artifact_contents(tmp_path, plant):
    st = Store(tmp_path)
    rec = small(plant)
    art = run_simulate(rec, st).artifact
    g = zarr.open_group(str(art.file("data.zarr")), mode="r")
    n = rec.excitation.samples
    assert g["u"].shape == (n, rec.solver.record_samples_per_period) == g["y"].shape
    assert g["y"].metadata.dimension_names == ("sample", "time")
    assert g["active"].metadata.dimension_names == ("sample", "bin")
    assert g.attrs["plant"]["kind"] == plant
    assert g.attrs["grid"]["f0_hz"] == rec.grid.f0_hz
    conv, div = g["converged"][:], g["diverged"][:]
    m = art.manifest["metrics"]
    assert m["converged"] == conv.sum() and m["flagged"] == (~conv | div).sum()
    man = json.loads(art.file("manifest.json").read_text())
    assert man["key"] == art.key and man["config"]["excitation"]["samples"] == n
    # the spectra of u are the design's multisines exactly
    sp = run_spectra(st, from_key=art.key).artifact
    s = zarr.open_group(str(sp.file("data.zarr")), mode="r")
    from harmonicff.excitation import design

    feats = design(rec.grid, rec.excitation).features(rec.grid.harmonics)
    assert np.max(np.abs(s["U"][:] - feats)) < 1e-10
    assert s["usable"][:].sum() == (conv & ~div).sum()


def test_get_takes_a_full_key_and_says_what_to_do_with_a_prefix(tmp_path):
    """Store.get of a prefix (what `harmonicff ls` prints) is refused as a prefix, not read as a corrupt
    folder (the folder is named by the prefix and holds the full key); a full key of nothing is None."""
    st = Store(tmp_path)
    art = run_simulate(small("friction"), st).artifact
    assert st.get("simulate", art.key).path == art.path
    for prefix in (art.key[:16], art.key[:63], art.key.upper(), "../" + art.key[3:]):
        with pytest.raises(UserError, match="not a full artifact key.*resolve"):
            st.get("simulate", prefix)
    assert st.resolve(art.key[:16]).key == art.key
    assert st.get("simulate", "0" * 64) is None


def test_latest_parent_of_same_plant(tmp_path):
    st = Store(tmp_path)
    f = run_simulate(small("friction"), st).artifact
    # four signals in one chunk: the EHA's eager steps are slow, and how many signals makes no odds here
    e = run_simulate(
        small("eha").model_copy(update={"excitation": small("eha").excitation.model_copy(update={"samples": 4})}), st
    ).artifact
    assert st.latest("simulate", "friction").key == f.key
    assert st.latest("simulate").key == e.key
    assert run_spectra(st, plant="friction").artifact.manifest["parents"]["simulate"] == f.key


# the EHA twin (two eager EHA simulates) checks no path the friction one does not: slow
@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_a_stage_without_from_reads_what_the_last_command_made_or_found(tmp_path, plant):
    """simulate A, simulate B, simulate A again (a cache hit): spectra without --from reads A, the
    artifact the last command showed, not B, made in between. The marker of a cache hit is data: an
    edited or linked one is an integrity error naming it, and gc removes it with its artifact."""
    st = Store(tmp_path)
    rec = small(plant)
    if plant == "eha":  # the EHA's eager steps are slow: four signals make no odds here
        rec = rec.model_copy(update={"excitation": rec.excitation.model_copy(update={"samples": 4})})
    a = run_simulate(rec, st).artifact
    other = rec.model_copy(update={"excitation": rec.excitation.model_copy(update={"seed": rec.excitation.seed + 1})})
    b = run_simulate(other, st).artifact
    assert st.latest("simulate", plant).key == b.key
    again = run_simulate(rec, st)
    assert again.cached and again.artifact.key == a.key
    assert st.latest("simulate", plant).key == a.key
    assert run_spectra(st, plant=plant).artifact.manifest["parents"]["simulate"] == a.key
    assert st.made_or_found(a) > st.made_or_found(b) == b.manifest["created"] > a.manifest["created"]

    marker = tmp_path / "simulate" / f".found-{a.short}"
    for hostile in (b"yesterday", b"2026-12-22T13:00:00", b"\xff" * 8, b"9" * 65):
        marker.write_bytes(hostile)
        with pytest.raises(IntegrityError, match=f"{marker.name}.*remove it"):
            st.latest("simulate", plant)
    marker.unlink()
    marker.symlink_to("/dev/zero")
    with pytest.raises(IntegrityError, match=marker.name):
        st.latest("simulate", plant)
    marker.unlink()
    assert st.latest("simulate", plant).key == b.key  # without its marker, A counts as made before B

    run_simulate(rec, st)  # found again: marked again
    st.gc(unreferenced=True, keep_days=0)
    assert not list((tmp_path / "simulate").glob(".found-*")) and not st.artifacts()


@pytest.mark.parametrize("plant", ["friction", "eha"])
def test_presettled_simulate_stores_its_counts_and_keeps_other_keys(tmp_path, plant):
    """Presettling is in the simulate key only when on: the builtin recipes with it off keep their keys
    (their solver config carries no presettle fields). When on, simulate stores the coarse periods and
    the rejected runs per signal, the ones `settle_with` gives for the same inputs, and their summary."""
    from harmonicff.integrate import DTYPES
    from harmonicff.periodic_input import MultisineInput
    from harmonicff.plants import build_plant
    from harmonicff.settling import SettleRule, settle

    rec = small(plant)
    assert "presettle_factor" not in simulate_config(rec)["solver"]
    on = rec.model_copy(update={"solver": rec.solver.model_copy(update={"presettle_factor": 5})})
    assert simulate_config(on)["solver"]["presettle_factor"] == 5
    if plant == "eha":  # the EHA's eager steps are slow: check its key only; the friction plant runs
        paper, _ = load_recipe("eha", "paper")
        assert simulate_config(paper)["solver"]["presettle_factor"] == 10
        return
    art = run_simulate(on, Store(tmp_path)).artifact
    g = zarr.open_group(str(art.file("data.zarr")), mode="r")
    from harmonicff.excitation import design

    feats = design(on.grid, on.excitation).features(on.grid.harmonics)
    res = settle(
        build_plant(on.plant),
        MultisineInput(feats, on.grid.harmonics, on.steps_per_period, DTYPES[on.solver.dtype], "cpu"),
        SettleRule.from_solver(on.solver, on.steps_per_period),
    )
    assert np.array_equal(g["presettle_periods"][:], res.presettle_periods)
    assert np.array_equal(g["presettle_rejected"][:], res.presettle_rejected)
    assert np.array_equal(g["y"][:], res.y)
    m = art.manifest["metrics"]
    assert m["presettle_periods_median"] == float(np.median(res.presettle_periods)) >= 2
    assert m["presettle_rejected"] == int(res.presettle_rejected.sum())
    assert "presettle_periods" not in zarr.open_group(
        str(run_simulate(rec, Store(tmp_path / "off")).artifact.file("data.zarr")), mode="r"
    )


IMPORT_METRICS = {"signals": 8, "usable": 7, "periods": 4, "sample_rate_hz": 1000.0, "samples_per_period": 64,
                  "resampled": False, "drifting": 1, "rejected_missing": 0, "rejected_clipped": 0,
                  "rejected_short": 0, "snr_db_y_median": 31.5, "units": {"u": "V", "y": "rad"}}  # fmt: skip
SPECTRA_METRICS = {"samples": 800, "usable": 796, "excluded": 4, "offgrid_energy_y_median": 1e-6,
                   "offgrid_energy_y_p99": 1e-4, "offgrid_energy_y_max": None}  # fmt: skip


@pytest.mark.parametrize(
    ("stage", "metrics", "problem"),
    [
        ("spectra", SPECTRA_METRICS, None),
        ("spectra", SPECTRA_METRICS | {"usable": "796"}, "metrics.usable is not what the spectra stage writes"),
        ("spectra", SPECTRA_METRICS | {"usable": 796.0}, "metrics.usable is not what the spectra stage writes"),
        ("spectra", SPECTRA_METRICS | {"offgrid_energy_y_max": [1]}, "metrics.offgrid_energy_y_max is not"),
        ("spectra", SPECTRA_METRICS | {"later_detail": "kept"}, None),  # a figure a stage added: detail, kept
        ("spectra", [1, 2], "metrics is not a table"),
        ([1, 2], {"usable": "x"}, None),  # no stage's model to check: manifest_problems names the stage
        ({"a": 1}, {}, None),
        ("no-such-stage", {"usable": "x"}, None),
        ("import", IMPORT_METRICS, None),
        # the figures validate's data line formats and ls prints: text where a number or a table belongs
        ("import", IMPORT_METRICS | {"snr_db_y_median": "42"}, "metrics.snr_db_y_median is not what the import"),
        ("import", IMPORT_METRICS | {"rig_seconds": "3600"}, "metrics.rig_seconds is not what the import"),
        ("import", IMPORT_METRICS | {"units": "V"}, "metrics.units is not what the import"),
        ("import", IMPORT_METRICS | {"source": ["/etc"]}, "metrics.source is not what the import"),
    ],
)
def test_shape_problems_checks_metrics_as_the_stages_model_strictly(stage, metrics, problem):
    """A count written as text or as a float is an edit, not coerced; an unknown or unhashable stage is no
    crash (manifest_problems reports the stage itself)."""
    from harmonicff.store import shape_problems

    found = shape_problems({"stage": stage, "metrics": metrics, "files": {}})
    assert (found == []) if problem is None else (len(found) == 1 and problem in found[0]), found
