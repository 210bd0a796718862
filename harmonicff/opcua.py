"""OPC UA: harmonicff drives a PLC- or test-bench-controlled rig over OPC UA (asyncua), and the virtual
rig can stand behind an OPC UA server of the same shape.

The rig exposes one object `HarmonicffRig` in namespace `urn:harmonicff:rig` with these variables
(the client writes the first group, the rig the second)::

    SampleRateHz      Double     the rate the rig plays the table at and logs at [Hz]
    SamplesPerPeriod  UInt32     samples in one period of every signal [-]
    Signals           UInt32     rows of the table [-]
    RecordPeriods     UInt32     whole periods to log per signal once it has settled [-]
    WaveformTable     Double[]   one period of u per signal, row after row (Signals x SamplesPerPeriod)
    Command           String     the client writes "start"; the rig clears it when it has played the batch
    BatchId           UInt32     a number the client gives the batch (the last DoneBatchId + 1)

    DoneBatchId       UInt32     the rig sets it to BatchId when that batch is played or has failed
    Status            String     idle | running | done | fault: <what went wrong>
    Progress          Double     share of the batch played [0..1]
    LoggedSamples     UInt32     samples logged per signal (one time base for all) [-]
    LoggedT           Double[]   time of each logged sample from the start of its signal's excitation [s]
    LoggedU, LoggedY  Double[]   the logged input and output, row after row (Signals x LoggedSamples)
    RigSeconds        Double     the batch on the rig's clock: settling, transitions, logging [s]
    PerSignalSeconds  Double[]   the same per signal [s]
    SettledByRig      Boolean    each signal was logged once the rig judged it settled
    SignalSettled     Boolean[]  optional, per signal: False where the rig played it to its allowance
                                 without judging it settled (import then does not use it)
    InputUnit, OutputUnit, Description   String   units of u and y, and the rig's description (JSON)

`OpcUaAdapter` uploads the exported table, sets the rate, triggers, polls Status, and reads the logs back
into the batch folder as recordings.zarr, recording.json and rig.json, so `import` checks them as any
rig's. Everything the server returns is data: sizes, types and numbers are checked before anything is
written, and a rig that stalls past the timeout or reports a fault is a UserError.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from .adapters import RIG_FORMAT, RIG_JSON, RigAdapter, RigRun, check_snr, check_timeout, read_rig_run
from .errors import UserError
from .rigfiles import read_excitation, write_recording_meta, write_text_in

NAMESPACE = "urn:harmonicff:rig"
OBJECT = "HarmonicffRig"
MAX_TABLE_VALUES = 8 * 2**20  # 64 MiB of doubles: under asyncua's 100 MB message limit
POLL_S = 0.05
OPTIONAL = {"SignalSettled"}  # a rig server of the first layout may lack these

# name -> (OPC UA type, written by the client, initial value)
NODES: dict[str, tuple[str, bool, object]] = {
    "SampleRateHz": ("Double", True, 0.0),
    "SamplesPerPeriod": ("UInt32", True, 0),
    "Signals": ("UInt32", True, 0),
    "RecordPeriods": ("UInt32", True, 2),
    "WaveformTable": ("Double", True, [0.0]),
    "Command": ("String", True, ""),
    "BatchId": ("UInt32", True, 0),
    "DoneBatchId": ("UInt32", False, 0),
    "Status": ("String", False, "idle"),
    "Progress": ("Double", False, 0.0),
    "LoggedSamples": ("UInt32", False, 0),
    "LoggedT": ("Double", False, [0.0]),
    "LoggedU": ("Double", False, [0.0]),
    "LoggedY": ("Double", False, [0.0]),
    "RigSeconds": ("Double", False, 0.0),
    "PerSignalSeconds": ("Double", False, [0.0]),
    "SettledByRig": ("Boolean", False, False),
    "SignalSettled": ("Boolean", False, [True]),
    "InputUnit": ("String", False, ""),
    "OutputUnit": ("String", False, ""),
    "Description": ("String", False, "{}"),
}


def _asyncua():
    try:
        import logging

        import asyncua

        # asyncua warns on every connection about the NoSecurity policy and the session timeout it was
        # granted: what a rig on a lab network uses, not news to the user
        logging.getLogger("asyncua").setLevel(logging.ERROR)
    except ImportError:
        raise UserError(
            "the OPC UA adapter needs asyncua: pip install 'harmonicff[opcua]' (or pip install asyncua)"
        ) from None
    return asyncua


def _variant(ua, name: str, value):
    kind = getattr(ua.VariantType, NODES[name][0])
    return ua.Variant(value, kind)


def check_endpoint(endpoint: str) -> None:
    """UserError unless `endpoint` is opc.tcp://HOST:PORT[/path] with a port 1..65535: asyncua raises a
    bare ValueError for a missing host or a port out of range or not a number, and only once it connects."""
    bad = f"--endpoint {endpoint!r}: give an OPC UA endpoint, opc.tcp://HOST:PORT"
    if not endpoint.startswith("opc.tcp://"):
        raise UserError(bad)
    try:
        url = urlsplit(endpoint)
        port = url.port
    except ValueError as exc:  # "Port out of range", "Port could not be cast", "Invalid IPv6 URL"
        raise UserError(f"{bad} ({exc})") from None
    if not url.hostname or port is None or not 1 <= port <= 65535:
        raise UserError(f"{bad} (a host and a port 1..65535)")


class OpcUaAdapter(RigAdapter):
    """A rig behind an OPC UA server with the `HarmonicffRig` object (module docstring).

    Parameters
    ----------
    endpoint : opc.tcp://HOST:PORT[/path]
    timeout_s : wall seconds the rig may take for a batch before it is an error [s]
    connect_timeout_s : seconds one request may take [s]
    """

    name = "opcua"

    def __init__(self, endpoint: str, timeout_s: float = 3600.0, connect_timeout_s: float = 10.0):
        check_endpoint(endpoint)
        check_timeout(timeout_s)
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s

    def identity(self) -> dict:
        return {"adapter": self.name, "endpoint": self.endpoint}

    def check_reachable(self) -> None:
        async def look() -> None:
            async with _asyncua().Client(self.endpoint, timeout=self.connect_timeout_s) as client:
                await _nodes(client, self.endpoint)  # the rig's object and variables, not just a server

        self._talk(look(), "nothing was played")

    def _talk(self, session, outcome: str):
        """Run one asyncua session with the rig; a server that refuses or does not answer is a UserError
        saying `outcome` (what was not done)."""
        try:
            return asyncio.run(session)
        except (OSError, TimeoutError) as exc:
            raise UserError(
                f"OPC UA rig at {self.endpoint}: {type(exc).__name__}: {exc or 'no answer'}; {outcome}. "
                f"Is the server running and reachable?"
            ) from None

    def play(self, folder: Path) -> RigRun:
        from .rig_process import exported_inputs, logging_plan

        meta = read_excitation(folder)
        if meta is None:
            raise UserError(f"{folder} has no excitation.json: nothing to upload to the rig")
        table = exported_inputs(folder)
        rate_hz, logged = logging_plan(meta, None)
        if table.size > MAX_TABLE_VALUES:
            raise UserError(
                f"the batch holds {table.size} samples, more than one OPC UA upload carries ({MAX_TABLE_VALUES}): "
                f"play it in smaller batches"
            )
        t0 = time.monotonic()
        logs = self._talk(self._play(table, rate_hz, logged), "nothing was imported")
        write_logs(folder, logs, self.endpoint)
        return read_rig_run(folder, self.name, time.monotonic() - t0)

    async def _play(self, table: np.ndarray, rate_hz: float, logged: int) -> dict:
        asyncua = _asyncua()
        ua = asyncua.ua
        async with asyncua.Client(self.endpoint, timeout=self.connect_timeout_s) as client:
            nodes = await _nodes(client, self.endpoint)
            if str(await nodes["Status"].read_value()) == "running":  # before a value of this batch is written
                raise UserError(
                    f"the OPC UA rig at {self.endpoint} reports 'running': a batch is still playing on it (one an "
                    "earlier, killed harmonicff started, or another client's). Nothing was uploaded: two batches "
                    "must not drive one rig. Let it finish or stop it on the rig, then rerun"
                )
            batch = (int(await nodes["DoneBatchId"].read_value()) + 1) % 2**32
            for name, value in (
                ("SampleRateHz", rate_hz),
                ("SamplesPerPeriod", int(table.shape[1])),
                ("Signals", int(table.shape[0])),
                ("RecordPeriods", logged),
                ("WaveformTable", table.ravel().tolist()),
                ("BatchId", batch),
                ("Command", "start"),
            ):
                await nodes[name].write_value(_variant(ua, name, value))
            deadline = time.monotonic() + self.timeout_s
            status = ""
            while time.monotonic() < deadline:
                # DoneBatchId first: the rig writes Status before it, so a status read after a finished
                # batch is that batch's, never the one from before it ended
                done = int(await nodes["DoneBatchId"].read_value()) == batch
                status = str(await nodes["Status"].read_value())
                if done:
                    if status != "done":
                        raise UserError(f"the OPC UA rig at {self.endpoint} reports {status!r}; nothing was imported")
                    break
                await asyncio.sleep(POLL_S)
            else:
                raise UserError(
                    f"the OPC UA rig at {self.endpoint} did not finish within {self.timeout_s:g} s (status "
                    f"{status!r}); nothing was imported: raise --timeout or check the rig"
                )
            return {name: await node.read_value() for name, node in nodes.items() if not NODES[name][1]} | {
                "Signals": int(table.shape[0])
            }


async def _nodes(client, endpoint: str) -> dict:
    try:
        idx = await client.get_namespace_index(NAMESPACE)
    except ValueError:
        raise UserError(f"{endpoint} has no namespace {NAMESPACE!r}: it is not a harmonicff rig server") from None
    out = {}
    for name in NODES:
        try:
            out[name] = await client.nodes.objects.get_child([f"{idx}:{OBJECT}", f"{idx}:{name}"])
        except Exception:  # asyncua raises BadNoMatch and friends
            if name in OPTIONAL:
                continue
            raise UserError(
                f"{endpoint}: {OBJECT} has no variable {name!r}; see harmonicff.opcua for the layout"
            ) from None
    return out


def _numbers(logs: dict, name: str, size: int | None, endpoint: str) -> np.ndarray:
    """A logged array as float64, checked: a list of finite-or-NaN numbers of the expected size."""
    raw = logs.get(name)
    if not isinstance(raw, list | tuple) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in raw
    ):
        raise UserError(f"the OPC UA rig at {endpoint} returned {name} that is not a list of numbers")
    a = np.asarray(raw, dtype=np.float64)
    if size is not None and a.size != size:
        raise UserError(f"the OPC UA rig at {endpoint} returned {a.size} values of {name}, expected {size}")
    return a


def _unsettled(logs: dict, signals: int, endpoint: str) -> list[int]:
    """The signals SignalSettled says the rig did not judge settled (none where the rig lacks the node)."""
    if "SignalSettled" not in logs:
        return []
    flags = logs["SignalSettled"]
    if not isinstance(flags, list | tuple) or len(flags) != signals or not all(isinstance(f, bool) for f in flags):
        raise UserError(
            f"the OPC UA rig at {endpoint} returned SignalSettled that is not {signals} booleans, one per signal"
        )
    return [i for i, f in enumerate(flags) if not f]


def write_logs(folder: Path, logs: dict, endpoint: str) -> None:
    """The rig's logs as the recording files `import` reads, and rig.json; UserError for anything malformed."""
    import zarr

    s = logs["Signals"]
    m = logs.get("LoggedSamples")
    if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= MAX_TABLE_VALUES // max(1, s):
        raise UserError(f"the OPC UA rig at {endpoint} returned LoggedSamples {m!r:.40}: not a usable record length")
    t = _numbers(logs, "LoggedT", m, endpoint)
    u = _numbers(logs, "LoggedU", s * m, endpoint).reshape(s, m)
    y = _numbers(logs, "LoggedY", s * m, endpoint).reshape(s, m)
    per = _numbers(logs, "PerSignalSeconds", s, endpoint)
    seconds = logs.get("RigSeconds")
    if not isinstance(seconds, int | float) or not (math.isfinite(seconds) and seconds >= 0):
        raise UserError(f"the OPC UA rig at {endpoint} returned RigSeconds {seconds!r:.40}")
    if not np.isfinite(t).all() or not np.isfinite(per).all() or (per < 0).any():
        raise UserError(f"the OPC UA rig at {endpoint} returned non-finite times")
    dt = np.diff(t)
    if m < 2 or (dt <= 0).any():
        raise UserError(f"the OPC UA rig at {endpoint} returned LoggedT that does not increase")
    try:
        desc = json.loads(str(logs.get("Description", "{}")))
    except json.JSONDecodeError:
        desc = None
    if not isinstance(desc, dict):
        raise UserError(f"the OPC UA rig at {endpoint} returned a Description that is not a JSON object")
    g = zarr.open_group(str(folder / "recordings.zarr"), mode="w")
    for name, data in (("u", u), ("y", y)):
        g.create_array(name, shape=data.shape, dtype="float64", chunks=(min(4096, s), m))[:] = data
    g.create_array("t_s", shape=(m,), dtype="float64")[:] = t
    rate = 1.0 / float(np.median(dt))
    write_recording_meta(
        folder, rate, str(logs.get("InputUnit", "")), str(logs.get("OutputUnit", "")),
        settled_by_rig=bool(logs.get("SettledByRig", False)), unsettled=_unsettled(logs, s, endpoint),
    )  # fmt: skip
    run = {
        "format": RIG_FORMAT,
        "rig_seconds": float(seconds),
        "signals": s,
        "per_signal_s": per.tolist(),
        "rig": {**desc, "endpoint": endpoint},
    }
    write_text_in(folder, RIG_JSON, json.dumps(run, indent=2))


