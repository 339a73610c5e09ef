"""robotctl's report of a finished job: what a lab reads after a sweep."""

from __future__ import annotations

import argparse
import io
import re
import time
from typing import Any

import pytest
from rich.console import Console

from robotd.progress import _report, follow


def _printed(job: dict, last: dict | None = None) -> str:
    console = Console(record=True, width=200)
    _report(console, job, last or {})
    return console.export_text()


def _learn(differs: bool) -> str:
    stored = {"camera_hfov_deg": 60.1, "camera_hfov_closed": True, "assumed_hfov_deg": 48.8}
    result = {"place": "lab", "visit": "A", "frames": 36}
    job = {"id": 1, "state": "succeeded", "kind": "learn"}
    return _printed({**job, "result": {**result, "stored": {**stored, "camera_differs": differs}}})


def test_a_learn_reports_the_cameras_field_of_view_and_warns_where_it_differs():
    same = _learn(differs=False)
    assert "camera field of view measured from the sweep: 60.1 deg, the worker assumes 48.8" in same
    assert "warning" not in same
    assert "serve the worker with --config default+votes.hfov_deg=60.1" in _learn(differs=True)


def test_a_learn_says_when_the_worker_adopted_the_cameras_field_of_view():
    stored = {"camera_hfov_deg": 60.1, "camera_hfov_closed": True, "assumed_hfov_deg": 60.1}
    stored.update(adopted_hfov_deg=60.1, camera_differs=False)
    job = {"id": 1, "state": "succeeded", "kind": "learn"}
    out = _printed({**job, "result": {"place": "lab", "visit": "A", "stored": stored}})
    assert "the worker assumes 60.1 (adopted now: the stored sweeps agree on it)" in out
    assert "warning" not in out


def test_a_localise_reports_its_area_and_evidence():
    decision = {
        "best_place": "kitchen",
        "status": "unknown",
        "safe": False,
        "ratio": 0.8,
        "scores": {"kitchen": 100.0, "dining": 80.0, "hall": 20.0},
        "heading_deg": 12.0,
        "area": "ground floor",
        "area_ratio": 0.2,
        "area_safe": True,
        "agreement": 0.92,
        "view_deg": 140.0,
    }
    job = {
        "id": 2,
        "state": "succeeded",
        "kind": "localise",
        "result": {"decision": decision, "frames": 36, "frames_planned": 36},
    }
    out = _printed(job)
    assert "decision: unknown place (best guess kitchen, not safe), ratio 0.80" in out
    assert "heading 12 deg vs the best guess's stored sweep" in out
    assert "area: ground floor (sure; best place outside it / best 0.20)" in out
    assert "evidence: 92% of the best visit's matches agree on one geometry, over 140 deg" in out


def test_a_sweep_stopped_on_its_area_says_so():
    decision = {"best_place": "kitchen", "status": "not_yet", "safe": False, "ratio": 0.7}
    decision.update(scores={"kitchen": 90.0, "dining": 60.0}, area="open plan", area_safe=True)
    result = {"decision": decision, "frames": 5, "frames_planned": 36, "stopped_early": True}
    job = {"id": 3, "state": "succeeded", "kind": "localise"}
    out = _printed({**job, "result": {**result, "stop_on": "area"}})
    assert "decision: not yet sure of the place (best guess kitchen, not safe)" in out
    assert "after 5 of 36 frames (stopped early: sure of the area)" in out
    assert "(stopped early)" in _printed({**job, "result": {**result, "stop_on": "place"}})


def test_a_confident_localise_names_its_place():
    decision = {"best_place": "office", "status": "confident", "safe": True, "ratio": 0.04}
    decision.update(scores={"office": 90.0, "lab": 4.0}, heading_deg=225.0)
    result = {"decision": decision, "frames": 3, "frames_planned": 36, "stopped_early": True}
    out = _printed({"id": 4, "state": "succeeded", "kind": "localise", "result": result})
    assert "decision: office (confident, safe), ratio 0.04, after 3 of 36 frames (stopped" in out
    assert "heading 225 deg vs the stored sweep" in out and "guess" not in out


