"""A learn on the sim base whose camera is 5 stops under (a room in the dark, a lens cap):
robotctl's result warns that the sweep is too dark, through a real robotd and worker."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from robotd.stack import Stack, free_port

CAMERA = "sim://?robot=sim&width=320&height=240"


def _learn(tmp_path: Path, camera: str, *json_flag: str) -> subprocess.CompletedProcess[str]:
    """`robotctl sweep --learn office --visit T --frames 12` through robotd on the sim base
    and a worker on an empty database; robotctl's run."""
    stack = Stack(tmp_path)
    try:
        endpoint = stack.worker(tmp_path / "empty.sqlite", free_port())
        cfg = stack.robotd_config(
            "robotd",
            "sim://?world=demo&place=office&speed=8",
            camera,
            endpoint,
            sweep={"settle_s": 0.0},
        )
        sock = stack.robotd(cfg)
        return subprocess.run(
            [sys.executable, "-m", "robotd.robotctl", "sweep", "--learn", "office", "--visit",
             "T", "--frames", "12", *json_flag, "--socket", str(sock)],
            capture_output=True, text=True, timeout=180,
        )  # fmt: skip
    finally:
        stack.close()


def test_a_dark_learn_warns_that_its_sweep_is_too_dark(tmp_path: Path) -> None:
    """12 frames at exposure_ev=-5: the result says each is too dark, and what to do."""
    run = _learn(tmp_path, CAMERA + "&exposure_ev=-5")
    said = " ".join(run.stdout.split())
    assert (0, True) == (run.returncode, "learnt office/T from 12 frames" in said), said
    assert "warning: office/T: 12 of 12 frames too dark (mean grey" in said
    assert "check the camera's exposure" in said


def test_a_well_exposed_learn_warns_of_nothing(tmp_path: Path) -> None:
    """The sim camera as it is: the stored visit's exposure is fit, nothing warned."""
    run = _learn(tmp_path, CAMERA, "--json")
    last = json.loads(run.stdout.splitlines()[-1])
    assert (0, None) == (run.returncode, last["job"]["result"]["stored"]["exposure"]["problem"])
