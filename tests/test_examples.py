"""The example scripts chain the CLI end to end at the quick scale, for both case studies."""

import os
import subprocess

import pytest

from .conftest import PLANTS, REPO


@pytest.mark.parametrize("plant", PLANTS)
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
