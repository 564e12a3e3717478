"""Atomic writes and what a kill mid-write leaves (fusionkit.atomic; issue 17: a registrar
killed mid-save left its ``.tmp`` file forever, and two files moved aside in one second
collided)."""

from __future__ import annotations

import os
import subprocess
import sys

from fusionkit.atomic import free_name, remove_leftovers, write_atomic


def test_a_write_replaces_the_file_whole(tmp_path):
    path = tmp_path / "d" / "state.json"
    write_atomic(path, b"one")
    write_atomic(path, b"two")
    assert path.read_bytes() == b"two"
    assert sorted(p.name for p in path.parent.iterdir()) == ["state.json"]


def test_the_temporary_file_of_a_killed_write_is_removed_at_the_next_start(tmp_path):
    """A real process killed between writing its temporary file and renaming it: the file
    is unchanged, its temporary file stays until ``remove_leftovers``, which deletes only
    that file's leftovers."""
    path = tmp_path / "registration.json"
    write_atomic(path, b"saved")
    other = tmp_path / ".other.json.x.tmp"
    other.write_bytes(b"another file's")
    killed = subprocess.run(
        [
            sys.executable,
            "-c",
            "import os, fusionkit.atomic as a\n"
            "os.replace = lambda *_: os.kill(os.getpid(), 9)\n"  # killed before the rename
            f"a.write_atomic({str(path)!r}, b'half')\n",
        ],
        timeout=60,
    )
    assert killed.returncode == -9
    assert path.read_bytes() == b"saved"
    left = list(tmp_path.glob(".registration.json.*.tmp"))
    assert len(left) == 1 and left[0].read_bytes() == b"half"
    assert remove_leftovers(path) == left
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.json.x.tmp", "registration.json"]


def test_a_name_for_a_file_moved_aside_never_replaces_an_earlier_one(tmp_path):
    stamp = tmp_path / "registration.json.corrupt-20261221T120000Z"
    assert free_name(stamp) == stamp
    stamp.write_text("first")
    second = free_name(stamp)
    assert second.name == stamp.name + "-2"
    second.write_text("second")
    assert free_name(stamp).name == stamp.name + "-3"
    os.replace(tmp_path / second.name, free_name(stamp))  # a third move keeps both
    assert stamp.read_text() == "first"
