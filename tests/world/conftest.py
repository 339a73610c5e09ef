"""Fixtures: the embedded demo world, a small world made from two of its places, and the
ZInD tour imported as a world (skipped where ../shared/data/zind is absent; what holds
only for ZInD's sample tour, which the data folder ships, is skipped for another home)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from hal.world.manifest import World, WorldManifest, load_world, save_world
from hal.world.zind import import_zind, zind_dir


@pytest.fixture(scope="session")
def demo() -> World:
    return load_world("demo")


@pytest.fixture()
def small_world(tmp_path: Path, demo: World) -> World:
    """Two demo places (kitchen, hallway) with two panoramas each, by absolute path."""
    places = []
    for pid in ("kitchen", "hallway"):
        place = demo.place(pid)
        panos = [p.model_copy(update={"file": str(demo.pano_path(p))}) for p in place.panoramas[:2]]
        places.append(place.model_copy(update={"panoramas": panos}))
    root = tmp_path / "small"
    save_world(root, WorldManifest(name="small", places=places))
    return load_world(root)


@pytest.fixture(scope="session")
def zind(tmp_path_factory: pytest.TempPathFactory) -> World:
    zdir = zind_dir()
    if not (zdir / "zind_data.json").is_file():
        pytest.skip(f"ZInD not found at {zdir} (set PLACEREC_ZIND)")
    out = tmp_path_factory.mktemp("zind_world")
    import_zind(zdir, out)
    return load_world(out)


# sha256 of the sample tour's zind_data.json (ZInD's sample_tour/000, ../shared/data/zind)
SAMPLE_TOUR = "e457b0f367cb7678f03ca00ef80db2221a6a69aaeb2250754e78ac72e42bbeb2"


@pytest.fixture(scope="session")
def zind_sample(zind: World) -> World:
    """The ZInD world where it is the sample tour, whose rooms the tests name."""
    path = zind_dir() / "zind_data.json"
    if hashlib.sha256(path.read_bytes()).hexdigest() != SAMPLE_TOUR:
        pytest.skip(f"{path} is not ZInD's sample tour these tests know by its rooms")
    return zind
