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
