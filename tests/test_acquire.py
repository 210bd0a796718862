"""acquire drives a rig through an adapter: the virtual rig in its own process, or the user's command.
The rig time it reports is the rig's own clock; a failing, slow or lying rig is an error, not data."""

import json
import math
import os
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest

from harmonicff.adapters import RIG_FORMAT, RIG_JSON, CommandAdapter, virtual_adapter
from harmonicff.errors import UserError
from harmonicff.pipeline.acquire import batch_folder, run_acquire
from harmonicff.pipeline.common import open_zarr
from harmonicff.pipeline.spectra import run_spectra
from harmonicff.recipes import load_recipe
from harmonicff.store import Store

SIGNALS = 24


def small(kind: str):
    rec, scale = load_recipe(kind, "quick", {"excitation": {"samples": SIGNALS}})
    return rec, scale


@pytest.mark.parametrize("kind", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_virtual_rig_process_is_played_imported_and_timed_by_its_own_clock(kind, tmp_path):
    """From rest, a signal costs the export's settle_s plus the logged periods; back to back, its own
    settling: less rig time for the same data (the same spectra but for the noise-free steady state)."""
    rec, scale = small(kind)
    rest_store, chain_store = Store(tmp_path / "rest"), Store(tmp_path / "chain")
    rest_rig, chain_rig = virtual_adapter(snr_db=30.0, chains=None), virtual_adapter(snr_db=30.0, chains=4)
    rest = run_acquire(rec, rest_store, rest_rig, scale=scale)
    chain = run_acquire(rec, chain_store, chain_rig, scale=scale)
    meta = json.loads((batch_folder(rest_store, rec, rest_rig) / "excitation.json").read_text())
    per_signal = meta["settle_s"] + 4 * rec.grid.period_s
    rig = rest.artifact.manifest["rig"]
    assert rig["adapter"] == "virtual" and rig["signals"] == SIGNALS
    assert rig["rig_seconds"] == pytest.approx(SIGNALS * per_signal, rel=1e-12)
    assert rest.metrics.rig_seconds == rig["rig_seconds"]
    assert rig["per_signal_s"]["min"] == rig["per_signal_s"]["max"] == pytest.approx(per_signal)
    assert rig["description"]["plant"] == rec.plant.model_dump(mode="json")
    for res in (rest, chain):
        assert res.metrics.snr_db_y_median == pytest.approx(30.0, abs=1.0)  # import's estimate of the noise
        assert res.metrics.drifting == 0 and res.metrics.usable + res.metrics.rig_unsettled == SIGNALS
        # the friction motor settles in 2-3 of its 20 periods; the EHA's slow DC mode outlasts the quick 10
        # for a few large-DC inputs, which the rig names unsettled (off the orbit by up to ~150 tolerances)
        assert (res.metrics.rig_unsettled > 0) == (kind == "eha")
    crig = chain.artifact.manifest["rig"]
    # back to back: whole periods of its own settling (at least min_settle_periods) plus the 4 logged
    account = json.loads((batch_folder(chain_store, rec, chain_rig) / "rig.json").read_text())
    periods = np.asarray(account["per_signal_s"])
    periods = periods / rec.grid.period_s - 4
    assert np.allclose(periods, np.round(periods)) and periods.min() >= rec.solver.min_settle_periods
    # from rest the plan is the worst case, max_settle_periods for every signal; back to back each pays
    # its own (quick recipes: friction ~1/4 of the rig time, the EHA, with a short plan of 10, ~0.8)
    assert periods.max() <= rec.solver.max_settle_periods and chain.metrics.settled_by_rig
    assert crig["rig_seconds"] < 0.9 * rig["rig_seconds"]
    runs = ((rest_store, rest), (chain_store, chain))
    ys = [open_zarr(run_spectra(st, from_key=r.artifact.key).artifact)["Y"][:] for st, r in runs]
    both = open_zarr(rest.artifact)["converged"][:] & open_zarr(chain.artifact)["converged"][:]
    # the same noise draws: what differs is where each run called the orbit settled. The period-to-period
    # rule sees a slow mode only by its change, so a settled record sits within a few tolerances of the
    # orbit from whichever state it started (friction: 1.5e-10 rad apart)
    assert both.sum() >= SIGNALS - 6
    assert np.abs(ys[0] - ys[1])[both].max() < 10 * rec.solver.settle_tol


def test_a_rerun_imports_what_the_rig_recorded_and_plays_nothing(tmp_path):
    rec, scale = small("friction")
    store = Store(tmp_path / "store")
    script = tmp_path / "rig.py"  # the user's rig script: the same command, edited between the runs
    script.write_text("import sys\nfrom harmonicff.rig_process import main\nraise SystemExit(main([sys.argv[1]]))\n")
    rig = CommandAdapter(shlex.join([sys.executable, str(script)]))
    first = run_acquire(rec, store, rig, scale=scale)
    script.write_text("raise SystemExit(7)\n")  # the same rig now fails if it is asked to play
    again = run_acquire(rec, store, rig, scale=scale)
    assert again.cached and again.artifact.key == first.artifact.key
    # another recipe (more signals) in the same folder is exported and played anew
    more, _ = load_recipe("friction", "quick", {"excitation": {"samples": SIGNALS + 1}})
    with pytest.raises(UserError, match="exit code 7"):
        run_acquire(more, store, rig, folder=batch_folder(store, rec, rig))


def test_the_virtual_rigs_identity_is_its_options_not_the_interpreter(monkeypatch):
    """A store moved to a machine whose Python lives elsewhere resumes its campaigns: the identity (the
    folders' names, refine's key) is the rig's options; the command that runs it is this interpreter's."""
    here = virtual_adapter(snr_db=30.0)
    monkeypatch.setattr(sys, "executable", "/elsewhere/bin/python3")
    there = virtual_adapter(snr_db=30.0)
    assert there.identity() == here.identity() and there.command != here.command
    assert "/elsewhere" in there.command and "/elsewhere" not in json.dumps(there.identity())
    assert here.identity() != virtual_adapter(snr_db=20.0).identity()
    assert here.identity()["rig_process"] == ["--seed", "0", "--chains", "64", "--snr", "30.0"]


def test_recordings_are_read_back_only_by_the_rig_that_made_them(tmp_path):
    """The virtual rig at 20 dB is another rig than at 30 dB: it plays the batch itself (its own folder,
    its own noise, another import), and a rig pointed at a folder another rig recorded plays it anew;
    one that then records nothing has recorded nothing (the old recordings are not passed off as its)."""
    rec, scale = small("friction")
    store = Store(tmp_path / "store")
    rig30, rig20 = virtual_adapter(snr_db=30.0), virtual_adapter(snr_db=20.0)
    at30 = run_acquire(rec, store, rig30, scale=scale)
    at20 = run_acquire(rec, store, rig20, scale=scale)
    assert not at20.cached and at20.artifact.key != at30.artifact.key
    assert batch_folder(store, rec, rig20) != batch_folder(store, rec, rig30)
    assert at20.artifact.manifest["rig"]["description"]["snr_db"] == 20.0
    assert at20.metrics.snr_db_y_median == pytest.approx(20.0, abs=1.0)
    assert run_acquire(rec, store, rig30, scale=scale).artifact.key == at30.artifact.key  # its folder is intact
    silent = CommandAdapter(_command("pass"))  # exits 0 and writes nothing
    with pytest.raises(UserError, match="left no recording.json"):
        run_acquire(rec, store, silent, folder=batch_folder(store, rec, rig30), scale=scale)
    assert len(store.artifacts("import")) == 2


def _command(code: str) -> str:
    return shlex.join([sys.executable, "-c", code, "{folder}"])


@pytest.mark.parametrize(
    ("command", "timeout", "message"),
    [
        (_command("import sys; print('valve fault', file=sys.stderr); sys.exit(3)"), 60, "exit code 3.*valve fault"),
        (_command("import time; time.sleep(30)"), 0.5, "did not finish within 0.5 s"),
        (_command("pass"), 60, "left no recording.json"),
        ("no-such-rig-command-xyz {folder}", 60, "not found"),
        # a PermissionError / "Exec format error" traceback (exit 1): a folder, a file that is no program
        ("{folder}", 60, r"could not be started \(Permission denied\); nothing was played"),
        ("NOT_A_PROGRAM {folder}", 60, r"could not be started \(Exec format error\)"),
    ],
)
def test_a_failing_slow_or_silent_rig_is_an_error_and_nothing_is_imported(tmp_path, command, timeout, message):
    if command.startswith("NOT_A_PROGRAM"):
        fake = tmp_path / "play.sh"
        fake.write_text("no #! line, not a program")
        fake.chmod(0o755)
        command = command.replace("NOT_A_PROGRAM", str(fake))
    rec, scale = small("friction")
    store = Store(tmp_path / "store")
    with pytest.raises(UserError, match=message):
        run_acquire(rec, store, CommandAdapter(command, timeout), scale=scale)
    assert store.artifacts() == []


def _daq_script(tmp_path) -> Path:
    """A rig script's stand-in: starts a DAQ process of its own (as a shell script starts LabVIEW or a
    Python logger), which marks that it runs, stops cleanly on SIGTERM or SIGINT (writing how), and would
    write `late` into the folder 3 s later; the script itself then waits a minute."""
    daq = tmp_path / "daq.py"
    daq.write_text(
        "import signal, sys, time\n"
        "from pathlib import Path\n"
        "out = Path(sys.argv[1])\n"
        "def stop(sig, frame):\n"
        "    (out / ('stopped_' + signal.Signals(sig).name)).write_text('')\n"
        "    sys.exit(0)\n"
        "signal.signal(signal.SIGTERM, stop)\n"
        "signal.signal(signal.SIGINT, stop)\n"
        "(out / 'running').write_text('')\n"
        "time.sleep(3)\n"
        "(out / 'late').write_text('')\n"
    )
    script = tmp_path / "play.py"
    script.write_text(
        f"import subprocess, sys, time\nsubprocess.Popen([sys.executable, {str(daq)!r}, sys.argv[1]])\ntime.sleep(60)\n"
    )
    return script


def _wait_for(path: Path, seconds: float = 20.0) -> None:
    import time

    deadline = time.monotonic() + seconds
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


def test_a_rig_command_that_times_out_is_stopped_with_the_processes_it_started(tmp_path):
    """On a timeout harmonicff killed the command only: the DAQ process a rig script had started went on
    playing the rig and wrote into the folder after harmonicff had called the batch failed. Now the
    command's whole process group gets SIGTERM, time to stop the rig, then SIGKILL."""
    import time

    out = tmp_path / "out"
    out.mkdir()
    command = shlex.join([sys.executable, str(_daq_script(tmp_path)), str(out)])
    with pytest.raises(UserError, match="did not finish within 1 s"):
        CommandAdapter(command, 1.0).play(tmp_path / "batch")
    assert (out / "running").exists() and (out / "stopped_SIGTERM").exists()
    time.sleep(3.5)
    assert not (out / "late").exists()  # nothing of the rig's went on after the error


def test_a_ctrl_c_while_the_rig_plays_stops_the_rig_command_and_what_it_started(tmp_path):
    """The rig command runs in a process group of its own, so the terminal's Ctrl-C reaches harmonicff
    only: harmonicff passes it on (SIGINT to the group, as the terminal would have) and stops what is
    left, then exits 130 as before."""
    import os
    import signal
    import threading
    import time

    from harmonicff.adapters import run_rig_command

    out = tmp_path / "out"
    out.mkdir()

    def ctrl_c():
        _wait_for(out / "running")
        os.kill(os.getpid(), signal.SIGINT)

    # Python's own Ctrl-C handler for the test: the CLI's (which a command run in this worker may have
    # left installed) would also mark the worker as interrupted for every later command
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=ctrl_c, daemon=True).start()
        with pytest.raises(KeyboardInterrupt):
            run_rig_command([sys.executable, str(_daq_script(tmp_path)), str(out)], 120.0)
    finally:
        signal.signal(signal.SIGINT, before)
    assert (out / "stopped_SIGINT").exists()
    time.sleep(3.5)
    assert not (out / "late").exists()


