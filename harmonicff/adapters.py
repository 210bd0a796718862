"""Rig adapters: how harmonicff has a rig play a batch of periodic inputs and gets the recordings back.

A batch is an excitation folder as `excite --export` writes it (excitation.json, design.csv, the
signals). An adapter has the rig play it and leaves in the same folder what a data logger writes
(recording.json and recordings/ or recordings.zarr, read by `import` with all its checks) and
`rig.json`: how many seconds of rig time the batch took, and the rig's own description. harmonicff
never trusts either file: both are read as data, size-limited and validated. Before a rig plays a folder,
harmonicff writes there which rig plays it (`played_by.json`): recordings are read back instead of played
again only by the same rig, so another rig, or the virtual rig at another --snr, never passes off
recordings it did not make as its own.

- `CommandAdapter` runs the user's command (a dSPACE, LabVIEW, Simulink Real-Time or Python-DAQ
  script) with the folder as argument and waits for it, with a timeout.
- The virtual rig is such a command: `python -m harmonicff.rig_process FOLDER ...` runs the physics
  model behind a data logger in a separate process with its own clock (`virtual_adapter`).
"""

from __future__ import annotations

import abc
import contextlib
import hashlib
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .errors import UserError
from .rig_lock import claim_folder, note_holder
from .rigfiles import RECORDING_JSON, read_json_object, write_text_in
from .store import canonical_json

RIG_JSON = "rig.json"
RIG_FORMAT = "harmonicff-rig-run/1"
PLAYED_BY_JSON = "played_by.json"
PLAYED_BY_FORMAT = "harmonicff-played-by/1"
RECORDING_FILES = (RIG_JSON, RECORDING_JSON, "recordings.zarr", "recordings")  # what a rig leaves in a folder
MAX_RECORD_PERIODS = 1000  # periods a rig logs per signal; more is not a recording plan


