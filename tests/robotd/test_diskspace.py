"""robotd.diskspace.has_room, the room a held job waits for (ROOM_BYTES, 1 MB, and an inode),
on real file systems: a 2 MB tmpfs filled by a file, or with its inodes used up (root, where
mounting is allowed; skipped otherwise)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

import pytest

from robotd.diskspace import ROOM_BYTES, has_room
from tests.robotd.test_disk_full import _fill
from tests.tmpfs import mounted_tmpfs

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 2 MB tmpfs of 64 inodes mounted for the test (unmounted after it)."""
    with mounted_tmpfs(tmp_path / "tmpfs", "size=2m,nr_inodes=64") as mnt:
        yield mnt


def test_one_page_short_of_a_megabyte_is_no_room_and_a_megabyte_is(tmpfs: Path) -> None:
    """ROOM_BYTES is 1 MB: a disk with a page less than that free has no room for a held
    job, one with that much has."""
    fill = _fill(tmpfs, leave_bytes=ROOM_BYTES - 4096)
    short = has_room(tmpfs)
    os.truncate(fill, fill.stat().st_size - 8192)
    assert (1 << 20, False, True) == (ROOM_BYTES, short, has_room(tmpfs))


def test_a_disk_with_no_inode_left_has_no_room_for_a_folder_not_made_yet(tmpfs: Path) -> None:
    """Space left but every inode used: no room, asked of a folder not made yet (a spool
    dir to come) as of one there (the inode check asked the missing folder itself, found
    nothing to ask and said room)."""
    made = 0
    try:
        while True:
            (tmpfs / f"f{made}").touch()
            made += 1
    except OSError:  # ENOSPC: no inode left
        pass
    assert (True, False, False) == (
        made > 0,
        has_room(tmpfs),
        has_room(tmpfs / "state" / "spool"),
    )


def test_has_room_asks_each_file_system_once(tmp_path: Path) -> None:
    """One os.statvfs a folder there (it asked twice: for the bytes, then the inodes)."""
    (tmp_path / "spool").mkdir()
    calls: list[str] = []

    def count(frame: FrameType, event: str, arg: Any) -> None:
        if event == "c_call" and arg is os.statvfs:
            calls.append(event)

    sys.setprofile(count)
    try:
        room = has_room(tmp_path, tmp_path / "spool")
    finally:
        sys.setprofile(None)
    assert (True, 2) == (room, len(calls))