def _acquire_killed_by_its_rig(tmp_path, body: str) -> tuple[list, Path, Path]:
    """An acquire through the command adapter whose rig script (`body`, rig_wrapper's) kills harmonicff
    with SIGKILL: its CLI arguments, the store and the batch folder it left."""
    import signal

    from .conftest import cli
    from .test_campaign import rig_wrapper

    store = tmp_path / "store"
    args = ["acquire", "--plant", "friction", "--scale", "quick", "--rig", "command"]
    args += ["--rig-command", rig_wrapper(tmp_path, body), "--samples", str(SIGNALS), "--quiet"]
    assert cli(*args, store=store).returncode == -signal.SIGKILL
    (folder,) = store.glob("rig-runs/*")
    return args, store, folder


def test_a_rig_command_a_killed_harmonicff_left_running_is_not_played_beside(tmp_path):
    """kill -9 of harmonicff leaves its rig command running (in a process group of its own, nobody stops
    it). The rerun played the same folder again beside it: two commands driving one rig, and the batch
    cleared and exported anew under the one still playing it. Now the rerun refuses while the command
    lives (exit 2, naming its process group; nothing cleared, exported or played), and once it has
    finished reads its recording back instead of playing the batch again."""
    import fcntl
    import time

    from harmonicff.rig_lock import RIG_LOCK

    from .conftest import cli
    from .test_campaign import plays

    body = (
        "import time\n"
        f"here = Path({str(tmp_path)!r})\n"
        "if not (here / 'killed').exists():\n"
        "    (here / 'killed').write_text(str(os.getpgrp()))\n"
        "    os.kill(os.getppid(), signal.SIGKILL)\n"
        "    while not (here / 'release').exists():\n"
        "        time.sleep(0.05)\n"
        "play()\n"
    )
    args, store, folder = _acquire_killed_by_its_rig(tmp_path, body)
    pgid = int((tmp_path / "killed").read_text())
    before = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != RIG_LOCK}
    try:
        again = cli(*args, store=store, check=2)
        assert "still playing this folder" in again.stderr and f"process group {pgid}," in again.stderr
        assert f"kill -TERM -- -{pgid}" in again.stderr
        assert plays(tmp_path) == [folder.name]  # asked once: not played beside the one still running
        after = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != RIG_LOCK}
        assert after == before  # nothing cleared or exported anew under it
    finally:
        (tmp_path / "release").write_text("")
    deadline = time.monotonic() + 120
    with open(folder / RIG_LOCK, "rb") as lock:
        while True:  # the lock is free once every process of the left command has ended
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                assert time.monotonic() < deadline, "the left rig command did not finish"
                time.sleep(0.1)
        fcntl.flock(lock, fcntl.LOCK_UN)
    done = cli(*args, store=store, check=0)
    assert plays(tmp_path) == [folder.name]  # its recording read back, the batch not played again
    assert done.stdout.strip()