def test_the_waiting_line_says_why_each_endpoint_failed() -> None:
    """A job_waiting with the link check's reports gets a line per endpoint that failed."""
    from robotd.progress import waiting_line

    ev = {
        "attempt": 1,
        "max_attempts": 5,
        "retry_after_s": 10.0,
        "reason": "offload worker unavailable: 1 tries in a row without a new answer",
        "link": [{"endpoint": "tcp://laptop:5555", "kind": "unauthorised", "error": "refused"}],
    }
    lines = waiting_line(29, ev).splitlines()
    assert ["  tcp://laptop:5555: refused"] == lines[1:]


LONG_PLACE = "second-floor-east-wing-corridor-by-the-lifts-opposite-the-seminar-room"
# the user walk's decision: `robotctl sweep --stop-on area` on an 80-column terminal
KITCHEN: dict[str, Any] = {"best_place": "kitchen", "ratio": 0.16, "agreement": 1.0}
KITCHEN.update(view_deg=63.0, safe=True, area="ground floor", area_safe=True)
LOCALISE: dict[str, Any] = {"id": 29, "kind": "localise", "params": {}}


def _followed(job: dict[str, Any], decision: dict[str, Any] | None, console: Console) -> None:
    """follow() of `job` on `console`: 36 frames planned, `decision` after the sixth, then
    the seventh, and the job's end."""
    jid = job["id"]
    events = [{"event": "sweep_started", "job_id": jid, "frames": 36}]
    events += [{"event": "frame", "job_id": jid, "seq": i} for i in range(6)]
    events += [] if decision is None else [{"event": "decision", "job_id": jid, **decision}]
    events += [{"event": "frame", "job_id": jid, "seq": 6}]
    events += [{"event": "job_finished", "job": {**job, "state": "failed", "error": "x"}}]
    follow(
        argparse.Namespace(json=False), job, iter(events), time.monotonic() + 30, console=console
    )


def _live_line(job: dict[str, Any], decision: dict[str, Any] | None, width: int) -> str:
    """The live line follow() leaves on a terminal `width` columns wide (its last redraw)."""
    out = io.StringIO()
    console = Console(file=out, width=width, force_terminal=True, color_system=None)
    _followed(job, decision, console)
    last = out.getvalue().split("\x1b[2K")[-1]  # each redraw begins by erasing the line
    return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", last).splitlines()[0]


@pytest.mark.parametrize("width", [60, 80, 120])
def test_the_live_line_keeps_job_frames_place_ratio_safe_and_time(width: int) -> None:
    """At 60, 80 and 120 columns the live line has the job id, frames 7/36, the best place,
    its ratio, SAFE and the timer, and is no wider than the terminal."""
    line = _live_line(LOCALISE, KITCHEN, width)
    assert (True, True, True, True, True) == (
        line.startswith("job 29 "),
        " 7/36 " in line,
        "best kitchen  ratio 0.16  SAFE" in line,
        re.search(r" \d:\d\d:\d\d$", line) is not None,
        len(line) <= width,
    ), line


def test_the_live_line_cuts_the_free_text_first() -> None:
    """The area and agreement are what a narrow terminal cuts: whole at 120 columns, gone
    at 80 (where rich kept `area ground fl…` and cut the frame count and the timer)."""
    wide, narrow = _live_line(LOCALISE, KITCHEN, 120), _live_line(LOCALISE, KITCHEN, 80)
    detail = "SAFE  area ground floor SAFE  agree 100% over 63 deg 0:00:"
    assert (True, False) == (detail in wide, "agree" in narrow), (wide, narrow)


def test_the_live_line_cuts_a_long_place_name_not_its_ratio() -> None:
    """A best place whose name does not fit is cut with an ellipsis; its ratio and the
    timer stay."""
    long = {**KITCHEN, "best_place": LONG_PLACE, "safe": False}
    line = _live_line(LOCALISE, long, 60)
    assert (True, True, True) == (
        "best second-floor-" in line and "…  ratio 0.16" in line,
        line.startswith("job 29 ") and " 7/36 " in line,
        re.search(r" \d:\d\d:\d\d$", line) is not None,
    ), line


