"""Settings: TOML file, ROBOTD_ environment, errors naming the key, --print-config."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from robotd.errors import ConfigError
from robotd.settings import load_settings


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for k in list(os.environ):
        if k.upper().startswith("ROBOTD_"):
            monkeypatch.delenv(k)


def _toml(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robotd.toml"
    p.write_text(text)
    return p


def test_defaults_are_the_thesis_sweep(tmp_path: Path) -> None:
    """With an empty file the sweep is 36 frames of 10 degrees, a localise sweep taking
    them every 30 degrees round first (robotd.order)."""
    s = load_settings(_toml(tmp_path, ""))
    assert (36, 10.0, 30.0) == (s.sweep.frames, s.sweep.step_deg, s.sweep.coarse_deg)


def test_toml_values_are_read(tmp_path: Path) -> None:
    """A value in the TOML file is used."""
    s = load_settings(_toml(tmp_path, '[base]\nurl = "sim://?world=demo"\n'))
    assert "sim://?world=demo" == s.base.url


def test_environment_overrides_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """ROBOTD_SWEEP__STEP_DEG beats the file."""
    monkeypatch.setenv("ROBOTD_SWEEP__STEP_DEG", "5")
    s = load_settings(_toml(tmp_path, "[sweep]\nstep_deg = 20\n"))
    assert 5.0 == s.sweep.step_deg


def test_typo_in_file_names_the_key(tmp_path: Path) -> None:
    """A misspelt key in the file is a ConfigError naming it."""
    with pytest.raises(ConfigError, match=r"sweep\.step_dg: unknown key"):
        load_settings(_toml(tmp_path, "[sweep]\nstep_dg = 5\n"))


def test_bad_value_names_the_key(tmp_path: Path) -> None:
    """An out-of-range value is a ConfigError naming the key."""
    with pytest.raises(ConfigError, match=r"camera\.jpeg_quality"):
        load_settings(_toml(tmp_path, "[camera]\njpeg_quality = 500\n"))


def test_stop_on_is_place_or_area(tmp_path: Path) -> None:
    """`sweep.stop_on` is read, and anything but place or area is refused by name."""
    assert "area" == load_settings(_toml(tmp_path, '[sweep]\nstop_on = "area"\n')).sweep.stop_on
    with pytest.raises(ConfigError, match=r"sweep\.stop_on"):
        load_settings(_toml(tmp_path, '[sweep]\nstop_on = "room"\n'))


def test_typo_in_environment_names_the_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An unknown top-level ROBOTD_ variable is a ConfigError naming it."""
    monkeypatch.setenv("ROBOTD_STATE_DIRR", "/tmp/x")
    with pytest.raises(ConfigError, match="ROBOTD_STATE_DIRR"):
        load_settings(_toml(tmp_path, ""))


def test_nested_typo_in_environment_names_the_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An unknown nested ROBOTD_ variable is a ConfigError naming the key."""
    monkeypatch.setenv("ROBOTD_SWEEP__FRAMS", "3")
    with pytest.raises(ConfigError, match=r"sweep\.frams"):
        load_settings(_toml(tmp_path, ""))


def test_missing_explicit_config_is_an_error(tmp_path: Path) -> None:
    """--config naming a missing file is a ConfigError."""
    with pytest.raises(ConfigError, match="does not exist"):
        load_settings(tmp_path / "nope.toml")


def test_min_frames_above_frames_is_an_error(tmp_path: Path) -> None:
    """min_frames larger than frames is rejected."""
    with pytest.raises(ConfigError, match="min_frames"):
        load_settings(_toml(tmp_path, "[sweep]\nframes = 4\nmin_frames = 5\n"))


def test_a_coarse_step_must_be_a_multiple_of_the_step(tmp_path: Path) -> None:
    """sweep.coarse_deg 30 over 10 deg steps is a sweep order; 25 is refused at load."""
    assert 30.0 == load_settings(_toml(tmp_path, "[sweep]\ncoarse_deg = 30\n")).sweep.coarse_deg
    with pytest.raises(ConfigError, match=r"sweep.*coarse_deg 25 is not a multiple"):
        load_settings(_toml(tmp_path, "[sweep]\ncoarse_deg = 25\n"))


def test_print_config_round_trips(tmp_path: Path) -> None:
    """`robotd --print-config` prints TOML that loads back to the same settings."""
    cfg = _toml(tmp_path, "[sweep]\nframes = 12\n[worker]\ninsecure = true\n")
    out = subprocess.run(
        [sys.executable, "-m", "robotd.main", "--config", str(cfg), "--print-config"],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    again = load_settings(_toml(tmp_path, out))
    assert load_settings(cfg).model_dump() == again.model_dump()


def test_robotd_exits_2_naming_the_key(tmp_path: Path) -> None:
    """robotd with a typo in its config exits 2 and names the key on stderr."""
    cfg = _toml(tmp_path, "[sweep]\nstep_dg = 5\n")
    r = subprocess.run(
        [sys.executable, "-m", "robotd.main", "--config", str(cfg), "--print-config"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert (2, True) == (r.returncode, "sweep.step_dg" in r.stderr)


def test_example_config_is_valid() -> None:
    """systemd/robotd.toml.example loads without error."""
    example = Path(__file__).parents[2] / "systemd" / "robotd.toml.example"
    s = load_settings(example)
    assert tomllib.loads(example.read_text())["base"]["url"] == s.base.url