GARBAGE = [
    {"format": "other/1", "rig_seconds": 1.0, "signals": 1},
    {"format": RIG_FORMAT, "rig_seconds": "12", "signals": 1},
    {"format": RIG_FORMAT, "rig_seconds": -1.0, "signals": 1},
    {"format": RIG_FORMAT, "rig_seconds": math.inf, "signals": 1},
    {"format": RIG_FORMAT, "rig_seconds": True, "signals": 1},
    {"format": RIG_FORMAT, "rig_seconds": 1.0, "signals": 1.5},
    {"format": RIG_FORMAT, "rig_seconds": 1.0, "signals": 1, "per_signal_s": [1.0, float("nan")]},
    {"format": RIG_FORMAT, "rig_seconds": 1.0, "signals": 1, "rig": "a string"},
    [1, 2, 3],
]


@pytest.mark.parametrize("garbage", GARBAGE, ids=range(len(GARBAGE)))
def test_a_rig_account_that_is_not_one_is_refused(tmp_path, garbage):
    """A rig that records but writes a rig.json that lies: refused, naming the file (the failing-command
    tests above show that a refusal imports nothing)."""
    from harmonicff.adapters import read_rig_run
    from harmonicff.rigfiles import RECORDING_JSON

    (tmp_path / RECORDING_JSON).write_text(json.dumps({"sample_rate_hz": 100}))
    (tmp_path / RIG_JSON).write_text(json.dumps(garbage, allow_nan=True))
    with pytest.raises(UserError, match="rig.json"):
        read_rig_run(tmp_path, "command", 1.0)
    (tmp_path / RIG_JSON).write_text(json.dumps({"format": RIG_FORMAT, "rig_seconds": 12.5, "signals": 3}))
    assert read_rig_run(tmp_path, "command", 1.0).rig_seconds == 12.5  # the honest account is read


