"""One rig command at a time on a batch folder, also after harmonicff itself was killed.

A rig command runs in a process group of its own, so that harmonicff can stop it and what it started
(`adapters.run_rig_command`). When harmonicff is killed (kill -9, an OOM kill, a power cut of the PC
but not of the rig's computer), nobody stops that group: the rig script goes on driving the actuator
and writing into the folder. The rerun that resumes the campaign would play the same folder again, and
two commands would drive one rig. So a command plays a folder only while it holds the folder's lock, an
advisory `flock` on `.rig-command.lock` that the command's processes inherit: it is held as long as any
of them lives, and a rerun that finds it held refuses to play (exit 2) and names the process group.
A process of the command that closed the lock it inherited still runs in the command's process group,
which the lock's note names until harmonicff has seen the command end: a rerun after a kill refuses
while that group has a process too.

POSIX only (`fcntl`); elsewhere the lock is not taken and a rerun cannot tell.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import shlex
import stat
from collections.abc import Iterator
from pathlib import Path

from .errors import UserError

RIG_LOCK = ".rig-command.lock"  # in the batch folder; never removed with a play's recordings
STARTED = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d")  # what note_holder writes; anything else is not shown
MAX_NOTE_BYTES = 4096  # what the lock file says of its holder is read as data, at most this much


@contextlib.contextmanager
def claim_folder(folder: Path) -> Iterator[int | None]:
    """Hold `folder`'s rig lock (the folder made if it is not there); yield the lock's file descriptor,
    to pass to the rig command, or None outside POSIX.

    Raises
    ------
    UserError
        When a rig command still holds it (most likely one a killed harmonicff left running); nothing
        was played or removed.
    """
    if os.name != "posix":
        yield None
        return
    import fcntl  # POSIX only: imported here so the package imports everywhere

    try:
        folder.mkdir(parents=True, exist_ok=True)
        # never through a link (the note is written into the file: a link would truncate what it names),
        # and no wait on a pipe of that name
        fd = os.open(folder / RIG_LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as exc:
        raise UserError(
            f"{folder / RIG_LOCK}: cannot be created ({exc.strerror}); nothing was played: the batch folder must "
            "be a folder you can write to (the rig writes its recordings there), and the lock not a link"
        ) from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise UserError(f"{folder / RIG_LOCK}: not a regular file (a pipe or device); nothing was played: remove it")
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(_held_message(folder, fd)) from None
        except OSError as exc:  # a file system without flock (an NFS mount without its lock service)
            raise UserError(
                f"{folder / RIG_LOCK}: cannot be locked ({exc.strerror}); nothing was played: put the store on a "
                "local disk, where harmonicff can tell whether a rig command still plays a folder"
            ) from None
        if (pgid := _group_still_running(fd)) is not None:
            raise UserError(_group_message(folder, pgid))
        _write_note(fd, {"harmonicff_pid": os.getpid()})  # the last play's note is not this one's
        try:
            yield fd
        finally:  # its command ended (or was stopped) while harmonicff waited: no group is left to ask after
            with contextlib.suppress(OSError):
                _write_note(fd, {"harmonicff_pid": os.getpid()})
    finally:
        os.close(fd)


def note_holder(fd: int | None, pgid: int, argv: list[str]) -> None:
    """Write into the held lock which process group plays the folder, for a rerun's message."""
    if fd is None:
        return
    started = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S")
    command = shlex.join(argv)[: MAX_NOTE_BYTES // 2]
    _write_note(fd, {"harmonicff_pid": os.getpid(), "process_group": pgid, "command": command, "started_utc": started})


def _write_note(fd: int, note: dict) -> None:
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(note).encode(), 0)


def _read_note(fd: int) -> dict:
    """The lock file's note of its last holder, read as data: {} for anything that is not a JSON object."""
    try:
        note = json.loads(os.pread(fd, MAX_NOTE_BYTES, 0).decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        note = {}
    return note if isinstance(note, dict) else {}


def _positive(note: dict, key: str) -> int | None:
    """A process or group id from the note: an int in pid_t's range, else None."""
    v = note.get(key)
    return v if isinstance(v, int) and not isinstance(v, bool) and 0 < v < 2**31 else None


def _group_still_running(fd: int) -> int | None:
    """The process group the last rig command on this folder ran in, if processes of it still run.

    The lock is inherited, but a rig script that starts its logger or player with the lock's descriptor
    closed (Python's `subprocess.Popen` closes every descriptor but 0-2 by default; a daemon closes all)
    leaves a process that plays on without holding it. It stays in the command's process group, which
    harmonicff gave the command and wrote into the note: a group with a process in it is still playing."""
    pgid = _positive(_read_note(fd), "process_group")
    if pgid is None or pgid == os.getpgrp():
        return None
    try:
        os.killpg(pgid, 0)  # signal 0: only asks whether the group has a process
    except ProcessLookupError:
        return None
    except PermissionError:  # it exists, under another user
        pass
    return pgid if _runs_beyond_zombies(pgid) else None


def _runs_beyond_zombies(pgid: int) -> bool:
    """Whether a process of group `pgid` runs, not only waits to be reaped: a zombie answers signal 0 but
    plays nothing (where no init reaps orphans, as in some containers). Linux's /proc tells; elsewhere
    every answer to signal 0 counts as running."""
    proc = Path("/proc")
    if not (proc / "self" / "stat").is_file():
        return True
    for stat_file in proc.glob("[0-9]*/stat"):
        try:
            fields = stat_file.read_text().rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid pgrp
        except (OSError, IndexError):  # the process ended while we looked
            continue
        if len(fields) > 2 and fields[2] == str(pgid) and fields[0] != "Z":
            return True
    return False


def _group_message(folder: Path, pgid: int) -> str:
    return (
        f"{folder}: the rig command that last played this folder ran in process group {pgid}, and a process "
        "of that group still runs: one it started (a logger, a player) that closed the folder's lock, left "
        "running when an earlier harmonicff was killed. Nothing was played: two commands must not drive one "
        f"rig. Once the rig is safe, stop it (`kill -TERM -- -{pgid}`) or let it finish, then rerun. If "
        f"`ps -o pid,args -g {pgid}` shows nothing of your rig's (its number taken by an unrelated program), "
        f"remove {folder / RIG_LOCK} and rerun"
    )


def _held_message(folder: Path, fd: int) -> str:
    """What a refused play says: the holder as the lock file describes it (data, checked field by field)."""
    note = _read_note(fd)
    pgid, pid, started = _positive(note, "process_group"), _positive(note, "harmonicff_pid"), note.get("started_utc")
    when = f", started {started} UTC" if isinstance(started, str) and STARTED.fullmatch(started) else ""
    if pgid:
        who, stop = f"the rig command in process group {pgid}{when}", f"stop it (`kill -TERM -- -{pgid}`)"
    else:
        who = f"harmonicff process {pid}, before its rig command started" if pid else "a process of unknown group"
        stop = f"stop the process that holds {folder / RIG_LOCK}"
    return (
        f"{folder}: a rig command is still playing this folder, or about to ({who}): one left running when an "
        "earlier harmonicff was killed, or another harmonicff playing this batch now. Nothing was played: two "
        f"commands must not drive one rig. Once the rig is safe, {stop} or let it finish, then rerun: a "
        "recording it finished is read back, not played again"
    )
