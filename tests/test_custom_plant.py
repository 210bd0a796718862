"""Your own plant through every stage: examples/custom_plant.py (a Duffing oscillator) on the quick scale."""

import os

import pytest

from harmonicff.pipeline.refine import run_refine
from harmonicff.pipeline.run import run_all
from harmonicff.pipeline.validate import run_validate
from harmonicff.recipes import load_recipe
from harmonicff.store import Store

from .conftest import REPO, cli

RECIPE = REPO / "examples" / "duffing.toml"
REF = 'name = "sine30mm"\n[[component]]\namplitude = 30.0\nunit = "mm"\nfrequency_hz = 1.0\nphase_rad = 0.4\n'


@pytest.fixture(autouse=True)
def examples_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "examples"))
    monkeypatch.setenv("PYTHONPATH", str(REPO / "examples") + os.pathsep + os.environ.get("PYTHONPATH", ""))


def test_linear_custom_plant_is_tracked_exactly(tmp_path, monkeypatch):
    """With k3 = 0 the plant is linear: its best linear approximation is the plant, G's start is exact.
    The figures label its input in its own unit (N), not in a unit guessed from the plant kind."""
    from matplotlib.axes import Axes

    rec, _ = load_recipe(str(RECIPE), "quick", {"plant": {"params": {"k3": 0.0}}})
    st = Store(tmp_path / "s")
    run_all(rec, st, scale="quick")
    ref = tmp_path / "r.toml"
    ref.write_text(REF)
    labels = []
    set_ylabel = Axes.set_ylabel
    monkeypatch.setattr(
        Axes, "set_ylabel", lambda ax, text, *a, **k: labels.append(text) or set_ylabel(ax, text, *a, **k)
    )
    m = run_validate(st, recipe=rec, ref_file=ref).summary
    input_labels = [x for x in labels if x.startswith(("|U|", "u ["))]
    assert input_labels and all(x.endswith("[N]") for x in input_labels), labels
    assert m["unit"] == "mm"
    assert m["max_abs_error"] < 0.01 * 30.0  # < 1 % of the amplitude


@pytest.mark.slow  # 45 s quiet: a whole pipeline and refine on a user's plant (the default run keeps the linear one)
def test_nonlinear_custom_plant_pipeline_and_refine(tmp_path):
    st = tmp_path / "s"
    p = cli("run", "--recipe", RECIPE, "--scale", "quick", "--quiet", store=st, check=0)
    assert "fit-generator" in p.stderr
    assert "nothing validated: plant kind 'python' has no named references" in p.stderr  # said, not left out
    ref = tmp_path / "r.toml"
    ref.write_text(REF.replace("30.0", "20.0"))  # 20 mm needs ~0.5 N, inside the 0.8 N the excitation covered
    rec, _ = load_recipe(str(RECIPE), "quick")  # a python plant is built only from a recipe the user names
    m0 = run_validate(Store(st), recipe=rec, ref_file=ref).summary
    r = run_refine(Store(st), recipe=rec, ref_file=ref, trials=5, match="input-bins").summary
    assert r["max_error_at_input_bins"] < 0.01 * 20.0  # < 1 % of the amplitude at the input bins in 5 trials
    assert r["max_error_at_input_bins"] < r["initial_max_error_at_input_bins"] / 20
    assert r["max_abs_error"] < m0["max_abs_error"]


@pytest.mark.parametrize(
    "target,needle",
    [
        ("no_such_module_xyz:Plant", "cannot import module 'no_such_module_xyz'"),
        ("custom_plant:Nope", "has no 'Nope'"),
        ("json:JSONDecoder", "lacks part of the plant protocol: state_names"),
        ("nonsense", "must look like 'package.module:ClassName'"),
    ],
)
def test_bad_targets_are_refused_at_recipe_load(tmp_path, target, needle):
    txt = RECIPE.read_text().replace('target = "custom_plant:Duffing"', f'target = "{target}"')
    txt = txt.replace("params = { w0 = 45.9, zeta = 0.1, k3 = 1.5e6, b = 100.0 }", "params = {}")
    bad = tmp_path / "bad.toml"
    bad.write_text(txt)
    st = tmp_path / "s"
    p = cli("simulate", "--recipe", bad, "--quiet", store=st)
    assert p.returncode == 2 and needle in " ".join(p.stderr.split()), p.stderr
    assert not st.exists() or not list(st.glob("*/*/manifest.json"))