def test_acquire_cli_runs_the_command_adapter_and_refuses_a_half_given_rig(tmp_path):
    from typer.testing import CliRunner

    from harmonicff.cli import app

    runner = CliRunner()
    store = tmp_path / "store"
    cmd = shlex.join([sys.executable, "-m", "harmonicff.rig_process", "{folder}", "--snr", "30"])
    args = ["acquire", "--plant", "friction", "--scale", "quick", "--samples", str(SIGNALS), "--store", str(store)]
    r = runner.invoke(app, [*args, "--rig", "command", "--rig-command", cmd])
    assert r.exit_code == 0, r.output
    man = json.loads(next((store / "import").glob("*/manifest.json")).read_text())
    assert man["rig"]["adapter"] == "command" and man["rig"]["signals"] == SIGNALS
    r = runner.invoke(app, [*args, "--rig", "command"])
    assert r.exit_code == 2 and "--rig-command" in r.output


@pytest.mark.parametrize("value", ["yes", 1, None, [True]])
def test_a_recording_json_whose_settled_by_rig_is_not_a_bool_is_refused(tmp_path, value):
    from harmonicff.rigfiles import RECORDING_JSON, read_recordings

    (tmp_path / RECORDING_JSON).write_text(json.dumps({"sample_rate_hz": 100, "settled_by_rig": value}))
    with pytest.raises(UserError, match="settled_by_rig must be true or false"):
        read_recordings(tmp_path, input_unit="V", output_unit="rad")


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("0,1", "unsettled must be a list of signal ids"),
        ([True], "unsettled must be a list of signal ids"),
        ([1.5], "unsettled must be a list of signal ids"),
        ([1, 1], "names a signal twice"),
        ([99], r"names signal\(s\) \[99\] that have no recording"),
    ],
)
def test_a_recording_json_whose_unsettled_list_is_malformed_is_refused(tmp_path, value, message):
    from harmonicff.rigfiles import RECORDING_JSON, read_recordings, write_recordings

    t = np.arange(100) / 100
    write_recordings(
        tmp_path, ids=[0, 1], t_s=[t, t], u=[np.sin(t), np.cos(t)], y=[t, t], rate_hz=100.0, input_unit="V",
        output_unit="rad",
    )  # fmt: skip
    meta = json.loads((tmp_path / RECORDING_JSON).read_text())
    assert read_recordings(tmp_path, input_unit="V", output_unit="rad").unsettled == []
    (tmp_path / RECORDING_JSON).write_text(json.dumps({**meta, "unsettled": [1]}))
    assert read_recordings(tmp_path, input_unit="V", output_unit="rad").unsettled == [1]
    (tmp_path / RECORDING_JSON).write_text(json.dumps({**meta, "unsettled": value}))
    with pytest.raises(UserError, match=message):
        read_recordings(tmp_path, input_unit="V", output_unit="rad")


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("rate", "sample_rate_hz must be a finite number > 0"),
        ("periods", "record_periods must be a whole number"),
        ("inputs", "must be a finite numeric table"),
        ("no_inputs", "holds neither inputs.zarr nor signals"),
        # a rate no logger holds: refused with what it needs (it was a MemoryError with a traceback)
        ("huge_rate", r"4e\+15 samples\) needs about .* GB of memory .*: lower --rate or --periods"),
    ],
)
def test_the_virtual_rig_refuses_a_damaged_excitation_folder(tmp_path, damage, message):
    """The rig process reads a folder someone hands it: bad numbers or inputs are exit 2 with a message."""
    import shutil

    import zarr

    from harmonicff.pipeline.excite import run_excite
    from harmonicff.rig_process import main

    rec, scale = small("friction")
    folder = tmp_path / "run"
    run_excite(rec, folder, scale=scale, fmt="zarr")
    meta_path = folder / "excitation.json"
    meta = json.loads(meta_path.read_text())
    if damage == "rate":
        meta["sample_rate_hz"] = "fast"
    elif damage == "huge_rate":
        meta["sample_rate_hz"] = 1e15
    elif damage == "periods":
        meta["record_periods"] = 10**9
    elif damage == "inputs":
        g = zarr.open_group(str(folder / "inputs.zarr"), mode="r+")
        u = g["u"][:]
        u[0, 0] = np.nan
        g["u"][:] = u
    else:
        shutil.rmtree(folder / "inputs.zarr")
    meta_path.write_text(json.dumps(meta))
    assert main([str(folder)]) == 2
    assert not (folder / RIG_JSON).exists() and not (folder / "recording.json").exists()
    with pytest.raises(UserError, match=message):
        from harmonicff.rig_process import play_folder

        play_folder(folder)


