"""Interruption, corruption, concurrency, untrusted models, a full disk: finished work is never lost and
a half-written or tampered artifact is never read."""

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
import uuid
from pathlib import Path

import pytest

from .conftest import PLANTS, REPO, cli, dump_toml, tree_snapshot


def friction_quick_recipe(tmp_path: Path, **solver) -> Path:
    """The friction recipe with these settings in its quick scale's solver, written to tmp_path."""
    raw = tomllib.loads((REPO / "stages" / "friction.toml").read_text())
    raw["scales"]["quick"]["solver"].update(solver)
    p = tmp_path / "friction_edited.toml"
    p.write_text(dump_toml(raw))
    return p


def chunked_recipe(tmp_path: Path, chunk: int = 300) -> Path:
    return friction_quick_recipe(tmp_path, chunk_size=chunk, block_chunks=2)


def _spawn(args, store, env=None):
    return subprocess.Popen(
        [sys.executable, "-m", "harmonicff", *map(str, args), "--store", str(store)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=dict(os.environ, **(env or {})),
    )


def _wait_for_chunks(store: Path, n: int, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        for f in store.glob("simulate/.tmp-*/chunks_done.json"):
            try:
                if len(json.loads(f.read_text())["done"]) >= n:
                    return
            except (json.JSONDecodeError, OSError):
                pass
        if proc.poll() is not None:
            pytest.fail(f"process ended before {n} chunks were done: {proc.stderr.read()}")
        time.sleep(0.05)
    pytest.fail("no chunk finished in time")


SIM = ["simulate", "--scale", "quick", "--samples", "1800", "--quiet"]  # 3 blocks of 600: killed after the first


def test_sigkill_then_resume_is_bit_identical(tmp_path):
    rec = chunked_recipe(tmp_path)
    a, b = tmp_path / "a", tmp_path / "b"
    p = _spawn([*SIM, "--recipe", rec], a)
    _wait_for_chunks(a, 2, p)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not list(a.glob("simulate/*/manifest.json"))  # nothing half-written is visible
    r = cli(*SIM, "--recipe", rec, store=a, check=0)
    assert "resuming" in r.stderr
    cli(*SIM, "--recipe", rec, store=b, check=0)
    ma = json.loads(next(a.glob("simulate/*/manifest.json")).read_text())
    mb = json.loads(next(b.glob("simulate/*/manifest.json")).read_text())
    assert ma["key"] == mb["key"] and ma["files"] == mb["files"]  # same key, same array bytes
    assert not list(a.glob("simulate/.tmp-*"))  # no second half-run remains


@pytest.mark.slow  # 35 s quiet: the CLI killed mid-training (test_learning resumes a checkpoint in process)
def test_fit_surrogate_killed_mid_training_resumes_from_its_checkpoint_to_the_same_model(quick_runs, tmp_path):
    import shutil

    import torch

    from harmonicff.modelio import load_surrogate
    from harmonicff.store import Store

    src, _, _ = quick_runs["friction"]
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(src.root, a)
    shutil.copytree(src.root, b)
    raw = tomllib.loads((REPO / "stages" / "friction.toml").read_text())
    raw["scales"]["quick"]["surrogate"].update(epochs=80, patience=80, batch_size=16)  # ~50 steps an epoch
    rec = tmp_path / "long.toml"
    rec.write_text(dump_toml(raw))
    args = ["fit-surrogate", "--recipe", rec, "--scale", "quick"]
    # killed while training with one thread, resumed with two: the resumed run computes with the one its
    # first process used (another count sums in another order and ends in other last bits)
    one, two = {"OMP_NUM_THREADS": "1"}, {"OMP_NUM_THREADS": "2"}
    p = _spawn(args, a, env=one)
    t0 = time.time()
    while not list(a.glob("surrogate/.tmp-*/checkpoint.pt")):
        assert p.poll() is None, f"fit-surrogate ended before its first checkpoint: {p.stderr.read()}"
        assert time.time() - t0 < 120, "no checkpoint in time"
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not list(a.glob("surrogate/*/manifest.json")) or len(list(a.glob("surrogate/*/manifest.json"))) == len(
        list(src.root.glob("surrogate/*/manifest.json"))
    )  # nothing half-written is visible
    resumed = cli(*args, store=a, check=0, env=two)
    assert "resuming training from the checkpoint at epoch " in resumed.stderr
    clean = cli(*args, store=b, check=0, env=one)
    ka, kb = resumed.stdout.split()[-1], clean.stdout.split()[-1]
    assert ka == kb
    sa, sb = Store(a).resolve(ka, "surrogate"), Store(b).resolve(kb, "surrogate")
    ma, _ = load_surrogate(sa.file("model.pt"))
    mb, _ = load_surrogate(sb.file("model.pt"))
    assert all(torch.equal(x, y) for x, y in zip(ma.state_dict().values(), mb.state_dict().values(), strict=True))
    assert sa.manifest["metrics"]["test_mse"] == sb.manifest["metrics"]["test_mse"]
    assert "checkpoint.pt" not in sa.manifest["files"] and "threads.json" not in sa.manifest["files"]
    assert not list(a.glob("surrogate/.tmp-*"))


def test_sigint_stops_cleanly_and_says_how_to_resume(tmp_path):
    rec = chunked_recipe(tmp_path)
    st = tmp_path / "s"
    p = _spawn([*SIM, "--recipe", rec], st)
    _wait_for_chunks(st, 1, p)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "rerun the same command to resume" in err
    assert "resuming" in cli(*SIM, "--recipe", rec, store=st, check=0).stderr


def test_a_ctrl_c_swallowed_by_a_finaliser_is_raised_at_the_next_progress_report(monkeypatch):
    """Python ignores an exception raised inside __del__; the CLI's SIGINT handler remembers the
    interrupt, so the run still stops (exit 130) instead of finishing with exit 0."""
    import gc

    from harmonicff import cli_app as cli_mod

    monkeypatch.setattr(cli_mod, "_interrupted", False)

    class Finalised:
        def __del__(self):
            cli_mod._on_sigint(signal.SIGINT, None)  # the handler running inside a finaliser

    Finalised()
    gc.collect()
    assert cli_mod._interrupted  # the KeyboardInterrupt itself was dropped by Python ...
    with pytest.raises(KeyboardInterrupt):  # ... and the next progress report raises it again
        cli_mod.RichProgress(quiet=True).advance(1)


def _flip_byte(path: Path, offset: int = -1):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_corrupt_chunk_and_model_are_refused(tmp_path):
    st = tmp_path / "s"
    cli("simulate", "--plant", "friction", "--scale", "quick", "--samples", "200", "--quiet", store=st, check=0)
    cli("spectra", "--quiet", store=st, check=0)
    cli("fit-surrogate", "--quiet", store=st, check=0)
    sim = next(st.glob("simulate/*/"))
    chunk = next(sim.glob("data.zarr/y/c/*/*"))
    _flip_byte(chunk)
    v = cli("verify", "--all", store=st)
    assert v.returncode == 2 and f"simulate/{sim.name}" in v.stderr and "data.zarr/y/c/" in v.stderr
    s = cli("spectra", "--from", sim.name, store=st)
    assert s.returncode == 2 and "failed verification" in s.stderr
    model = next(st.glob("surrogate/*/model.pt"))
    _flip_byte(model, 100)
    v2 = cli("verify", "--all", store=st)
    assert "model.pt: sha256 mismatch" in v2.stderr
    g = cli("fit-generator", "--quiet", store=st)
    assert g.returncode == 2 and "failed verification" in g.stderr
    assert not list(st.glob("generator/*/manifest.json"))


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_model_that_runs_code_on_unpickling_is_refused(tmp_path):
    import torch

    from harmonicff.store import digest_tree, manifest_digest

    st = tmp_path / "s"
    cli("simulate", "--plant", "friction", "--scale", "quick", "--samples", "200", "--quiet", store=st, check=0)
    cli("spectra", "--quiet", store=st, check=0)
    cli("fit-surrogate", "--quiet", store=st, check=0)
    art = next(st.glob("surrogate/*/"))
    marker = tmp_path / f"pwned-{uuid.uuid4().hex}"
    torch.save({"format": 1, "kind": "surrogate", "payload": _Exploit(marker)}, art / "model.pt", pickle_protocol=2)
    man = json.loads((art / "manifest.json").read_text())
    man["files"] = digest_tree(art)  # a matching manifest digest: verification alone would not catch it
    man["manifest_sha256"] = manifest_digest(man)
    (art / "manifest.json").write_text(json.dumps(man))
    assert cli("verify", "--all", store=st).returncode == 0
    g = cli("fit-generator", "--quiet", store=st)
    assert g.returncode == 2 and "weights_only" in g.stderr
    assert not marker.exists()


def test_two_processes_same_key_one_artifact(tmp_path):
    st = tmp_path / "s"
    args = ["simulate", "--plant", "friction", "--scale", "quick", "--samples", "1500", "--quiet"]
    procs = [_spawn(args, st) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    keys = {o[0].strip().splitlines()[-1] for o in outs}
    assert len(keys) == 1
    assert len(list(st.glob("simulate/*/manifest.json"))) == 1
    assert sum("cache hit" in o[1] for o in outs) == 1
    # different keys at once never interfere
    p1 = _spawn(
        ["simulate", "--plant", "friction", "--scale", "quick", "--samples", "300", "--seed", "1", "--quiet"], st
    )
    p2 = _spawn(
        ["simulate", "--plant", "friction", "--scale", "quick", "--samples", "300", "--seed", "2", "--quiet"], st
    )
    assert p1.wait(300) == 0 and p2.wait(300) == 0
    assert cli("verify", "--all", store=st).returncode == 0
    assert len(list(st.glob("simulate/*/manifest.json"))) == 3


@pytest.fixture
def tiny_fs(tmp_path):
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)


def test_disk_full_during_simulate(tiny_fs):
    st = tiny_fs / "store"
    p = cli("simulate", "--plant", "friction", "--scale", "quick", "--samples", "3000", "--quiet", store=st)
    assert p.returncode == 2 and "is full" in p.stderr and "resume" in p.stderr
    assert not list(st.glob("*/*/manifest.json"))  # nothing half-written is visible as an artifact
    assert "simulate" not in cli("ls", store=st, check=0).stdout.split("key")[-1]


def test_store_not_writable(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    p = cli(
        "simulate", "--plant", "friction", "--scale", "quick", "--samples", "10", "--quiet", store=blocker / "store"
    )
    assert p.returncode == 2 and "is not writable" in p.stderr and "--store" in p.stderr


# the EHA's quick simulate runs its unsettled trajectories to 10 periods of eager RK4 (~28 s): slow
@pytest.mark.parametrize("plant", [PLANTS[0], pytest.param(PLANTS[1], marks=pytest.mark.slow)])
def test_flagged_trajectories_are_excluded_and_counted(tmp_path, plant):
    st = tmp_path / "s"
    extra = ["--samples", "60"]
    if plant == "friction":  # at most 3 periods, so some of its 60 trajectories really are flagged
        source = ["--recipe", friction_quick_recipe(tmp_path, max_settle_periods=3)]
    else:
        source = ["--plant", plant]
    cli("simulate", *source, "--scale", "quick", *extra, "--quiet", store=st, check=0)
    sp = cli("spectra", "--quiet", store=st, check=0)
    man = json.loads(cli("show", sp.stdout.strip().splitlines()[-1], store=st, check=0).stdout)
    sim = json.loads(cli("show", man["parents"]["simulate"], store=st, check=0).stdout)
    assert sim["metrics"]["flagged"] > 0
    assert man["metrics"]["excluded"] == sim["metrics"]["flagged"]
    fs = cli("fit-surrogate", "--quiet", store=st, check=0)
    assert f"{sim['metrics']['flagged']} flagged sample(s)" in fs.stderr
    sur = json.loads(cli("show", fs.stdout.strip().splitlines()[-1], store=st, check=0).stdout)
    assert sur["metrics"]["signals_used"] == 60 - sim["metrics"]["flagged"]


def test_gc_removes_abandoned_temp_and_unreferenced(tmp_path):
    st = tmp_path / "s"
    cli("simulate", "--plant", "friction", "--scale", "quick", "--samples", "20", "--quiet", store=st, check=0)
    cli("spectra", "--quiet", store=st, check=0)
    junk = st / "simulate" / ".tmp-0123456789abcdef"
    junk.mkdir()
    (junk / "x").write_bytes(b"0" * 1000)
    before = tree_snapshot(st)
    g = cli("gc", store=st, check=0)
    assert str(junk) in g.stdout and not junk.exists()
    assert len(list(st.glob("*/*/manifest.json"))) == 2  # artifacts untouched without the flag
    dry = cli("gc", "--unreferenced", "--keep-days", "0", "--dry-run", store=st, check=0)
    assert dry.stdout.count("would remove") == 2  # spectra (a leaf), then simulate (only spectra used it)
    assert len(list(st.glob("*/*/manifest.json"))) == 2
    cli("gc", "--unreferenced", "--keep-days", "0", store=st, check=0)
    assert not list(st.glob("*/*/manifest.json"))
    assert before  # the store existed
