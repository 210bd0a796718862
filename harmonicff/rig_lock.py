"""One rig command at a time on a batch folder, also after harmonicff itself was killed.

A rig command runs in a process group of its own, so that harmonicff can stop it and what it started
(`adapters.run_rig_command`). When harmonicff is killed (kill -9, an OOM kill, a power cut of the PC
but not of the rig's computer), nobody stops that group: the rig script goes on driving the actuator
and writing into the folder. The rerun that resumes the campaign would play the same folder again, and
two commands would drive one rig. So a command plays a folder only while it holds the folder's lock, an
advisory `flock` on `.rig-command.lock` that the command's processes inherit: it is held as long as any
of them lives, and a rerun that finds it held refuses to play (exit 2) and names the process group.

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
        _write_note(fd, {"harmonicff_pid": os.getpid()})  # the last play's note is not this one's
        yield fd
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


def _held_message(folder: Path, fd: int) -> str:
    """What a refused play says: the holder as the lock file describes it (data, checked field by field)."""
    try:
        note = json.loads(os.pread(fd, MAX_NOTE_BYTES, 0).decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        note = {}
    note = note if isinstance(note, dict) else {}

    def number(key: str) -> int | None:
        v = note.get(key)
        return v if isinstance(v, int) and not isinstance(v, bool) and v > 0 else None

    pgid, pid, started = number("process_group"), number("harmonicff_pid"), note.get("started_utc")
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
