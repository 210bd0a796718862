"""The example scripts chain the CLI end to end at the quick scale, for both case studies."""

import os
import subprocess

import pytest

from .conftest import PLANTS, REPO, cli


@pytest.mark.parametrize("plant", PLANTS)
def test_example_script_quick(tmp_path, plant):
    env = dict(os.environ, SCALE="quick", STORE=str(tmp_path / "st"))
    p = subprocess.run(
        ["bash", str(REPO / "examples" / f"{plant}.sh")], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    ls = cli("ls", store=tmp_path / "st", check=0).stdout
    assert ls.count(plant) >= 2  # every stage's artifact is there, for this plant