# ------------------------------------------------------------------------------------------- server
Player = Callable[[np.ndarray, float, int], dict]


async def serve(
    player: Player, host: str = "127.0.0.1", port: int = 4840, ready: Callable[[str], None] | None = None
) -> None:
    """An OPC UA server with the `HarmonicffRig` object whose batches `player(table, rate_hz,
    record_periods)` plays (in a worker thread, so status polls are answered meanwhile). It returns the
    rig's outputs as a dict of the second group's names. Runs until cancelled."""
    asyncua = _asyncua()
    ua = asyncua.ua
    server = asyncua.Server()
    await server.init()
    endpoint = f"opc.tcp://{host}:{port}"
    server.set_endpoint(endpoint)
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    idx = await server.register_namespace(NAMESPACE)
    obj = await server.nodes.objects.add_object(idx, OBJECT)
    nodes = {}
    for name, (_kind, written, value) in NODES.items():
        nodes[name] = await obj.add_variable(idx, name, _variant(ua, name, value))
        if written:
            await nodes[name].set_writable()
    async with server:
        if ready:
            ready(endpoint)
        while True:
            await asyncio.sleep(POLL_S)
            if await nodes["Command"].read_value() != "start":
                continue
            await nodes["Status"].write_value(_variant(ua, "Status", "running"))
            await nodes["Progress"].write_value(_variant(ua, "Progress", 0.0))
            try:
                s = int(await nodes["Signals"].read_value())
                n = int(await nodes["SamplesPerPeriod"].read_value())
                flat = np.asarray(await nodes["WaveformTable"].read_value(), dtype=np.float64)
                if s < 1 or n < 1 or flat.size != s * n:
                    raise UserError(f"WaveformTable holds {flat.size} values, not Signals x SamplesPerPeriod = {s}x{n}")
                rate = float(await nodes["SampleRateHz"].read_value())
                periods = int(await nodes["RecordPeriods"].read_value())
                out = await asyncio.to_thread(player, flat.reshape(s, n), rate, periods)
                out.setdefault("SignalSettled", [True] * s)  # a player that does not say: as the first layout
                for name, value in out.items():
                    await nodes[name].write_value(_variant(ua, name, value))
                status = "done"
            except UserError as exc:
                status = f"fault: {exc}"
            await nodes["Progress"].write_value(_variant(ua, "Progress", 1.0))
            await nodes["Status"].write_value(_variant(ua, "Status", status))
            await nodes["Command"].write_value(_variant(ua, "Command", ""))
            done = _variant(ua, "DoneBatchId", int(await nodes["BatchId"].read_value()))
            await nodes["DoneBatchId"].write_value(done)


