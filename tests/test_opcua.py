"""The OPC UA adapter against servers on 127.0.0.1: the virtual rig behind one (its own process, started
and stopped here), and hostile ones that lie, fault or stall. What comes back over the wire is data: a
server that returns the wrong sizes, times that do not increase, a fault or nothing in time is an error
naming the rig, and nothing is imported."""

import asyncio
import json
import math
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest

pytest.importorskip("asyncua")

from harmonicff.adapters import virtual_adapter  # noqa: E402
from harmonicff.errors import UserError  # noqa: E402
from harmonicff.opcua import OpcUaAdapter, serve  # noqa: E402
from harmonicff.pipeline.acquire import run_acquire  # noqa: E402
from harmonicff.pipeline.common import open_zarr  # noqa: E402
from harmonicff.pipeline.excite import run_excite  # noqa: E402
from harmonicff.recipes import load_recipe  # noqa: E402
from harmonicff.store import Store  # noqa: E402

SIGNALS = 24


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def virtual_rig_server():
    """`python -m harmonicff.opcua`: the friction quick plant behind an OPC UA server, in its own process."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "harmonicff.opcua", "--plant", "friction", "--scale", "quick", "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        line = proc.stdout.readline()  # the server prints its endpoint once it listens
        assert line.startswith("listening on "), line
        yield line.split()[-1]
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def small():
    return load_recipe("friction", "quick", {"excitation": {"samples": SIGNALS}})


def test_the_virtual_rig_over_opc_ua_records_what_it_records_as_a_command(virtual_rig_server, tmp_path):
    """The same batch through OPC UA (table uploaded, logs read back) and through the command adapter:
    the same recordings (one noise seed, one rig) to round-off, the same rig seconds, and the manifest
    names the adapter and the endpoint."""
    rec, scale = small()
    over_ua = run_acquire(rec, Store(tmp_path / "ua"), OpcUaAdapter(virtual_rig_server, timeout_s=120), scale=scale)
    as_cmd = run_acquire(rec, Store(tmp_path / "cmd"), virtual_adapter(snr_db=30.0, chains=16), scale=scale)
    a, b = open_zarr(over_ua.artifact), open_zarr(as_cmd.artifact)
    assert np.abs(a["y"][:] - b["y"][:]).max() < 1e-9 and np.abs(a["u"][:] - b["u"][:]).max() < 1e-12
    rig = over_ua.artifact.manifest["rig"]
    assert rig["adapter"] == "opcua" and rig["description"]["endpoint"] == virtual_rig_server
    assert rig["rig_seconds"] == as_cmd.artifact.manifest["rig"]["rig_seconds"] and rig["signals"] == SIGNALS
    assert over_ua.metrics.usable == SIGNALS and over_ua.metrics.snr_db_y_median == pytest.approx(30.0, abs=1.0)


@pytest.mark.slow  # 20 s; the adapter's round trip and its hostile servers are in the default run
def test_a_campaign_runs_over_opc_ua_from_the_cli(virtual_rig_server, tmp_path):
    from typer.testing import CliRunner

    from harmonicff.cli import app

    store = tmp_path / "store"
    args = ["acquire", "--plant", "friction", "--scale", "quick", "--rig", "opcua", "--endpoint", virtual_rig_server]
    r = CliRunner().invoke(app, [*args, "--budget", "500s", "--rounds", "1", "--quiet", "--store", str(store)])
    assert r.exit_code == 0, r.output
    mans = [json.loads(p.read_text()) for p in (store / "campaign").glob("*/manifest.json")]
    man = max(mans, key=lambda m: m["metrics"]["rounds"])  # one campaign artifact per round
    assert len(mans) == man["metrics"]["rounds"] >= 2 and 0 < man["metrics"]["rig_seconds"] <= 500
    assert man["rig"]["adapter"] == "opcua" and man["rig"]["description"]["endpoint"] == virtual_rig_server


@contextmanager
def server_in_thread(player):
    """A harmonicff-shaped OPC UA server whose player is the test's, in a thread of this process."""
    port = free_port()
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    task = {}

    def run():
        asyncio.set_event_loop(loop)
        task["t"] = loop.create_task(serve(player, "127.0.0.1", port, ready=lambda _e: ready.set()))
        try:
            loop.run_until_complete(task["t"])
        except asyncio.CancelledError:
            pass

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert ready.wait(30), "the test server did not start"
    try:
        yield f"opc.tcp://127.0.0.1:{port}"
    finally:
        loop.call_soon_threadsafe(task["t"].cancel)
        th.join(5)


