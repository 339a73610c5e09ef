"""The scale world generator: reproducible, prefix-stable, loadable."""

from __future__ import annotations

from pathlib import Path

import pytest

from hal.world.generate import generate_world
from hal.world.manifest import load_world
from robotd.errors import DatasetError


def _bytes(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_same_seed_generates_the_same_world(tmp_path: Path) -> None:
    """Two runs with one seed write identical files."""
    for name in ("a", "b"):
        generate_world(tmp_path / name, 2, seed=4, visits=2, pano_width=256)
    assert _bytes(tmp_path / "a") == _bytes(tmp_path / "b")


def test_smaller_world_is_a_prefix_of_a_bigger_one(tmp_path: Path) -> None:
    """Place k depends only on (seed, k): 1 place equals the first of 2."""
    generate_world(tmp_path / "one", 1, seed=4, visits=1, pano_width=256)
    generate_world(tmp_path / "two", 2, seed=4, visits=1, pano_width=256)
    pano = "panos/g00000_A.jpg"
    assert (tmp_path / "one" / pano).read_bytes() == (tmp_path / "two" / pano).read_bytes()


def test_generated_world_validates_with_layouts(tmp_path: Path) -> None:
    """A generated world loads, with N places, each with a layout and its visits."""
    generate_world(tmp_path / "w", 3, seed=1, visits=2, pano_width=256)
    world = load_world(tmp_path / "w")
    assert [("g00000", 2, True), ("g00001", 2, True), ("g00002", 2, True)] == [
        (p.id, len(p.panoramas), p.layout is not None) for p in world.places
    ]


def test_generating_into_a_world_that_exists_is_refused(tmp_path: Path) -> None:
    """A second generate into a world's folder is refused (it replaced world.json and
    left the old world's panoramas beside the new ones), and the world is kept."""
    generate_world(tmp_path / "w", 2, seed=4, visits=1, pano_width=256)
    before = _bytes(tmp_path / "w")
    with pytest.raises(DatasetError, match="not empty"):
        generate_world(tmp_path / "w", 1, seed=5, visits=1, pano_width=256)
    assert before == _bytes(tmp_path / "w")


def test_an_interrupted_generate_leaves_nothing(tmp_path: Path) -> None:
    """Ctrl-C after the first panorama leaves no half world (panoramas without
    world.json) where the world was to be, nor the folder it was written in."""

    def interrupt(what: str) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_world(tmp_path / "w", 2, seed=4, visits=1, pano_width=256, progress=interrupt)
    assert [] == sorted(p.name for p in tmp_path.iterdir())
