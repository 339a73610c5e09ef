"""The unit files pass `systemd-analyze verify` (skipped where systemd-analyze is absent)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SYSTEMD = Path(__file__).parents[2] / "systemd"
ANALYZE = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def _verify(unit: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    # verify checks that ExecStart's binary exists: point it at this checkout's venv, the
    # same substitution the install steps in docs/robotd.md make with their own prefix.
    text = (
        (SYSTEMD / unit)
        .read_text()
        .replace("/opt/robotd/venv/bin", str(Path(sys.executable).parent))
    )
    (tmp_path / unit).write_text(text)
    return subprocess.run(
        [ANALYZE, "verify", str(tmp_path / unit)], capture_output=True, text=True, timeout=60
    )


def test_robotd_service_verifies(tmp_path: Path) -> None:
    """robotd.service passes systemd-analyze verify with no complaints."""
    r = _verify("robotd.service", tmp_path)
    assert (0, "") == (r.returncode, r.stderr.strip())


def test_offload_worker_service_verifies(tmp_path: Path) -> None:
    """offload-worker.service passes systemd-analyze verify with no complaints."""
    r = _verify("offload-worker.service", tmp_path)
    assert (0, "") == (r.returncode, r.stderr.strip())


def test_robotd_service_is_type_notify_with_watchdog() -> None:
    """robotd.service is Type=notify with a watchdog and restarts on failure."""
    text = (SYSTEMD / "robotd.service").read_text()
    wanted = [
        "Type=notify",
        "WatchdogSec=30",
        "Restart=on-failure",
        "RestartPreventExitStatus=2",
        "StateDirectory=robotd",
        "SupplementaryGroups=dialout video",
    ]
    assert wanted == [w for w in wanted if w in text.splitlines()]


def test_a_bad_setting_does_not_restart_either_service_forever() -> None:
    """Both units restart on failure but not on exit 2 (a bad setting or argument)."""
    units = ("robotd.service", "offload-worker.service")
    got = [
        [
            w in (SYSTEMD / u).read_text().splitlines()
            for w in ("Restart=on-failure", "RestartPreventExitStatus=2")
        ]
        for u in units
    ]
    assert [[True, True], [True, True]] == got


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="no systemd-sysusers")
def test_sysusers_makes_robotd_a_member_of_dialout_and_video(tmp_path: Path) -> None:
    """systemd-sysusers (into a scratch root) creates robotd in the dialout and video groups."""
    etc = tmp_path / "etc"
    etc.mkdir()
    (etc / "passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (etc / "group").write_text("root:x:0:\ndialout:x:20:\nvideo:x:44:\n")
    subprocess.run(
        [
            shutil.which("systemd-sysusers"),
            f"--root={tmp_path}",
            str(SYSTEMD / "robotd.sysusers.conf"),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    groups = {
        line.split(":")[0]: line.split(":")[3] for line in (etc / "group").read_text().split()
    }
    assert ("robotd", "robotd") == (groups["dialout"], groups["video"])