def honest(table, rate_hz, periods):
    s, n = table.shape
    m = periods * n
    t = np.arange(m) / rate_hz
    return {
        "LoggedSamples": m,
        "LoggedT": t.tolist(),
        "LoggedU": np.tile(table, periods).ravel().tolist(),
        "LoggedY": (0.5 * np.tile(table, periods)).ravel().tolist(),
        "RigSeconds": 3.0 * s,
        "PerSignalSeconds": [3.0] * s,
        "SettledByRig": True,
        "InputUnit": "V",
        "OutputUnit": "rad",
        "Description": json.dumps({"name": "test bench"}),
    }


def lying(**change):
    def play(table, rate_hz, periods):
        out = honest(table, rate_hz, periods)
        for k, v in change.items():
            out[k] = v(out) if callable(v) else v
        return out

    return play


def faulting(table, rate_hz, periods):
    raise UserError("hydraulic pressure low")


def stalling(table, rate_hz, periods):
    time.sleep(4)
    return honest(table, rate_hz, periods)


@pytest.mark.parametrize(
    ("player", "message"),
    [
        (lying(LoggedU=lambda o: o["LoggedU"][:-1]), "values of LoggedU, expected"),
        (lying(LoggedT=lambda o: o["LoggedT"][::-1]), "LoggedT that does not increase"),
        (lying(LoggedSamples=0), "LoggedSamples 0"),
        (lying(RigSeconds=math.nan), "RigSeconds nan"),
        (lying(PerSignalSeconds=lambda o: [-1.0] * len(o["PerSignalSeconds"])), "non-finite times"),
        (lying(PerSignalSeconds=[1.0]), "values of PerSignalSeconds"),
        (lying(Description="not json {"), "Description that is not a JSON object"),
        (lying(SignalSettled=[False]), "SignalSettled that is not 24 booleans"),
        (faulting, "reports 'fault: hydraulic pressure low'"),
        (stalling, "did not finish within 1 s"),
    ],
    ids=[
        "short-u",
        "time-backwards",
        "no-samples",
        "nan-seconds",
        "negative-seconds",
        "few-seconds",
        "description",
        "settled-flags",
        "fault",
        "stall",
    ],  # fmt: skip
)
def test_an_opc_ua_rig_that_lies_faults_or_stalls_is_an_error_and_nothing_is_imported(tmp_path, player, message):
    rec, scale = small()
    store = Store(tmp_path / "store")
    with server_in_thread(player) as endpoint:
        with pytest.raises(UserError, match=message):
            run_acquire(rec, store, OpcUaAdapter(endpoint, timeout_s=1 if player is stalling else 30), scale=scale)
    assert store.artifacts() == []
    assert not list((tmp_path / "store").rglob("rig.json"))  # no account of a batch that was not delivered


def test_a_batch_is_not_uploaded_while_the_rig_still_plays_another(tmp_path):
    """A rerun after a killed harmonicff (or a second client) found the rig running the batch it had
    started and uploaded its own table over it and triggered it. Now it is refused before anything is
    written, and the batch that plays finishes as it was uploaded."""
    import threading

    rec, scale = small()

    def slow(table, rate_hz, periods):
        time.sleep(6)
        return honest(table, rate_hz, periods)

    first: dict = {}
    with server_in_thread(slow) as endpoint:

        def play_first():
            first["res"] = run_acquire(rec, Store(tmp_path / "a"), OpcUaAdapter(endpoint, timeout_s=60), scale=scale)

        th = threading.Thread(target=play_first)
        th.start()
        time.sleep(3)  # the first batch uploaded and running
        with pytest.raises(UserError, match="reports 'running': a batch is still playing on it.*Nothing was uploaded"):
            run_acquire(rec, Store(tmp_path / "b"), OpcUaAdapter(endpoint, timeout_s=60), scale=scale)
        th.join(60)
    art = first["res"].artifact
    assert np.allclose(open_zarr(art)["y"][:], 0.5 * open_zarr(art)["u"][:], atol=1e-12)  # its own table, whole
    assert Store(tmp_path / "b").artifacts() == []


