"""The robot-side spool: durable frames, one file each, gone only when the sweep is done."""

from __future__ import annotations

from pathlib import Path

import pytest

from offload.protocol import Frame
from offload.spool import Spool
from robotd.errors import OffloadError


def _frame(seq: int) -> Frame:
    return Frame(
        sweep_id="s1", seq=seq, mode="localise", heading_deg=seq * 10.0, width=2, height=2, nbytes=4
    )


def test_frame_round_trip(tmp_path: Path) -> None:
    """A spooled frame reads back identical, header and image."""
    sp = Spool(tmp_path)
    sp.open_sweep("s1", "localise", None, None)
    sp.put(_frame(3), b"abcd")
    assert (_frame(3), b"abcd") == sp.get("s1", 3)


def test_survives_reopen(tmp_path: Path) -> None:
    """A new Spool on the same folder sees the sweep and its seqs (robotd restarted)."""
    sp = Spool(tmp_path)
    sp.open_sweep("s1", "localise", None, None)
    for i in (0, 1, 2):
        sp.put(_frame(i), b"abcd")
    again = Spool(tmp_path)
    assert (["s1"], [0, 1, 2]) == (again.sweeps(), again.seqs("s1"))


def test_no_temporary_files_left(tmp_path: Path) -> None:
    """Writes go through a temporary name that is renamed away."""
    sp = Spool(tmp_path)
    sp.open_sweep("s1", "localise", None, None)
    sp.put(_frame(0), b"abcd")
    assert ["000000.frame", "sweep.json"] == sorted(p.name for p in (tmp_path / "s1").iterdir())


def test_drop_removes_sweep(tmp_path: Path) -> None:
    """A finished sweep leaves nothing behind."""
    sp = Spool(tmp_path)
    sp.open_sweep("s1", "localise", None, None)
    sp.put(_frame(0), b"abcd")
    sp.drop("s1")
    assert [] == sp.sweeps()


def test_reopen_with_other_mode_refused(tmp_path: Path) -> None:
    """The same sweep id cannot be reused for a different kind of sweep."""
    sp = Spool(tmp_path)
    sp.open_sweep("s1", "localise", None, None)
    with pytest.raises(OffloadError):
        sp.open_sweep("s1", "learn", "kitchen", "A")


def test_unsafe_sweep_id_refused(tmp_path: Path) -> None:
    """Sweep ids that could leave the spool folder are refused."""
    with pytest.raises(ValueError):
        Spool(tmp_path).open_sweep("../etc", "localise", None, None)


def test_a_file_where_the_sweeps_folder_goes_is_an_offload_error(tmp_path: Path) -> None:
    """A sweep whose folder cannot be made is an OffloadError naming it (robotd's job fails
    saying so), not a bare FileExistsError that robotd records as an internal error."""
    (tmp_path / "s1").write_text("not a folder")
    with pytest.raises(OffloadError) as err:
        Spool(tmp_path).open_sweep("s1", "localise", None, None)
    assert (
        f"cannot spool sweep s1 under {tmp_path}: File exists (a file is where the sweep's "
        "folder goes)"
    ) == str(err.value)
