"""`offload keys`: the key folder layout and its safety rules."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from offload.cli import main
from offload.keys import init_keys, load_keypair
from robotd.errors import ConfigError


def test_init_layout(tmp_path: Path) -> None:
    """init makes worker and robot pairs and authorises each in its folder."""
    init_keys(tmp_path)
    names = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert [
        "robot.key",
        "robot.key_secret",
        "robots/robot.key",
        "worker.key",
        "worker.key_secret",
        "workers/worker.key",
    ] == names


def test_secret_keys_private(tmp_path: Path) -> None:
    """Secret key files are readable by their owner only."""
    init_keys(tmp_path)
    assert 0o600 == stat.S_IMODE((tmp_path / "worker.key_secret").stat().st_mode)


def test_init_refuses_overwrite(tmp_path: Path) -> None:
    """A second init would lock robots out, so it is refused."""
    init_keys(tmp_path)
    with pytest.raises(ConfigError):
        init_keys(tmp_path)


def test_cli_add_robot_authorises_it(tmp_path: Path) -> None:
    """`offload keys add DIR NAME` makes a pair and authorises its public key."""
    main(["keys", "init", str(tmp_path)])
    main(["keys", "add", str(tmp_path), "pioneer2"])
    assert (
        load_keypair(tmp_path / "pioneer2").public
        == load_keypair(tmp_path / "robots" / "pioneer2.key").public
    )


def test_missing_key_names_file(tmp_path: Path) -> None:
    """Loading a missing key is a ConfigError naming where it looked."""
    with pytest.raises(ConfigError, match="nobody"):
        load_keypair(tmp_path / "nobody")
