"""robotctl's report of a finished job: what a lab reads after a sweep."""

from __future__ import annotations

from rich.console import Console

from robotd.progress import _report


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
