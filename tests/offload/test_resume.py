"""The robot side SIGKILLed mid-sweep: a new client resumes the sweep from the spool."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from offload.client import OffloadClient
from tests.offload.conftest import ROOT, H, W, kill, same_decision, thread_worker

ROBOT = textwrap.dedent(f"""
    import sys, time
    from pathlib import Path
    from offload.client import OffloadClient
    ep, spool, frames = sys.argv[1], sys.argv[2], sorted(Path(sys.argv[3]).glob("*.jpg"))
    c = OffloadClient([ep], spool, insecure=True, timeout_s=20)
    c.start_sweep("r1", "localise")
    for seq, f in enumerate(frames):
        c.send_frame("r1", seq, float(f.stem), None, f.read_bytes(), {W}, {H})
    c.decision_for("r1", len(frames) - 1, 20)
    print("sent", flush=True)
    time.sleep(600)
""")


def test_resume_after_robot_killed(
    db_copy: Path, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """Frames spooled by a killed process are replayed by a new client; the final is unchanged."""
    first = tmp_path / "first"
    first.mkdir()
    for i, (h, jpeg) in enumerate(query_frames[:4]):
        (first / f"{h:07.2f}.jpg").write_bytes(jpeg)
        assert i == sorted(first.glob("*.jpg")).index(first / f"{h:07.2f}.jpg")
    with thread_worker(db_copy) as ep:
        robot = subprocess.Popen(
            [sys.executable, "-c", ROBOT, ep, str(tmp_path / "spool"), str(first)],
            stdout=subprocess.PIPE,
            cwd=ROOT,
        )
        try:
            assert robot.stdout is not None
            lines = iter(robot.stdout.readline, b"")  # structlog lines come first
            assert b"sent\n" == next((ln for ln in lines if ln == b"sent\n"), b"EOF")
        finally:
            kill(robot)
            robot.stdout.close()  # type: ignore[union-attr]
        with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c:
            seqs = c.resume("r1")
            for seq, (h, jpeg) in enumerate(query_frames[4:], start=len(seqs)):
                c.send_frame("r1", seq, h, None, jpeg, W, H)
            final = c.end_sweep("r1")
    assert ([0, 1, 2, 3], True) == (seqs, same_decision(oracle[-1], final.decision.model_dump()))  # type: ignore[union-attr]


def test_a_spool_kept_past_the_final_is_resumed_to_the_same_answer(
    db_copy: Path, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """With keep_final_spool (robotd's client), a sweep's spool outlives its final until
    abandon: robotd killed between the final and recording the job's result resumes the
    sweep and gets the same answer, instead of losing it."""
    with thread_worker(db_copy) as ep:
        kw = {"insecure": True, "timeout_s": 20, "keep_final_spool": True}
        with OffloadClient([ep], tmp_path / "spool", **kw) as c:  # type: ignore[arg-type]
            c.start_sweep("r2", "localise")
            for seq, (h, jpeg) in enumerate(query_frames):
                c.send_frame("r2", seq, h, None, jpeg, W, H)
            c.end_sweep("r2")
            kept = c.spool.sweeps()
        # a new process, as robotd after a crash: the spool is there to resume
        with OffloadClient([ep], tmp_path / "spool", **kw) as c:  # type: ignore[arg-type]
            seqs = c.resume("r2")
            again = c.end_sweep("r2")
            c.abandon("r2")
            left = c.spool.sweeps()
    assert (["r2"], len(query_frames), []) == (kept, len(seqs), left)
    assert same_decision(oracle[-1], again.decision.model_dump())  # type: ignore[union-attr]