@dataclass(frozen=True)
class RigRun:
    """What playing a batch cost and on what: rig seconds (the rig's clock: settling, transitions and
    recording), the adapter, the rig's description, and the seconds the adapter waited for it."""

    adapter: str
    rig_seconds: float
    signals: int
    description: dict = field(default_factory=dict)
    wall_seconds: float = 0.0
    per_signal_s: tuple[float, ...] = ()

    def manifest(self) -> dict:
        """The run as the import artifact's manifest records it."""
        out = {
            "adapter": self.adapter,
            "rig_seconds": self.rig_seconds,
            "signals": self.signals,
            "description": self.description,
            "wall_seconds": self.wall_seconds,
        }
        if self.per_signal_s:
            s = sorted(self.per_signal_s)
            out["per_signal_s"] = {"min": s[0], "median": s[len(s) // 2], "max": s[-1]}
        return out


class RigAdapter(abc.ABC):
    """A rig harmonicff drives."""

    name: str = ""

    @abc.abstractmethod
    def play(self, folder: Path) -> RigRun:
        """Play the excitation in `folder` and leave its recordings and rig.json there."""

    @abc.abstractmethod
    def identity(self) -> dict:
        """What names this rig in a key (a refine on it depends on its measurements)."""

    def check_reachable(self) -> None:  # noqa: B027 (a rig with nothing to check passes: not abstract)
        """UserError now if the rig cannot be reached, before the computing a first play waits for (a
        campaign's prior takes minutes); a rig with nothing to check passes."""

    @contextlib.contextmanager
    def claim(self, folder: Path) -> Iterator[None]:
        """Hold `folder` while it is cleared and played (`play_on`). A rig whose play can outlive
        harmonicff (a command in its own process group) refuses here a folder something still plays;
        a rig without such plays holds nothing."""
        yield


MAX_TIMEOUT_S = 366 * 86400.0  # a year: longer than any rig batch, and within what the OS can wait for


def check_timeout(timeout_s: float) -> float:
    """`timeout_s` [s] if a rig can be waited for that long, else a UserError naming --timeout."""
    if not (math.isfinite(timeout_s) and 0 < timeout_s <= MAX_TIMEOUT_S):
        raise UserError(
            f"--timeout must be a finite number of seconds > 0 and at most {MAX_TIMEOUT_S:g} (a year), "
            f"got {timeout_s:g}"
        )
    return float(timeout_s)


class CommandAdapter(RigAdapter):
    """Runs `command` (a string; `{folder}` is replaced by the folder, else the folder is appended) and
    waits at most `timeout_s` for it. A nonzero exit, a timeout or missing recordings is a UserError
    with the command's last words; nothing is retried."""

    name = "command"

    def __init__(self, command: str, timeout_s: float = 3600.0):
        if not command.strip():
            raise UserError("--rig-command is empty: give the command that plays a folder on your rig")
        check_timeout(timeout_s)
        try:
            self.argv = shlex.split(command)
        except ValueError as exc:
            raise UserError(f"--rig-command {command!r}: cannot be split into arguments ({exc})") from None
        self.command = command
        self.timeout_s = timeout_s
        self._claimed: Path | None = None  # the folder claimed for a play, and its lock (rig_lock), which
        self._held: int | None = None  # the command inherits

    def identity(self) -> dict:
        return {"adapter": self.name, "command": self.command}

    def check_reachable(self) -> None:
        program = self.argv[0] if self.argv else ""
        if "{folder}" not in program and shutil.which(program) is None:
            raise UserError(
                f"--rig-command {self.command!r}: {program!r} is not a program on PATH or an executable file; "
                f"nothing was played: fix the command"
            )

    @contextlib.contextmanager
    def claim(self, folder: Path) -> Iterator[None]:
        with claim_folder(folder) as fd:
            self._held, self._claimed = fd, folder.resolve()
            try:
                yield
            finally:
                self._held, self._claimed = None, None

    def arguments(self, folder: Path) -> list[str]:
        if any("{folder}" in a for a in self.argv):
            return [a.replace("{folder}", str(folder)) for a in self.argv]
        return [*self.argv, str(folder)]

    def play(self, folder: Path) -> RigRun:
        if self._claimed != folder.resolve():  # called directly, not through play_on: claim it for this play
            with self.claim(folder):
                return self.play(folder)
        argv = self.arguments(folder)
        t0 = time.monotonic()
        try:
            done = run_rig_command(argv, self.timeout_s, hold=self._held)
        except FileNotFoundError:
            raise UserError(f"rig command {argv[0]!r} not found: give its full path, or put it on PATH") from None
        except OSError as exc:  # not executable, a folder, not a program the OS can run: nothing was played
            raise UserError(
                f"rig command {argv[0]!r} could not be started ({exc.strerror}); nothing was played: give a program "
                "you can run, e.g. a script with a #! line and its executable bit set"
            ) from None
        except subprocess.TimeoutExpired:
            raise UserError(
                f"rig command {self.command!r} did not finish within {self.timeout_s:g} s: it was stopped, "
                f"nothing was imported; raise --timeout or check the rig"
            ) from None
        wall = time.monotonic() - t0
        if done.returncode != 0:
            tail = (done.stderr or done.stdout or "").strip().splitlines()[-5:]
            raise UserError(
                f"rig command {self.command!r} failed with exit code {done.returncode}; nothing was imported. "
                f"Its last words: {' | '.join(tail) or '(none)'}"
            )
        return read_rig_run(folder, self.name, wall)


STOP_GRACE_S = 5.0  # how long a rig command stopped by harmonicff has to stop its rig before it is killed


def run_rig_command(argv: list[str], timeout_s: float, hold: int | None = None) -> subprocess.CompletedProcess:
    """Run a rig command in a process group of its own and wait at most `timeout_s` for it.

    A timeout, a Ctrl-C or any other end of harmonicff's wait stops the whole group, not only the
    command: a rig script's own children (the DAQ process a shell script starts) would otherwise go on
    playing the rig and writing into the folder after harmonicff has reported the batch as failed. They
    get SIGTERM (SIGINT for a Ctrl-C, as the terminal would have sent them), `STOP_GRACE_S` to stop the
    rig, then SIGKILL. Raises subprocess.TimeoutExpired after stopping them.

    `hold`, a folder's rig lock (`rig_lock.claim_folder`), is inherited by the command: held while any
    of its processes lives, so a rerun after harmonicff was killed does not play the folder beside it."""
    group = os.name == "posix"
    options = {"process_group": 0} if group else {}
    if hold is not None:
        options["pass_fds"] = (hold,)
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **options)
    if hold is not None:
        note_holder(hold, proc.pid, argv)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except BaseException as exc:
        _stop(proc, group, signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM)
        raise
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def _stop(proc: subprocess.Popen, group: bool, first: int) -> None:
    """`first` to the command's process group, then SIGKILL to what is left of it after the grace time
    (without process groups, outside POSIX: the command alone, then terminated)."""

    def send(sig: int) -> bool:
        """Whether the group was there to take `sig` (0: only ask)."""
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):  # the group has ended
            return False
        return True

    if group:
        send(first)
    else:
        proc.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    while time.monotonic() < deadline and (proc.poll() is None or (group and send(0))):  # poll reaps the command
        time.sleep(0.05)
    if group:
        send(signal.SIGKILL)
    elif proc.poll() is None:
        proc.kill()
    proc.communicate()  # closes the pipes once every writer is gone


