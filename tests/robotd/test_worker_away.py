"""A sweep whose worker stays away over several tries (a lab's Wi-Fi link dropped for
minutes): the robot stands still between them, and a learn whose end was sent says the
worker may have stored it. robotd in-process on the sim base; the worker endpoint is one
nobody listens on."""

from __future__ import annotations

from pathlib import Path

import pytest

from offload.spool import Spool
from tests.robotd.test_daemon import deaf_robotd

pytestmark = pytest.mark.timeout(120)


def test_a_resumed_sweep_does_not_turn_on_while_its_replay_goes_unanswered(
    tmp_path: Path,
) -> None:
    """Each try replays the spooled frames and waits for their answer before turning to
    the next frame: three tries take the frames the first took, the robot where it was
    (it used to turn 10 deg and take a frame more on every try)."""
    r = deaf_robotd(
        tmp_path,
        {"reply_timeout_s": 0.3, "retries": 0},
        jobs={"retry_after_s": 0.0, "max_attempts": 3},
    )
    try:
        job = r.run("localise")
        assert "interrupted" == job.state
        spool = Spool(r.daemon.s.spool_dir)
        sweep_id = job.params["sweep_id"]
        frames, heading = spool.seqs(sweep_id), r.true_heading_deg()
        assert frames  # the first try took some
        for attempt in (2, 3):
            assert r.daemon.run_once()
            got = r.store.get(job.id)
            assert attempt == got.attempts
            assert len(frames) == got.progress["frames_sent"]
            assert abs(r.true_heading_deg() - heading) < 0.5
        assert ("failed", len(frames)) == (got.state, got.progress["frames_sent"])
    finally:
        r.close()


def test_a_learn_failed_after_its_end_was_sent_says_the_worker_may_have_stored_it(
    tmp_path: Path,
) -> None:
    """A learn whose worker went away once its end was sent (its answer lost with the
    link, though it stored the visit) fails saying the visit may be stored and how to see
    it, so the lab does not teach the place twice; one failed before its end says not."""
    r = deaf_robotd(
        tmp_path,
        {"reply_timeout_s": 0.3, "retries": 0, "decision_timeout_s": 0.3},
        jobs={"retry_after_s": 0.0, "max_attempts": 1},
    )
    try:
        job = r.run("learn", place="kitchen", visit="B", frames=3)
        assert ("failed", True) == (job.state, job.progress.get("ending"))
        assert job.error is not None and job.error.startswith("offload worker unavailable: ")
        assert job.error.endswith(
            ". The sweep's end was sent before: the worker may have stored kitchen/B and "
            "its answer been lost; learn it again only if it did not (`offload db stats` on "
            "the worker shows it; `offload db remove kitchen/B` takes it out)"
        )
        localise = r.run("localise")
        assert "may have stored" not in (localise.error or "")
    finally:
        r.close()