@pytest.mark.parametrize("snr", ["nan", "inf", "-inf", "-1e9", "-100.5", "300.5"])
def test_a_non_finite_snr_is_refused_by_the_rig_process_and_by_acquire(tmp_path, snr):
    """NaN noise made every recording NaN (acquire exit 0, 0 of 800 usable), -1e9 dB made it inf (the rig
    played, then the import failed): both refuse it, naming --snr."""
    from typer.testing import CliRunner

    from harmonicff.cli import app
    from harmonicff.pipeline.excite import run_excite
    from harmonicff.rig_process import main

    rec, scale = small("friction")
    folder = tmp_path / "run"
    run_excite(rec, folder, scale=scale, fmt="zarr")
    assert main([str(folder), f"--snr={snr}"]) == 2
    assert not (folder / RIG_JSON).exists() and not (folder / "recording.json").exists()
    st = tmp_path / "s"
    p = CliRunner().invoke(
        app, ["acquire", "--plant", "friction", "--scale", "quick", "--rig", "virtual", "--snr", snr, "--store", st]
    )
    assert p.exit_code == 2 and "--snr must be a finite number of dB from -100 to 300" in p.output, p.output
    assert not st.exists() or not list(st.rglob("recording.json"))


@pytest.mark.parametrize("rate", [math.inf, math.nan, -5.0, 0.0])
def test_a_rate_that_is_no_sample_rate_is_refused_by_excite_and_the_rig_process(tmp_path, rate):
    """excite --rate inf was an OverflowError while it wrote its message; the rig's --rate the same check."""
    from harmonicff.pipeline.excite import run_excite
    from harmonicff.rig_process import main

    rec, scale = small("friction")
    with pytest.raises(UserError, match="--rate must be a finite sample rate > 0"):
        run_excite(rec, tmp_path / "bad", scale=scale, rate_hz=rate)
    assert not (tmp_path / "bad").exists()
    run_excite(rec, tmp_path / "run", scale=scale, fmt="zarr")
    assert main([str(tmp_path / "run"), f"--rate={rate}"]) == 2
    assert not (tmp_path / "run" / "recording.json").exists()


