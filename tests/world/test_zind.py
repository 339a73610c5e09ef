"""The ZInD importer: places, frames and the parallax check on real same-room pairs."""

from __future__ import annotations

import csv

import pytest

from bench.parallax import Verifier, Views, measure_pair
from hal.world.manifest import World
from hal.world.render import CameraModel, ViewRenderer
from hal.world.zind import zind_dir

pytestmark = pytest.mark.zind


def test_every_partial_room_is_a_place(zind: World) -> None:
    """19 partial rooms become 19 places, 9 of them with two or more panoramas."""
    assert (19, 9) == (len(zind.places), sum(len(p.panoramas) > 1 for p in zind.places))
    # each on its floor (positions compare within one); the one complete room of several
    # partial rooms (kitchen, dining, hallway, living) is their area
    assert {"floor_01"} == {p.level for p in zind.places}
    areas = {p.id: p.area for p in zind.places if p.area}
    assert {f"partial_room_{n}" for n in ("06", "09", "10", "12", "17")} == set(areas)
    assert {"complete_room_06"} == set(areas.values())


def test_positions_are_the_floor_plan_mirrored_to_a_right_handed_frame(zind: World) -> None:
    """Each panorama stands at ZInD's (x, -y) in metres (pano_positions.csv)."""
    rows = list(csv.DictReader((zind_dir() / "pano_positions.csv").open()))
    want = {(r["partial_room"], r["pano"]): (float(r["x_m"]), -float(r["y_m"])) for r in rows}
    got = {
        (pl.id, p.id): (round(p.x_m, 3), round(p.y_m, 3))
        for pl in zind.places
        for p in pl.panoramas
    }
    assert {
        k: (pytest.approx(x, abs=2e-3), pytest.approx(y, abs=2e-3)) for k, (x, y) in want.items()
    } == got


def test_reference_is_the_primary_panorama(zind: World) -> None:
    """The first panorama of each place is ZInD's primary one."""
    rows = list(csv.DictReader((zind_dir() / "pano_positions.csv").open()))
    primary = {r["partial_room"]: r["pano"] for r in rows if r["is_primary"] == "True"}
    assert primary == {pl.id: pl.reference.id for pl in zind.places}


def test_yaw_is_minus_90_minus_the_floor_plan_rotation(zind: World) -> None:
    """Each panorama's middle column looks at world azimuth -90 - rotation (mirrored frame)."""
    rows = list(csv.DictReader((zind_dir() / "pano_positions.csv").open()))
    want = {
        r["pano"]: round((-90.0 - float(r["rotation_deg"]) + 180.0) % 360.0 - 180.0, 1)
        for r in rows
    }
    assert want == {p.id: round(p.yaw_deg, 1) for pl in zind.places for p in pl.panoramas}


def test_moving_towards_b_matches_b_better(zind: World) -> None:
    """Panorama A rendered moved towards B correlates with B's real view better than unmoved."""
    place = zind.place("partial_room_06")
    res = measure_pair(
        Views(ViewRenderer(zind, CameraModel(320, 240)), Verifier(), place),
        "pano_12",
        "pano_11",
        [0.0, 60.0, 120.0, 180.0, 240.0, 300.0],
    )
    assert res["ncc"]["unmoved"] < res["ncc"]["moved_0.5m"] < res["ncc"]["moved_to_B"]


def test_a_house_of_two_floors_keeps_its_floors_apart(zind: World, tmp_path) -> None:
    """Another home may have several floors, each with its own partial rooms numbered
    from 01: the sample tour's floor copied as a second one gives places named by floor,
    each on its level, with an area per floor's open plan; rendered, the benchmark's
    nearest-taught reference compares only within a floor. (Takes the `zind` fixture for
    its skip where the sample is absent.)"""
    import json

    from hal.world.dataset_render import RenderOptions, render_dataset
    from hal.world.manifest import WorldManifest, load_world, save_world
    from hal.world.zind import import_zind
    from vision.bench import Fold, load_corpus, nearest_taught
    from vision.config import preset

    data = json.loads((zind_dir() / "zind_data.json").read_text())
    data["merger"]["floor_02"] = data["merger"]["floor_01"]
    scales = data["scale_meters_per_coordinate"]
    scales["floor_02"] = scales["floor_01"]
    tour = tmp_path / "tour"
    tour.mkdir()
    (tour / "zind_data.json").write_text(json.dumps(data))
    (tour / "panos").symlink_to(zind_dir() / "panos")
    world = load_world(import_zind(tour, tmp_path / "world").parent)
    ids = {p.id for p in world.places}
    assert 38 == len(ids) and {"floor_01.partial_room_06", "floor_02.partial_room_06"} <= ids
    assert {"floor_01", "floor_02"} == {p.level for p in world.places}
    kitchen = world.place("floor_02.partial_room_06")
    assert ("floor_02", "floor_02.complete_room_06") == (kitchen.level, kitchen.area)
    # the two floors' kitchens stand at the same x, y: only the query's own floor counts
    keep = ("floor_01.partial_room_06", "floor_02.partial_room_06")
    places = [
        p.model_copy(
            update={
                "panoramas": [
                    q.model_copy(update={"file": str(world.pano_path(q))}) for q in p.panoramas
                ]
            }
        )
        for p in world.places
        if p.id in keep
    ]
    save_world(tmp_path / "two", WorldManifest(name="two", places=places))
    opts = RenderOptions(mode="real", camera=CameraModel(160, 120))
    render_dataset(load_world(tmp_path / "two"), tmp_path / "ds", opts, workers=2)
    corpus = load_corpus(tmp_path / "ds", preset("default"))
    q = ("floor_01.partial_room_06", "pano_11")
    db = [(v.place, v.visit) for v in corpus.visits if (v.place, v.visit) != q]
    got = nearest_taught(corpus, Fold("q", db, [q]), q, "floor_02.partial_room_06")
    assert got["nearest_answer_m"] is None and got["nearest_place"] == keep[0]
