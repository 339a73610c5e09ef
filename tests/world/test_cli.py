"""The `offload dataset` and `offload world` commands, run through offload.cli.main."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hal.world.manifest import World
from offload.cli import main
from offload.cli_dataset import parse_size
from robotd.errors import ConfigError


def test_world_check_lists_the_demo_places(capsys: pytest.CaptureFixture[str]) -> None:
    """`offload world check demo --json` lists the six demo places."""
    assert 0 == main(["world", "check", "demo", "--json"])
    places = [p["place"] for p in json.loads(capsys.readouterr().out)["places"]]
    assert ["kitchen", "living", "bedroom", "office", "hallway", "lab"] == places


def test_dataset_render_writes_the_layout(small_world: World, tmp_path: Path) -> None:
    """`offload dataset render --size 64x48` writes 36 frames per visit."""
    out = tmp_path / "ds"
    assert 0 == main(
        [
            "dataset",
            "render",
            "--world",
            str(small_world.root),
            "--out",
            str(out),
            "--size",
            "64x48",
            "--json",
        ]
    )
    assert 4 * 36 == len(list(out.glob("*/*/*.jpg")))


def test_bad_size_is_a_config_error() -> None:
    """--size that is not WxH is refused naming the option."""
    with pytest.raises(ConfigError, match="--size"):
        parse_size("640by480")


def test_unknown_world_exits_with_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A world folder without world.json exits 2 with a message naming world.json."""
    assert (2, True) == (
        main(["world", "check", str(tmp_path)]),
        "world.json" in capsys.readouterr().err,
    )