def test_a_mistyped_huge_rate_is_refused_before_anything_is_written(tmp_path):
    """excite --rate 1e8 (for 1e3) passed the disk check and wrote 12 GB of CSV for 5 signals, for minutes."""
    from harmonicff.pipeline.excite import MAX_SAMPLES_PER_PERIOD, run_excite

    rec, scale = small("friction")
    rate = 1e8 / rec.grid.period_s  # whole samples per period, 100x the bound
    with pytest.raises(UserError, match=f"more than {MAX_SAMPLES_PER_PERIOD:,}: is the rate mistyped"):
        run_excite(rec, tmp_path / "big", scale=scale, rate_hz=rate)
    assert not (tmp_path / "big").exists()
    one = rec.model_copy(update={"excitation": rec.excitation.model_copy(update={"samples": 1})})
    at_bound = run_excite(
        one, tmp_path / "ok", scale=scale, rate_hz=MAX_SAMPLES_PER_PERIOD / rec.grid.period_s, fmt="zarr"
    )
    assert at_bound is not None and (tmp_path / "ok" / "excitation.json").is_file()


def test_a_rerun_at_another_rate_plays_the_batch_again(tmp_path):
    rec, scale = small("friction")
    store = Store(tmp_path / "store")
    run_acquire(rec, store, virtual_adapter(snr_db=30.0), scale=scale)
    never = CommandAdapter(shlex.join([sys.executable, "-c", "raise SystemExit(7)"]))
    with pytest.raises(UserError, match="exit code 7"):  # the recorded batch was at 200 Hz, not 400 Hz
        run_acquire(rec, store, never, scale=scale, rate_hz=400.0)


