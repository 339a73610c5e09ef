"""`render_dataset`: the dataset layout, truth.json, and a seeded sweep that repeats."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hal.world.dataset_render import RenderOptions, render_dataset
from hal.world.manifest import World
from hal.world.render import CameraModel
from robotd.errors import DatasetError

SMALL = CameraModel(80, 60)
HEADINGS = [f"{k * 10:03d}.jpg" for k in range(36)]


def test_real_mode_writes_36_headings_per_panorama(small_world: World, tmp_path: Path) -> None:
    """Mode real: one visit per panorama, files 000.jpg ... 350.jpg and truth.json."""
    render_dataset(small_world, tmp_path / "ds", RenderOptions(mode="real", camera=SMALL))
    got = {
        f"{p.parent.name}/{p.name}": sorted(f.name for f in p.iterdir())
        for p in sorted((tmp_path / "ds").glob("*/*"))
    }
    assert {
        f"{pl}/{v}": sorted([*HEADINGS, "truth.json"])
        for pl in ("hallway", "kitchen")
        for v in "AB"
    } == got


def test_real_mode_truth_is_in_the_reference_frame(small_world: World, tmp_path: Path) -> None:
    """A visit's true headings are its yaw relative to the reference plus the sweep heading."""
    render_dataset(small_world, tmp_path / "ds", RenderOptions(mode="real", camera=SMALL))
    truth = json.loads((tmp_path / "ds" / "kitchen" / "B" / "truth.json").read_text())
    place = small_world.place("kitchen")
    yaw = place.panorama("B").yaw_deg - place.reference.yaw_deg
    assert [round((yaw + 10 * k) % 360, 4) for k in range(36)] == truth["headings_deg"]


def test_seeded_thesis_sweep_repeats_byte_for_byte(small_world: World, tmp_path: Path) -> None:
    """Two thesis-mode renders with one seed write identical frames and truth."""
    for name in ("one", "two"):
        render_dataset(
            small_world, tmp_path / name, RenderOptions(mode="thesis", camera=SMALL, seed=7)
        )
    files = sorted(
        p.relative_to(tmp_path / "one")
        for p in (tmp_path / "one").rglob("*")
        if p.is_file() and p.name != "dataset.json"
    )
    assert [(tmp_path / "one" / f).read_bytes() for f in files] == [
        (tmp_path / "two" / f).read_bytes() for f in files
    ]


def test_parallel_render_writes_the_serial_files(small_world: World, tmp_path: Path) -> None:
    """Places rendered in two processes give the serial render's files byte for byte."""
    for name, workers in (("serial", 1), ("parallel", 2)):
        opts = RenderOptions(mode="thesis", camera=SMALL, seed=7)
        render_dataset(small_world, tmp_path / name, opts, workers=workers)
    serial, parallel = (
        {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file()}
        for root in (tmp_path / "serial", tmp_path / "parallel")
    )
    assert serial == parallel


def test_thesis_mode_visits_and_displacements(small_world: World, tmp_path: Path) -> None:
    """Thesis mode writes visits A-E, each within 0.3 m of the reference, E with env change."""
    render_dataset(small_world, tmp_path / "ds", RenderOptions(mode="thesis", camera=SMALL, seed=1))
    truths = [
        json.loads((tmp_path / "ds" / "kitchen" / v / "truth.json").read_text()) for v in "ABCDE"
    ]
    summary = [
        (t["visit"], (t["x_m"] ** 2 + t["y_m"] ** 2) ** 0.5 <= 0.3, t["env_change"]) for t in truths
    ]
    assert [
        ("A", True, False),
        ("B", True, False),
        ("C", True, False),
        ("D", True, False),
        ("E", True, True),
    ] == summary


def test_thesis_mode_place_without_layout_stays_at_its_panorama(
    small_world: World, tmp_path: Path
) -> None:
    """A place without a layout gets undisplaced, rotation-only thesis visits."""
    kitchen = small_world.place("kitchen").model_copy(update={"layout": None})
    places = [kitchen, small_world.place("hallway")]
    world = World(small_world.root, small_world.manifest.model_copy(update={"places": places}))
    render_dataset(world, tmp_path / "ds", RenderOptions(mode="thesis", camera=SMALL))
    truth = json.loads((tmp_path / "ds" / "kitchen" / "B" / "truth.json").read_text())
    assert (0.0, 0.0, False) == (truth["x_m"], truth["y_m"], truth["parallax"])


def test_thesis_mode_without_any_layout_is_refused(small_world: World, tmp_path: Path) -> None:
    """Thesis mode on a world without layouts is refused."""
    places = [p.model_copy(update={"layout": None}) for p in small_world.places]
    world = World(small_world.root, small_world.manifest.model_copy(update={"places": places}))
    with pytest.raises(DatasetError, match="layouts"):
        render_dataset(world, tmp_path / "ds", RenderOptions(mode="thesis", camera=SMALL))
