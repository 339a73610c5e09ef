"""vision.exposure on real demo views: a well exposed sweep is fit, one at -4.5 stops or
a gain of 0.03 too dark (-3 stops fit where dark frames are stretched, else too bare), one
at +2.5 stops or x6 too clipped, and `python -m hal check` warns of a dark camera on the
sim base and still passes."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.exposure import SweepExposure, frame_exposure, sweep_exposure, visit_exposure
from vision.extract import decode, extract

PANOS = Path(__file__).resolve().parents[2] / "hal" / "world" / "demo" / "panos"
HEADINGS = list(range(0, 360, 30))  # 12 views: the median of a sweep, quickly


def scaled(jpeg: bytes, gain: float) -> bytes:
    """The frame as a camera at `gain` times the light gives it (clipped at 255, JPEG)."""
    img = decode(jpeg).astype(np.float32) * gain
    ok, buf = cv2.imencode(".jpg", np.clip(img + 0.5, 0, 255).astype(np.uint8))
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def views() -> list[bytes]:
    """12 well exposed 320x240 views of the demo kitchen, as JPEG."""
    from tests.offload.conftest import render

    return [data for _, data in render("kitchen_A", [float(h) for h in HEADINGS])]


def _verdict(frames: list[bytes]) -> SweepExposure:
    got = visit_exposure(frames, [len(extract(decode(d))) for d in frames])
    assert got is not None
    return got


def test_a_well_exposed_sweep_is_fit(views: list[bytes]) -> None:
    """The demo world's views: no problem, and no warning to say."""
    got = _verdict(views)
    assert (None, None, 0) == (got.problem, got.said("kitchen/A"), got.bad)


@pytest.mark.parametrize("gain", [2.0**-4.5, 0.03])
def test_a_sweep_at_minus_4_5_stops_or_darker_is_too_dark(views: list[bytes], gain: float) -> None:
    """-4.5 stops and a gain of 0.03 (the walk's black sweep) say too dark; -3 stops, which
    `default` recognises once it stretches dark frames, is not (below)."""
    got = _verdict([scaled(d, gain) for d in views])
    assert ("dark", 12) == (got.problem, got.bad)


def test_minus_3_stops_is_fit_where_dark_frames_are_stretched_else_bare(
    views: list[bytes],
) -> None:
    """-3 stops (mean grey about 18): with `default`'s extraction, which stretches a dark
    frame before SIFT, its keypoints come back and nothing is said; without the stretch
    (`thesis`'s) SIFT finds next to none and the sweep is too bare."""
    from vision.config import preset

    dark = [scaled(d, 2.0**-3) for d in views]
    said = {}
    for name in ("default", "thesis"):
        cfg = preset(name).extract
        got = visit_exposure(dark, [len(extract(decode(d), cfg)) for d in dark])
        assert got is not None
        said[name] = got.problem
    assert {"default": None, "thesis": "bare"} == said


@pytest.mark.parametrize("gain", [2.0**2.5, 6.0])
def test_a_sweep_at_plus_2_5_stops_or_brighter_is_too_clipped(
    views: list[bytes], gain: float
) -> None:
    """+2.5 stops (91 % clipped in the walk, 1 of 6 places safe) and x6 say too clipped."""
    got = _verdict([scaled(d, gain) for d in views])
    assert ("clipped", 12) == (got.problem, got.bad)


def test_the_warning_names_the_visit_the_cause_and_the_way_forward(views: list[bytes]) -> None:
    """The line names the visit, how many frames, the mean grey and keypoints, what to check."""
    said = _verdict([scaled(d, 0.03) for d in views]).said("kitchen/B") or ""
    # the keypoints as the extraction finds them (none, unless it stretches dark frames)
    assert re.match(r"kitchen/B: 12 of 12 frames too dark \(mean grey 5, \d+ keypoints a frame\)"
                    r": check the camera's exposure", said), said  # fmt: skip


def test_a_few_dark_frames_do_not_make_a_sweep_dark(views: list[bytes]) -> None:
    """The median frame judges: 5 black frames of 12 (a dark corner) leave the sweep fit."""
    frames = [scaled(d, 0.03) if i < 5 else d for i, d in enumerate(views)]
    assert _verdict(frames).problem is None


def test_a_bare_frame_is_said_bare() -> None:
    """A uniform grey wall, well exposed, has no keypoints: too bare."""
    wall = np.full((240, 320, 3), 128, np.uint8)
    got = frame_exposure(wall, len(extract(wall)))
    assert ("bare", 128.0, 0.0) == (got.problem(), got.mean_grey, got.clipped)


def test_the_shares_come_from_the_histogram() -> None:
    """Half the pixels at 255, a quarter at 0: clipped 0.5, crushed 0.25."""
    img = np.full((4, 4), 100, np.uint8)
    img[:2] = 255
    img[3] = 0
    got = frame_exposure(img)
    assert (0.5, 0.25, (8 * 255 + 4 * 100) / 16) == (got.clipped, got.crushed, got.mean_grey)


def test_a_verdict_round_trips_and_garbage_is_none(views: list[bytes]) -> None:
    """As a final carries it and back; a newer worker's extra key is ignored; no crash on junk."""
    got = sweep_exposure([frame_exposure(decode(views[0]), 5)])
    back = SweepExposure.from_dict({**got.as_dict(), "newer": 1})
    junk = [SweepExposure.from_dict(x) for x in (None, "dark", {"problem": "x"}, {"frames": "1"})]
    assert (got.problem, back.problem if back else "none", junk) == ("bare", "bare", [None] * 4)


def test_hal_check_warns_of_a_dark_camera_and_still_passes(tmp_path: Path) -> None:
    """A sim camera 6 stops under (a lens cap): WARN too dark, exit 0, the JSON says it."""
    cam = "sim://?robot=sim&exposure_ev=-6&width=320&height=240"
    argv = [sys.executable, "-m", "hal", "check", "--base", "sim://", "--camera", cam]
    out = str(tmp_path / "f.jpg")
    text = subprocess.run([*argv, "--out", out], capture_output=True, text=True, timeout=120)
    rep = subprocess.run([*argv, "--out", out, "--json"], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    exposure = json.loads(rep.stdout)["camera"]["exposure"]
    assert (0, 0, "dark") == (text.returncode, rep.returncode, exposure["warn"]), text.stderr
    assert "WARN      the frame is too dark to localise from" in text.stdout
    assert text.stdout.rstrip().endswith(
        "all checks passed, but WARN: the frame is too dark (above)"
    )


def test_hal_check_of_a_well_exposed_camera_does_not_warn(tmp_path: Path) -> None:
    """The sim camera as it is: the exposure line, no WARN."""
    cam = "sim://?robot=sim&width=320&height=240"
    argv = [sys.executable, "-m", "hal", "check", "--base", "sim://", "--camera", cam]
    res = subprocess.run([*argv, "--out", str(tmp_path / "f.jpg")], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert (0, True, False) == (
        res.returncode,
        "exposure  mean grey" in res.stdout,
        "WARN" in res.stdout,
    ), res.stdout + res.stderr