PLAYED_BY_GARBAGE = [
    b"not json",
    b"\xff\xfe binary",
    b"[1, 2, 3]",
    json.dumps({"format": "other/1", "rig": {"adapter": "virtual"}}).encode(),
    json.dumps({"format": "harmonicff-played-by/1", "rig": "virtual"}).encode(),
    json.dumps({"format": "harmonicff-played-by/1"}).encode(),
    b"{" * 100_000,
]


@pytest.mark.parametrize("garbage", PLAYED_BY_GARBAGE, ids=range(len(PLAYED_BY_GARBAGE)))
def test_a_played_by_file_that_is_not_one_names_no_rig(tmp_path, garbage):
    """played_by.json is read as data: anything but harmonicff's own names no rig, so the recordings
    beside it are never read back as this rig's (acquire plays anew, a campaign refuses the round)."""
    from harmonicff.adapters import PLAYED_BY_JSON, played_by, recorded_on

    rig = virtual_adapter(snr_db=30.0)
    (tmp_path / RIG_JSON).write_text("{}")
    mine = {"format": "harmonicff-played-by/1", "rig": rig.identity()}
    (tmp_path / PLAYED_BY_JSON).write_text(json.dumps(mine))
    assert played_by(tmp_path) == rig.identity() and recorded_on(tmp_path, rig)  # the file harmonicff writes
    (tmp_path / PLAYED_BY_JSON).write_bytes(garbage)
    assert played_by(tmp_path) is None and not recorded_on(tmp_path, rig)


@pytest.mark.parametrize("name", ["../../outside", "/etc/x", "a/b/../..", "[x]*?", ".hidden", ""])
def test_a_recipe_name_places_no_folder_outside_the_store(tmp_path, name):
    """A recipe is a user's file: its name is part of the batch and campaign folders' names, and with
    `../..` in it a batch was exported beside the store. Now both folders are one name under the store."""
    from harmonicff.pipeline.campaign import campaign_folder
    from harmonicff.schemas import Campaign

    rec = small("friction")[0].model_copy(update={"name": name})
    store, rig = Store(tmp_path / "store"), virtual_adapter(snr_db=30.0)
    for parent, folder in [
        (store.root / "rig-runs", batch_folder(store, rec, rig)),
        (store.root / "campaigns", campaign_folder(store, rec, Campaign(budget_s=600.0), 1000.0, rig)),
    ]:
        assert folder.parent == parent and folder.resolve().parent == parent.resolve()
        assert "/" not in folder.name and not folder.name.startswith(".")


def test_too_few_recordings_for_a_surrogate_name_the_options_that_record_more(tmp_path):
    """3 signals acquired on the rig, then fit-surrogate: the message said "simulate more signals" for data
    that no simulation made; it names acquire's options too."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    store = str(tmp_path / "s")
    runner = CliRunner()
    p = runner.invoke(app, ["acquire", "--plant", "friction", "--scale", "quick", "--samples", "3", "--store", store])
    assert p.exit_code == 0, p.output
    assert runner.invoke(app, ["spectra", "--store", store]).exit_code == 0
    p = runner.invoke(app, ["fit-surrogate", "--store", store])
    assert p.exit_code == 2 and "only 3 usable samples" in p.output and "acquire --samples" in p.output, p.output


@pytest.mark.parametrize("kind", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_acquire_plays_at_the_rate_it_is_given_and_refuses_one_the_rig_cannot_play(kind, tmp_path):
    """acquire had no --rate (excite has): a rig whose logger runs at another rate than the recipe's record
    rate could not be driven from the command line. And run_acquire cleared the batch folder's recordings
    before the export refused a rate off the period's whole samples."""
    from harmonicff.pipeline.excite import default_rate_hz

    from .conftest import cli

    rec, scale = small(kind)
    store = tmp_path / "s"
    rate = 2 * default_rate_hz(rec)
    cli("acquire", "--plant", kind, "--scale", scale, "--samples", SIGNALS, "--rate", rate, store=store, check=0)
    (imp,) = Store(store).artifacts("import")
    assert imp.manifest["metrics"]["sample_rate_hz"] == rate
    assert imp.manifest["metrics"]["samples_per_period"] == 2 * rec.solver.record_samples_per_period
    (account,) = (store / "rig-runs").glob(f"*/{RIG_JSON}")
    played = account.read_bytes()
    bad = rate + 0.5 * rec.grid.f0_hz  # half a sample per period off
    for how in (["--samples", SIGNALS], ["--budget", "10min"]):  # one batch; a campaign (its rounds sized by it)
        p = cli("acquire", "--plant", kind, "--scale", scale, "--rate", bad, *how, store=store)
        assert p.returncode == 2 and "samples per period" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert account.read_bytes() == played and Store(store).artifacts("import") == [imp]
    assert not (Store(store).root / "campaigns").exists()


