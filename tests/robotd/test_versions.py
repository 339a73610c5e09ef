"""`--version` of robotd, robotctl and offload, as real processes: the release installed,
the wire protocol and the schemas, the same on each; and robotd --print-config showing
jobs.retry_max_s, unset, as a comment with the value it takes."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest

from offload.protocol import PROTOCOL_VERSION
from robotd.jobs_file import SCHEMA_VERSION as JOBS_SCHEMA_VERSION
from robotd.settings import load_settings
from vision.schema import SCHEMA_VERSION

ROOT = Path(__file__).resolve().parents[2]


def _run(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


@pytest.mark.parametrize(
    ("prog", "module"),
    [("robotd", "robotd.main"), ("robotctl", "robotd.robotctl"), ("offload", "offload.cli")],
)
def test_version_says_the_release_protocol_and_schemas(prog: str, module: str) -> None:
    """Exit 0 and one line: the package's version, protocol, keypoint and job schemas."""
    run = _run(module, "--version")
    assert (0, "") == (run.returncode, run.stderr)
    assert (
        f"{prog} {version('robot-placerec')}: wire protocol {PROTOCOL_VERSION}, keypoint"
        f" database schema {SCHEMA_VERSION}, job store schema {JOBS_SCHEMA_VERSION}\n"
    ) == run.stdout


def _print_config(tmp_path: Path, jobs: str) -> str:
    cfg = tmp_path / "robotd.toml"
    cfg.write_text(f"[worker]\ninsecure = true\n[jobs]\n{jobs}")
    run = _run("robotd.main", "--config", str(cfg), "--print-config")
    assert 0 == run.returncode, run.stderr
    return run.stdout


def _jobs_section(text: str) -> list[str]:
    lines = text.splitlines()
    start = lines.index("[jobs]")
    end = lines.index("", start)
    return lines[start + 1 : end]


def test_print_config_shows_an_unset_retry_max_as_its_default(tmp_path: Path) -> None:
    """The last line of [jobs]: the 60 s it takes, as a comment."""
    got = _jobs_section(_print_config(tmp_path, ""))
    assert "# retry_max_s = 60.0   # unset: 60 s, or retry_after_s if longer" == got[-1]


def test_print_config_shows_an_unset_retry_max_as_a_longer_retry_after(tmp_path: Path) -> None:
    """retry_after_s = 120 (a file from before the back-off): the cap it takes is 120."""
    got = _jobs_section(_print_config(tmp_path, "retry_after_s = 120\n"))
    assert "# retry_max_s = 120.0   # unset: 60 s, or retry_after_s if longer" == got[-1]


def test_print_config_prints_a_set_retry_max_as_a_key(tmp_path: Path) -> None:
    """Set, it is a key like the others, and no comment."""
    got = _jobs_section(_print_config(tmp_path, "retry_max_s = 30\n"))
    assert (["retry_max_s = 30.0"], []) == (
        [x for x in got if x.startswith("retry_max_s")],
        [x for x in got if x.startswith("#")],
    )


def test_print_config_with_the_comment_loads_back_the_same(tmp_path: Path) -> None:
    """The comment changes nothing: the printed TOML loads to the same settings."""
    out = _print_config(tmp_path, "")
    again = tmp_path / "again.toml"
    again.write_text(out)
    tomllib.loads(out)
    assert load_settings(tmp_path / "robotd.toml").model_dump() == load_settings(again).model_dump()
