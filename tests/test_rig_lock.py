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
]


@pytest.mark.parametrize("note", HOSTILE, ids=range(len(HOSTILE)))
def test_what_the_lock_file_says_is_read_as_data(tmp_path, note):
    folder = tmp_path / "batch"
    with claim_folder(folder):
        (folder / RIG_LOCK).write_bytes(note)  # what another process, or a user's edit, left in it
        said = refusal(folder)
    assert "a process of unknown group" in said and "rm -rf" not in said and "xxxxx" not in said
    assert f"stop the process that holds {folder / RIG_LOCK}" in said and len(said) < 800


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