def test_a_link_planted_in_a_rig_folder_is_replaced_not_written_through(tmp_path):
    """A rig folder is written by the rig and its user too: a link standing where harmonicff writes
    played_by.json (or a campaign's notes, or excitation.json) is replaced by the file, and the file it
    pointed at keeps every byte (before, played_by.json was written through the link)."""
    from harmonicff.adapters import PLAYED_BY_JSON, play_on, played_by
    from harmonicff.rigfiles import write_text_in

    folder, outside = tmp_path / "batch", tmp_path / "precious.txt"
    folder.mkdir()
    outside.write_text("a user's file\n")
    (folder / PLAYED_BY_JSON).symlink_to(outside)
    silent = CommandAdapter(_command("pass"))  # records nothing: play_on has written its note by then
    with pytest.raises(UserError, match="left no recording.json"):
        play_on(silent, folder)
    assert outside.read_text() == "a user's file\n"
    assert not (folder / PLAYED_BY_JSON).is_symlink() and played_by(folder) == silent.identity()
    (folder / "round.json").symlink_to(outside)
    write_text_in(folder, "round.json", '{"a": 1}')
    assert outside.read_text() == "a user's file\n" and json.loads((folder / "round.json").read_text()) == {"a": 1}
    assert sorted(p.name for p in folder.iterdir()) == sorted([PLAYED_BY_JSON, "round.json", ".rig-command.lock"])


@pytest.mark.slow  # 25 s quiet: two kills and a player left running (test_rig_lock holds the group check itself)
def test_a_player_a_killed_rig_command_started_without_the_lock_is_not_played_beside(tmp_path):
    """The rig script starts its player with Python's subprocess (which closes the inherited lock) and
    harmonicff is killed: the player goes on, holding no lock. The rerun refuses while the command's
    process group has a process (exit 2, naming it; nothing cleared, exported or played), and once the
    player has finished reads its recording back."""
    import time

    from harmonicff.rig_lock import RIG_LOCK

    from .conftest import cli
    from .test_campaign import plays

    player = (
        "import sys, time\nfrom pathlib import Path\nfrom harmonicff.rig_process import main\n"
        "while not (Path(sys.argv[2]) / 'release').exists():\n    time.sleep(0.05)\n"
        "assert main([sys.argv[1], '--snr', '30', '--chains', '16']) == 0\n"
    )
    body = (
        "import subprocess\n"
        f"here = Path({str(tmp_path)!r})\n"
        "if not (here / 'killed').exists():\n"
        "    (here / 'killed').write_text(str(os.getpgrp()))\n"
        f"    p = subprocess.Popen([sys.executable, '-c', {player!r}, str(folder), str(here)],\n"
        "                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\n"
        "    (here / 'player').write_text(str(p.pid))\n"
        "    os.kill(os.getppid(), signal.SIGKILL)\n"
        "    sys.exit(0)\n"
        "play()\n"
    )
    args, store, folder = _acquire_killed_by_its_rig(tmp_path, body)
    pgid, player_pid = int((tmp_path / "killed").read_text()), int((tmp_path / "player").read_text())
    before = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != RIG_LOCK}
    try:
        again = cli(*args, store=store, check=2)
        assert f"ran in process group {pgid}, and a process of that group still runs" in again.stderr
        assert plays(tmp_path) == [folder.name]
        after = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file() and p.name != RIG_LOCK}
        assert after == before
    finally:
        (tmp_path / "release").write_text("")
    deadline = time.monotonic() + 120
    while True:  # the player ends once it has played: its group is then empty
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < deadline, f"the player {player_pid} did not finish"
        time.sleep(0.1)
    done = cli(*args, store=store, check=0)
    assert plays(tmp_path) == [folder.name] and (folder / RIG_JSON).is_file()  # read back, not played again
    assert done.stdout.strip()
