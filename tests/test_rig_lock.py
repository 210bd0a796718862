"""A rig folder's lock: one rig command at a time on a batch folder; what the lock file says of its holder
is data (a hostile file gives a plain message, never its text). The kill -9 case end to end is
test_acquire.py::test_a_rig_command_a_killed_harmonicff_left_running_is_not_played_beside."""

import json
import os

import pytest

from harmonicff.errors import UserError
from harmonicff.rig_lock import RIG_LOCK, claim_folder, note_holder

pytestmark = pytest.mark.skipif(os.name != "posix", reason="the rig lock is an flock (POSIX)")


def refusal(folder) -> str:
    with pytest.raises(UserError) as exc, claim_folder(folder):
        pass
    return str(exc.value)


def test_a_held_folder_is_refused_naming_its_holder_and_is_free_again_once_released(tmp_path):
    folder = tmp_path / "batch"
    with claim_folder(folder) as fd:
        said = refusal(folder)
        assert f"harmonicff process {os.getpid()}, before its rig command started" in said
        assert "Nothing was played" in said
        note_holder(fd, 4242, ["rig.sh", str(folder)])
        said = refusal(folder)
        assert "the rig command in process group 4242, started 20" in said and "kill -TERM -- -4242" in said
    with claim_folder(folder) as fd:  # released: claimed again, and the last play's note is not this one's
        assert b"4242" not in os.pread(fd, 4096, 0)


HOSTILE = [
    b"\xff\xfe\x00garbage",
    b"[1, 2, 3]",
    b'{"process_group": true}',
    b'{"process_group": -5}',
    b'{"process_group": "1; rm -rf ~"}',
    b'{"process_group": 1e400}',
    b'{"started_utc": "' + b"x" * 5000 + b'"}',
    b"{" * 100_000,
    b'{"process_group": 99999999999999999999999}',
]


@pytest.mark.parametrize("note", HOSTILE, ids=range(len(HOSTILE)))
def test_what_the_lock_file_says_is_read_as_data(tmp_path, note):
    folder = tmp_path / "batch"
    with claim_folder(folder):
        (folder / RIG_LOCK).write_bytes(note)  # what another process, or a user's edit, left in it
        said = refusal(folder)
    assert "a process of unknown group" in said and "rm -rf" not in said and "xxxxx" not in said
    assert f"stop the process that holds {folder / RIG_LOCK}" in said and len(said) < 800


@pytest.mark.parametrize("note", HOSTILE, ids=range(len(HOSTILE)))
def test_a_free_lock_whose_note_is_not_one_is_claimed(tmp_path, note):
    """The note of a free lock is asked whether its group still runs: one that names no group (garbage,
    a number no process group can have) is claimed, never a traceback."""
    folder = tmp_path / "batch"
    folder.mkdir()
    (folder / RIG_LOCK).write_bytes(note)
    with claim_folder(folder) as fd:
        assert json.loads(os.pread(fd, 4096, 0)) == {"harmonicff_pid": os.getpid()}


def test_a_folder_that_cannot_hold_the_lock_is_refused_before_anything_plays(tmp_path):
    (tmp_path / "file").write_text("")
    for folder in (tmp_path / "file", tmp_path / "file" / "below"):
        with pytest.raises(UserError, match="cannot be created .*nothing was played"):
            with claim_folder(folder):
                pass


def test_a_lock_that_is_a_link_or_a_pipe_is_refused_and_what_it_names_is_untouched(tmp_path):
    """The holder's note is written into the lock: through a link it would truncate the file the link
    names (a colleague's folder with `.rig-command.lock -> design.csv`); a pipe of that name would be no lock."""
    precious = tmp_path / "design.csv"
    precious.write_text("keep me\n")
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / RIG_LOCK).symlink_to(precious)
    with pytest.raises(UserError, match="cannot be created .*not a link"):
        with claim_folder(linked):
            pass
    assert precious.read_text() == "keep me\n"
    piped = tmp_path / "piped"
    piped.mkdir()
    os.mkfifo(piped / RIG_LOCK)
    with pytest.raises(UserError, match="not a regular file"):
        with claim_folder(piped):
            pass


def test_a_start_time_that_is_not_one_is_not_shown(tmp_path):
    folder = tmp_path / "batch"
    with claim_folder(folder):
        note = {"process_group": 77, "started_utc": "\x1b[31m[bold]now[/bold]"}
        (folder / RIG_LOCK).write_text(json.dumps(note))
        said = refusal(folder)
    assert "process group 77" in said and "started" not in said and "\x1b" not in said


def test_a_group_the_last_command_left_running_without_the_lock_is_refused_until_it_ends(tmp_path):
    """A rig script whose player or logger closed the lock it inherited (Python's subprocess does so by
    default) plays on after a killed harmonicff without holding the lock; it is still in the command's
    process group, which the note of the killed run names: refused while that group has a process, free
    once it has none. A note harmonicff finished (it saw its command end) names no group to ask after."""
    import subprocess
    import sys

    folder = tmp_path / "batch"
    left = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], process_group=0, close_fds=True)
    try:
        with claim_folder(folder) as fd:
            note_holder(fd, left.pid, ["rig.sh", str(folder)])
            # harmonicff killed here: the note of a command it never saw end stays in the file
            killed_note = os.pread(fd, 4096, 0)
        (folder / RIG_LOCK).write_bytes(killed_note)
        said = refusal(folder)
        assert f"ran in process group {left.pid}, and a process of that group still runs" in said
        assert f"kill -TERM -- -{left.pid}" in said and f"ps -o pid,args -g {left.pid}" in said
        assert (folder / RIG_LOCK).read_bytes() == killed_note  # a refusal leaves the note for the next rerun
    finally:
        left.kill()
        left.wait()
    with claim_folder(folder) as fd:  # the group has no process left: claimed
        assert str(left.pid).encode() not in os.pread(fd, 4096, 0)
    with claim_folder(folder) as fd:  # and a command harmonicff saw end leaves no group in the note
        note_holder(fd, os.getpid() + 1, ["rig.sh"])
    assert json.loads((folder / RIG_LOCK).read_text()) == {"harmonicff_pid": os.getpid()}


@pytest.mark.skipif(not os.path.isfile("/proc/self/stat"), reason="tells a zombie from a process by /proc")
def test_a_group_left_only_with_a_process_nobody_reaped_is_not_running(tmp_path):
    """A process that has ended but was not reaped (no init reaps orphans in some containers) answers
    signal 0; it plays nothing, so its group does not hold the folder."""
    import subprocess
    import sys
    import time

    folder = tmp_path / "batch"
    ended = subprocess.Popen([sys.executable, "-c", "pass"], process_group=0)
    try:
        deadline = time.monotonic() + 30
        while open(f"/proc/{ended.pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z":
            assert time.monotonic() < deadline
            time.sleep(0.02)
        os.killpg(ended.pid, 0)  # the zombie answers: a signal-0 test alone would refuse
        (folder).mkdir()
        (folder / RIG_LOCK).write_text(json.dumps({"harmonicff_pid": 1, "process_group": ended.pid}))
        with claim_folder(folder):
            pass
    finally:
        ended.wait()