def test_the_honest_test_server_is_imported(tmp_path):
    """The hostile cases above differ from this one only in what they change: this one is imported."""
    rec, scale = small()
    with server_in_thread(honest) as endpoint:
        res = run_acquire(rec, Store(tmp_path / "s"), OpcUaAdapter(endpoint, timeout_s=30), scale=scale)
    assert (
        res.metrics.rig_seconds == 3.0 * SIGNALS and res.artifact.manifest["rig"]["description"]["name"] == "test bench"
    )
    y = open_zarr(res.artifact)["y"][:]
    assert np.allclose(y, 0.5 * open_zarr(res.artifact)["u"][:], atol=1e-12)  # the rows arrived in order


def test_an_endpoint_with_nothing_behind_it_or_not_a_rig_is_an_error(tmp_path):
    rec, scale = small()
    folder = tmp_path / "batch"
    run_excite(rec, folder, scale=scale, fmt="zarr")
    with pytest.raises(UserError, match="OPC UA rig at .*Is the server running"):
        OpcUaAdapter(f"opc.tcp://127.0.0.1:{free_port()}", connect_timeout_s=2).play(folder)
    with pytest.raises(UserError, match="give an OPC UA endpoint"):
        OpcUaAdapter("http://127.0.0.1:4840")


@pytest.mark.parametrize(
    ("endpoint", "detail"),
    [
        ("opc.tcp://", "a host and a port"),
        ("opc.tcp://127.0.0.1", "a host and a port"),
        ("opc.tcp://127.0.0.1:0", "a host and a port"),
        ("opc.tcp://127.0.0.1:99999", "Port out of range"),
        ("opc.tcp://127.0.0.1:abc", "Port could not be cast"),
        ("opc.tcp://[::1", "Invalid IPv6 URL"),
    ],
)
def test_an_endpoint_that_is_no_address_is_refused_before_the_store_is_touched(tmp_path, endpoint, detail):
    """asyncua's ValueErrors for these were tracebacks (exit 1) after acquire had opened the store."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    with pytest.raises(UserError, match="give an OPC UA endpoint"):
        OpcUaAdapter(endpoint)
    args = ["acquire", "--plant", "friction", "--scale", "quick", "--rig", "opcua", "--endpoint", endpoint]
    p = CliRunner().invoke(app, [*args, "--store", str(tmp_path / "s")])
    assert p.exit_code == 2 and detail in p.output and "Traceback" not in p.output, p.output
    assert not (tmp_path / "s").exists()


def test_signals_an_opc_ua_rig_did_not_see_settle_are_not_used(tmp_path):
    """SignalSettled False for a signal: recording.json names it unsettled and import leaves it out."""
    rec, scale = small()
    flags = lying(SignalSettled=lambda o: [i % 5 != 2 for i in range(SIGNALS)])
    with server_in_thread(flags) as endpoint:
        res = run_acquire(rec, Store(tmp_path / "s"), OpcUaAdapter(endpoint, timeout_s=30), scale=scale)
    unsettled = [i for i in range(SIGNALS) if i % 5 == 2]
    assert res.metrics.rig_unsettled == len(unsettled) and res.metrics.usable == SIGNALS - len(unsettled)
    assert np.flatnonzero(~open_zarr(res.artifact)["converged"][:]).tolist() == unsettled


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--port", "99999"], "99999 is not a TCP port: give 1..65535"),
        (["--port", "0"], "0 is not a TCP port"),  # an OS-chosen port: the endpoint printed would be :0
        (["--snr", "nan"], "--snr must be a finite number of dB"),
        # the same path as a taken port (OSError on listening), 5 s of server start-up: slow
        pytest.param(["--host", "no-such-host.invalid"], "cannot listen on opc.tcp://", marks=pytest.mark.slow),
        (["--port", "TAKEN"], "address already in use"),
        # --plant (the last one given) takes a recipe file's path: the message named --recipe, which it lacks
        (["--plant", "frcition"], "give the path of its recipe TOML file (here, or as --recipe"),
    ],
)
def test_the_virtual_rig_server_refuses_what_it_cannot_serve(args, message, capsys):
    """`python -m harmonicff.opcua` (its `main`) with a port out of range, a NaN noise level, an unknown
    host or a port another process holds: exit 2 and a message naming it (they were tracebacks, or a
    server on :0)."""
    from harmonicff.opcua import main

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        args = [str(holder.getsockname()[1]) if a == "TAKEN" else a for a in args]
        if "--port" not in args:
            args += ["--port", str(free_port())]
        try:
            code = main(["--plant", "friction", "--scale", "quick", *args])
        except SystemExit as exc:  # argparse refuses an argument so
            code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err, err
