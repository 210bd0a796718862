"""The example scripts chain the CLI end to end at the quick scale, for both case studies."""

import os
import subprocess

import pytest

from .conftest import PLANTS, REPO


# the EHA script costs ~1 min (eager EHA play-back in every validate): slow; the friction one and the rig
# workflow below run in the default suite
@pytest.mark.parametrize("plant", [PLANTS[0], pytest.param(PLANTS[1], marks=pytest.mark.slow)])
def test_example_script_quick(tmp_path, plant):
    env = dict(os.environ, SCALE="quick", STORE=str(tmp_path / "st"))
    p = subprocess.run(
        ["bash", str(REPO / "examples" / f"{plant}.sh")], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    from harmonicff.store import Store

    st = Store(tmp_path / "st")
    for stage in ("simulate", "spectra", "surrogate", "generator"):
        assert st.latest(stage, plant).plant == plant  # every stage's artifact is there
    refs = {a.manifest["config"]["reference"] for a in st.artifacts("validate")}
    assert refs == ({"sin7deg", "sin10deg"} if plant == "friction" else {"twoharm", "threeharm", "square45mm"})
    assert "max |e|" in p.stderr  # the validation table reached the user


@pytest.mark.slow  # 37 s; test_acquire runs the virtual rig process and import in the default run
def test_rig_workflow_script_quick(tmp_path):
    """examples/rig.sh: excite -> virtual rig (30 dB, 333.3 Hz) -> import -> ... -> validate -> export."""
    env = dict(os.environ, SCALE="quick", STORE=str(tmp_path / "st"), RUN=str(tmp_path / "run"))
    p = subprocess.run(
        ["bash", str(REPO / "examples" / "rig.sh")], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    from harmonicff.store import Store

    st = Store(tmp_path / "st")
    assert not st.artifacts("simulate")  # nothing was simulated by the pipeline: the data came in by import
    imp = st.latest("import", "friction").manifest["metrics"]
    assert imp["resampled"] and imp["periods"] == 4
    assert abs(imp["snr_db_y_median"] - 30.0) < 1.0  # the spline resampling shaves a little noise off
    val = st.latest("validate", "friction")
    assert val.manifest["metrics"]["data"]["source"] == "import"
    assert "estimated SNR of y" in val.file("report.md").read_text()
    # validate played the recipe's model, not the rig: the report and the command say so
    assert "of the recipe's plant model, simulated, not of the rig" in val.file("report.md").read_text()
    assert "these errors are of the recipe's plant model" in p.stderr
    assert (tmp_path / "run" / "feedforward" / "sin10deg.csv").is_file()


@pytest.mark.slow  # 68 s; test_campaign runs a campaign through the virtual rig process in the default run
def test_campaign_script_quick(tmp_path):
    """examples/campaign.sh at the quick scale: acquire --budget on the virtual rig process, then
    fit-generator, validate and export on the campaign's data, within the budget."""
    env = dict(os.environ, SCALE="quick", STORE=str(tmp_path / "st"), OUT=str(tmp_path / "ff"))
    p = subprocess.run(
        ["bash", str(REPO / "examples" / "campaign.sh")], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    from harmonicff.store import Store

    st = Store(tmp_path / "st")
    assert not st.artifacts("simulate")  # the data came from the rig
    camp = st.latest("campaign", "friction").manifest["metrics"]
    assert 0 < camp["rig_seconds"] <= 500 and camp["rounds"] >= 2
    val = st.latest("validate", "friction").manifest["metrics"]
    assert val["data"]["source"] == "campaign" and val["data"]["rig_seconds"] == camp["rig_seconds"]
    assert {p.name for p in (tmp_path / "ff").glob("*.csv")} == {"sin10deg.csv", "sin7deg.csv"}


@pytest.mark.slow  # ~1 min: the study's LM and refine, each on the physics plant
def test_the_class_limit_studys_plant_lm_finds_the_limit_refine_and_limits_md_find(quick_runs):
    """examples/class_limit_study.py: its Levenberg-Marquardt on the plant's steady state (finite
    differences, the virtual rig's settling pool) reaches the max |e| that refine reaches on the physics
    plant from the same generator by another method (the surrogate's Jacobian with Broyden updates,
    played through playback), and the one ../shared/limits.md gives for sin10deg (0.127 deg, bins zeroed),
    from an open loop that the quick scale leaves 20x above it."""
    import importlib.util

    from harmonicff.pipeline.refine import run_refine

    spec = importlib.util.spec_from_file_location("class_limit_study", REPO / "examples" / "class_limit_study.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    st = quick_runs["friction"][0]
    res = study.study(st, 1, ["sin10deg"], 1, 8)
    row = res["rows"][-1]
    refined = run_refine(st, ref_name="sin10deg", trials=10).metrics
    assert row["open_loop"] > 10 * row["limit"]
    assert row["open_loop"] == pytest.approx(refined.initial_max_abs_error, rel=1e-3)  # the same input
    assert row["limit"] == pytest.approx(refined.max_abs_error, rel=1e-3)
    assert row["limit"] == pytest.approx(0.127, rel=0.02)
    assert res["class_references"] == 1 and res["rows"][0]["limit"] <= res["rows"][0]["open_loop"]
