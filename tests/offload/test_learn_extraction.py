"""A learn into a database re-extracted with other settings than the worker's since it
started is refused at its first frame, with the message its end would give, so the robot
does not turn a whole sweep for nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

from offload.client import OffloadClient
from robotd.errors import OffloadError
from tests.offload.conftest import H, W, render, run_offload, thread_worker

OTHER = "default+extract.contrast_threshold=0.03"


def test_a_learn_into_a_database_extracted_otherwise_is_refused_at_its_first_frame(
    tmp_path: Path, db_copy: Path
) -> None:
    """After `offload db reextract` with other settings on the file a worker serves, a
    learn of a new visit is refused at frame 0 saying how the file was extracted."""
    frames = render("living_A", [30.0 * i for i in range(12)])
    sent = 0
    with thread_worker(db_copy) as ep:
        done = run_offload("db", "reextract", "--db", db_copy, "--config", OTHER)
        assert 0 == done.returncode, done.stderr
        with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=10, retries=1) as c:
            c.start_sweep("s1", "learn", "living", "A")
            with pytest.raises(OffloadError) as refused:  # answers come back asynchronously
                for seq, (h, jpeg) in enumerate(frames):
                    c.send_frame("s1", seq, h, None, jpeg, W, H)
                    sent += 1
                c.end_sweep("s1", timeout_s=60)
    said = str(refused.value)
    assert (True, True, True) == (
        sent < len(frames),
        f"{db_copy} was extracted with other settings than configuration 'default':"
        " extract.contrast_threshold is 0.03 there, 0.04 in default" in said,
        "rejected frame 0 of sweep s1" in said,
    ), said
