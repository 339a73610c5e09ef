"""A worker answers with the areas of its database, as they are when a sweep starts."""

from __future__ import annotations

import time
from pathlib import Path

from offload.client import OffloadClient
from tests.offload.conftest import H, W, thread_worker
from vision.database import KeypointDB


def _sweep(c: OffloadClient, sid: str, frames: list) -> list:
    c.start_sweep(sid, "localise")
    for seq, (h, jpeg) in enumerate(frames):
        c.send_frame(sid, seq, h, (0.0, 0.0, h), jpeg, W, H)
    return [c.decision_for(sid, i, 20) for i in range(len(frames))]


def test_areas_set_while_a_worker_serves_are_in_its_sweeps_once_loaded(
    db_copy: Path, tmp_path: Path, query_frames: list
) -> None:
    """`offload db area` from another process while the worker serves: the sweep before
    says no area; once the worker has loaded the database again (on its learn thread,
    started by the sweep that noticed the change), its sweeps name it."""
    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        before = _sweep(c, "s1", query_frames[:3])
        with KeypointDB(db_copy) as other:
            other.set_area("ground floor", ["kitchen", "office"])
        deadline, n = time.monotonic() + 30, 1
        while True:
            n += 1
            after = _sweep(c, f"s{n}", query_frames[:3])
            if after[0].area is not None or time.monotonic() > deadline:
                break
    assert {None} == {d.area for d in before}
    assert ["ground floor"] * 3 == [d.area for d in after]
    assert all(d.area_safe or not d.safe for d in after)