def virtual_player(recipe, *, snr_db: float | None = 30.0, seed: int = 0, chains: int | str | None = "auto") -> Player:
    """The virtual rig (rig_process.play_folder on `recipe`'s plant) as an OPC UA server's player."""
    import tempfile

    import zarr

    from .pipeline.excite import export_features, feature_table
    from .rig_process import play_folder
    from .spectral import analyse

    grid = recipe.grid

    def play(table: np.ndarray, rate_hz: float, record_periods: int) -> dict:
        if not (math.isfinite(rate_hz) and rate_hz > 0) or abs(table.shape[1] / rate_hz - grid.period_s) > 1e-9:
            raise UserError(
                f"{table.shape[1]} samples at {rate_hz:g} Hz are not one period of this rig's {grid.period_s:g} s"
            )
        feats = analyse(table, grid.harmonics, 1)
        with tempfile.TemporaryDirectory(prefix="harmonicff-opcua-") as tmp:
            folder = Path(tmp)
            export_features(
                recipe, folder, feats, feature_table(feats, grid.bins), rate_hz=rate_hz, fmt="zarr",
                record_periods=record_periods, note="uploaded over OPC UA", u_period=table,
            )  # fmt: skip
            run = play_folder(folder, snr_db=snr_db, seed=seed, chains=chains)
            g = zarr.open_group(str(folder / "recordings.zarr"), mode="r")
            u, y, t = g["u"][:], g["y"][:], g["t_s"][:]
            units = json.loads((folder / "recording.json").read_text())
        unsettled = set(units.get("unsettled", []))
        return {
            "LoggedSamples": int(t.size),
            "LoggedT": t.tolist(),
            "LoggedU": u.ravel().tolist(),
            "LoggedY": y.ravel().tolist(),
            "RigSeconds": float(run["rig_seconds"]),
            "PerSignalSeconds": [float(x) for x in run["per_signal_s"]],
            "SettledByRig": bool(chains),
            "SignalSettled": [i not in unsettled for i in range(len(feats))],
            "InputUnit": str(units["input_unit"]),
            "OutputUnit": str(units["output_unit"]),
            "Description": json.dumps({**run["rig"], "name": "harmonicff virtual rig behind OPC UA"}),
        }

    return play


