"""Simulation beyond one process: dask tasks write their own zarr regions; same key, same bytes as serial."""

import json

import pytest

from .conftest import PLANTS, cli

pytest.importorskip("dask.distributed")


# a cluster's start-up and eager integration cost ~30 s (friction) and ~40 s (EHA): slow; the default
# run keeps the unreachable-scheduler and the cluster-too-large refusals
@pytest.mark.slow
@pytest.mark.parametrize("plant", PLANTS)
def test_local_cluster_of_two_workers_matches_serial(tmp_path, plant):
    samples = "2000" if plant == "friction" else "600"  # two blocks or more: two tasks
    args = ["simulate", "--plant", plant, "--scale", "quick", "--samples", samples, "--quiet"]
    serial = cli(*args, store=tmp_path / "serial", check=0).stdout.strip().splitlines()[-1]
    dist = cli(*args, "--workers", "2", store=tmp_path / "dask", check=0).stdout.strip().splitlines()[-1]
    assert serial == dist
    ms = json.loads((tmp_path / "serial" / "simulate" / serial[:16] / "manifest.json").read_text())
    md = json.loads((tmp_path / "dask" / "simulate" / dist[:16] / "manifest.json").read_text())
    assert ms["files"] == md["files"]  # identical array bytes
    assert ms["metrics"]["signals"] == int(samples)


def test_unreachable_scheduler_is_a_clear_error(tmp_path):
    p = cli(
        "simulate",
        "--plant",
        "friction",
        "--scale",
        "quick",
        "--samples",
        "10",
        "--scheduler",
        "tcp://127.0.0.1:9",
        "--scheduler-timeout",
        "1.5",
        "--quiet",
        store=tmp_path / "s",
    )
    assert p.returncode == 2 and "cannot reach dask scheduler tcp://127.0.0.1:9 within 1.5 s" in p.stderr
    assert not (tmp_path / "s" / "simulate").exists() or not any((tmp_path / "s" / "simulate").iterdir())


@pytest.mark.slow  # ~20 s: a scheduler and two worker processes start
def test_existing_scheduler_matches_serial(tmp_path):
    """--scheduler ADDRESS sends the chunks to a running dask scheduler: same key, same bytes as serial."""
    from dask.distributed import LocalCluster

    args = ["simulate", "--plant", "friction", "--scale", "quick", "--samples", "2000", "--quiet"]
    serial = cli(*args, store=tmp_path / "serial", check=0).stdout.strip().splitlines()[-1]
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1"
    ) as cluster:
        remote = cli(*args, "--scheduler", cluster.scheduler_address, store=tmp_path / "remote", check=0)
    key = remote.stdout.strip().splitlines()[-1]
    assert key == serial
    ms = json.loads((tmp_path / "serial" / "simulate" / key[:16] / "manifest.json").read_text())
    mr = json.loads((tmp_path / "remote" / "simulate" / key[:16] / "manifest.json").read_text())
    assert ms["files"] == mr["files"]


@pytest.mark.parametrize(
    "extra", [["--workers", "0"], ["--workers", "cores+1"], ["--workers", "1", "--scheduler", "tcp://127.0.0.1:1"]]
)
def test_a_cluster_the_machine_cannot_hold_is_refused_before_it_starts(tmp_path, extra):
    """--workers 0 (it ran serially, as if not given), more workers than cores (100 000 processes started
    until the machine gave out), both --workers and --scheduler (the workers were dropped): exit 2."""
    import os

    extra = [str((os.cpu_count() or 1) + 1) if a == "cores+1" else a for a in extra]
    p = cli("simulate", "--plant", "friction", "--scale", "quick", "--samples", "20", *extra, store=tmp_path / "s")
    assert p.returncode == 2, p.stderr
    assert ("give one of them" if "--scheduler" in extra else f"got {extra[1]}") in p.stderr, p.stderr
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--scheduler-timeout", "30"], "give --scheduler too"),  # was ignored: the run went serial
        (["--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "1e30"], "at most 86400 (a day)"),
        (["--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "0"], "> 0"),
        (["--scheduler", "garbage", "--scheduler-timeout", "2"], "is not a scheduler address"),  # a traceback
    ],
)
def test_a_scheduler_option_that_cannot_be_used_is_refused(tmp_path, extra, message):
    """--scheduler-timeout without --scheduler was dropped; an address without a port was dask's
    ValueError traceback (exit 1). Exit 2, nothing simulated."""
    p = cli("simulate", "--plant", "friction", "--scale", "quick", "--samples", "20", *extra, store=tmp_path / "s")
    assert p.returncode == 2 and message in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").rglob("manifest.json"))