def read_rig_run(folder: Path, adapter: str, wall_seconds: float) -> RigRun:
    """The rig.json a rig left in `folder` (hostile input: validated field by field), or, for a rig that
    writes none, its wall time as the rig seconds. UserError if it left no recordings."""
    if not (folder / RECORDING_JSON).is_file():
        raise UserError(
            f"the rig left no {RECORDING_JSON} in {folder}: a rig must write its recordings there (see "
            f"`harmonicff import --help`)"
        )
    path = folder / RIG_JSON
    if not path.is_file():
        return RigRun(
            adapter, wall_seconds, -1, {"note": "no rig.json: rig seconds are the command's wall time"}, wall_seconds
        )
    meta = read_json_object(path, "the rig's account of a batch")
    if meta.get("format") != RIG_FORMAT:
        raise UserError(f"{path}: format must be {RIG_FORMAT!r}, got {meta.get('format')!r}")
    seconds, signals = meta.get("rig_seconds"), meta.get("signals")
    if not isinstance(seconds, int | float) or isinstance(seconds, bool) or not math.isfinite(seconds) or seconds < 0:
        raise UserError(f"{path}: rig_seconds must be a finite number >= 0, got {seconds!r}")
    if not isinstance(signals, int) or isinstance(signals, bool) or signals < 0:
        raise UserError(f"{path}: signals must be a whole number >= 0, got {signals!r}")
    per = meta.get("per_signal_s", [])
    if not isinstance(per, list) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x >= 0 for x in per
    ):
        raise UserError(f"{path}: per_signal_s must be a list of finite numbers >= 0")
    description = meta.get("rig", {})
    if not isinstance(description, dict):
        raise UserError(f"{path}: rig must be an object describing the rig")
    return RigRun(adapter, float(seconds), signals, description, wall_seconds, tuple(float(x) for x in per))


def play_on(adapter: RigAdapter, folder: Path, prepare: Callable[[], object] | None = None) -> RigRun:
    """Have `adapter` play `folder`: first remove what an earlier play left there (its recordings must not
    outlive it: a rig that then writes nothing has recorded nothing), then write which rig plays it (read
    by `recorded_on`). Both happen before the rig starts, and a rig writes its rig.json last, so a kill at
    any point leaves no finished recording beside another rig's name. `prepare` (the batch's export) runs
    between the two; all of it under the adapter's claim of the folder, so nothing is cleared or exported
    under a rig command a killed harmonicff left playing there."""
    folder.mkdir(parents=True, exist_ok=True)
    with adapter.claim(folder):  # refused while a command an earlier, killed run started still plays it
        clear_recordings(folder)
        if prepare is not None:  # the batch exported into the folder: under the claim, after the clearing
            prepare()
        note = {"format": PLAYED_BY_FORMAT, "rig": adapter.identity()}
        write_text_in(folder, PLAYED_BY_JSON, json.dumps(note, indent=2))  # a link there is replaced
        return adapter.play(folder)