def _port(text: str) -> int:
    """A TCP port to listen on (argparse type): 1..65535; 0, an OS-chosen one, could not be printed as
    the endpoint to connect to."""
    import argparse

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a TCP port: give 1..65535")
    return port


def main(argv: list[str] | None = None) -> int:
    """`python -m harmonicff.opcua --plant friction [--scale quick] [--port 4840] [--snr 30]`: the virtual
    rig behind an OPC UA server on 127.0.0.1 (prints its endpoint when it listens)."""
    import argparse
    import logging
    import sys

    from .recipes import load_recipe, plant_params, with_plant_overrides

    ap = argparse.ArgumentParser(description="the harmonicff virtual rig behind an OPC UA server")
    ap.add_argument("--plant", required=True, help="case study or recipe file the rig's plant comes from")
    ap.add_argument("--scale", default=None)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=_port, default=4840, help="TCP port to listen on, 1..65535")
    ap.add_argument("--snr", type=float, default=30.0, help="white noise on y [dB]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant-param", action="append", default=[], help="NAME=VALUE: the rig's plant differs")
    a = ap.parse_args(argv)
    try:
        check_snr(a.snr)
        # asyncua logs a failed start as a traceback before it raises; the error below says it in one line
        logging.getLogger("asyncua.server.server").setLevel(logging.CRITICAL)
        recipe = with_plant_overrides(load_recipe(a.plant, a.scale, {})[0], plant_params(a.plant_param))
        player = virtual_player(recipe, snr_db=a.snr, seed=a.seed)
        try:
            asyncio.run(serve(player, a.host, a.port, ready=lambda e: print(f"listening on {e}", flush=True)))
        except OSError as exc:  # the port is taken, the host is not this machine's or cannot be resolved
            raise UserError(
                f"cannot listen on opc.tcp://{a.host}:{a.port} ({exc.strerror or exc}): choose another --port, "
                "or a --host that names this machine"
            ) from None
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