def test_the_live_line_cuts_a_learns_place_name_after_the_job_id() -> None:
    """A learn of a long place name at 80 columns: its description is cut (with an ellipsis)
    so that the frame count and timer stay (they were what rich cut)."""
    learn = {"id": 1, "kind": "learn", "params": {"place": LONG_PLACE}}
    line = _live_line(learn, None, 80)
    assert (True, True, True) == (
        line.startswith("job 1 learn second-floor-") and "…" in line,
        " 7/36 " in line,
        re.search(r" \d:\d\d:\d\d$", line) is not None,
    ), line


def test_a_pipe_gets_the_decision_in_its_line_as_before() -> None:
    """Where stdout is no terminal, a localise's line comes with each frame's decision: the
    job, the frames the decision was made from (M/N), its words in their old order
    (agreement, SAFE, area) and the time, two spaces apart, unwrapped. It is not printed
    with the next frame sent, which showed the decision of the frame before (the walk's
    last line '36/36 ... ratio 0.53' then a result of ratio 0.68)."""
    out = io.StringIO()
    console = Console(file=out, width=80, force_terminal=False, soft_wrap=True)
    _followed(LOCALISE, {**KITCHEN, "frame_count": 6}, console)
    lines = [line for line in out.getvalue().splitlines() if line.startswith("job 29 loc")]
    assert [
        "job 29 localise   6/36  best kitchen  ratio 0.16  agree 100% over 63 deg  SAFE  area"
        " ground floor SAFE  H:MM:SS"
    ] == [re.sub(r"\d:\d\d:\d\d$", "H:MM:SS", line) for line in lines], out.getvalue()


def test_a_piped_learn_gets_a_line_per_frame_sent() -> None:
    """A learn has no decision until its end: piped, its line comes with each frame sent."""
    out = io.StringIO()
    console = Console(file=out, width=80, force_terminal=False, soft_wrap=True)
    _followed({"id": 30, "kind": "learn", "params": {"place": "lab"}}, None, console)
    lines = [line for line in out.getvalue().splitlines() if line.startswith("job 30 learn")]
    assert [f"{n}/36" for n in range(1, 8)] == [line.split()[4] for line in lines], lines


def test_a_job_under_way_is_timed_from_its_start() -> None:
    """`robotctl wait` of a job that started 65 s ago: its line's timer reads 0:01:05 or
    so, not 0:00:00 (the walk: wait restarted it)."""
    out = io.StringIO()
    console = Console(file=out, width=120, force_terminal=False, soft_wrap=True)
    job = {**LOCALISE, "started_s": time.time() - 65.0}
    _followed(job, {**KITCHEN, "frame_count": 6}, console)
    line = next(x for x in out.getvalue().splitlines() if x.startswith("job 29 loc"))
    assert re.search(r" 0:01:0[5-9]$", line), line


def test_a_piped_resumed_localise_prints_no_line_for_its_replayed_frames() -> None:
    """`robotctl wait` of a localise resumed after 4 frames: the spool's replay brings
    their decisions again; piped, the lines go on from 5/36, not again from 1/36."""
    out = io.StringIO()
    console = Console(file=out, width=120, force_terminal=False, soft_wrap=True)
    job = {**LOCALISE, "progress": {"frames_sent": 4}}
    jid = job["id"]
    events: list[dict[str, Any]] = [
        {"event": "decision", "job_id": jid, **KITCHEN, "frame_count": n} for n in (1, 2, 3, 4)
    ]
    events += [{"event": "sweep_started", "job_id": jid, "frames": 36, "resumed_at": 4}]
    events += [{"event": "decision", "job_id": jid, **KITCHEN, "frame_count": n} for n in (5, 6)]
    events += [{"event": "job_finished", "job": {**job, "state": "failed", "error": "x"}}]
    follow(
        argparse.Namespace(json=False), job, iter(events), time.monotonic() + 30, console=console
    )
    lines = [x for x in out.getvalue().splitlines() if x.startswith("job 29 loc")]
    assert ["5/36", "6/36"] == [line.split()[3] for line in lines], lines