def clear_recordings(folder: Path) -> None:
    """Remove the recordings and the rig's account that a play left in `folder` (links are removed, not
    followed); the exported batch stays."""
    for name in RECORDING_FILES:
        p = folder / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def played_by(folder: Path) -> dict | None:
    """The identity of the rig harmonicff had play `folder`, or None when the folder does not say (no
    played_by.json, or one that is not harmonicff's: it is read as data, never trusted)."""
    path = folder / PLAYED_BY_JSON
    if not path.is_file():
        return None
    try:
        meta = read_json_object(path, "which rig played the folder")
    except UserError:
        return None
    rig = meta.get("rig")
    return rig if meta.get("format") == PLAYED_BY_FORMAT and isinstance(rig, dict) else None


def recorded_on(folder: Path, adapter: RigAdapter) -> bool:
    """Whether `folder` holds a finished recording (its rig.json) that `adapter`'s rig made: only then is
    it read back instead of played. A recording by another rig, or by a rig not named, is not this one's."""
    return (folder / RIG_JSON).is_file() and played_by(folder) == adapter.identity()


def rig_digest(adapter: RigAdapter) -> str:
    """A short name for the rig in folder names [16 hex digits]: different rigs never share a batch folder."""
    return hashlib.sha256(canonical_json(adapter.identity()).encode()).hexdigest()[:16]


SNR_RANGE_DB = (-100.0, 300.0)  # below, the noise is 1e5 times the signal; above, under float64's rounding of y


def check_snr(snr_db: float | None) -> None:
    """UserError unless the output noise's SNR [dB] is a finite number in `SNR_RANGE_DB` (or None: no
    noise). NaN makes every recording NaN, infinity is no noise (which is None), and a huge negative SNR
    overflows the noise to inf, which the rig would record."""
    lo, hi = SNR_RANGE_DB
    if snr_db is not None and not (math.isfinite(snr_db) and lo <= snr_db <= hi):
        raise UserError(
            f"--snr must be a finite number of dB from {lo:g} to {hi:g} (the output's signal-to-noise ratio), "
            f"got {snr_db}"
        )


class VirtualRigAdapter(CommandAdapter):
    """The virtual rig's process, run by this interpreter with `options` (rig_process's flags). Its
    identity is those options: what the rig records depends on them, not on where Python is installed,
    so a store moved to another machine resumes its campaigns and finds its refine trials."""

    name = "virtual"

    def __init__(self, options: list[str], timeout_s: float = 3600.0):
        argv = [sys.executable, "-m", "harmonicff.rig_process", "{folder}", *options]
        super().__init__(shlex.join(argv), timeout_s)
        self.options = list(options)

    def identity(self) -> dict:
        return {"adapter": self.name, "rig_process": self.options}


def virtual_adapter(
    snr_db: float | None = 30.0,
    rate_hz: float | None = None,
    seed: int = 0,
    timeout_s: float = 3600,
    chains: int | str | None = 64,
    judge: str = "model",
) -> VirtualRigAdapter:
    """The virtual rig in its own process (`python -m harmonicff.rig_process`), driven like a real rig:
    back to back in `chains` chains (None: each signal from rest), each judged settled from the model's
    output (`judge="model"`) or from the noisy output a rig sees (`"noisy"`)."""
    check_snr(snr_db)  # here, and in the rig's process: nothing is exported for a rig that refuses it
    options = ["--seed", str(seed)]
    if judge != "model":
        options += ["--judge", judge]
    if chains is not None:
        options += ["--chains", str(chains)]
    if snr_db is not None:
        options += ["--snr", repr(float(snr_db))]
    if rate_hz is not None:
        options += ["--rate", repr(float(rate_hz))]
    return VirtualRigAdapter(options, timeout_s)
