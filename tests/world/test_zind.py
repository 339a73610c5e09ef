"""The ZInD importer: places, frames and the parallax check on real same-room pairs."""

from __future__ import annotations

import csv
import math

import pytest

from bench.parallax import Verifier, Views, measure_pair
from hal.world.manifest import World
from hal.world.render import CameraModel, ViewRenderer
from hal.world.zind import zind_dir

pytestmark = pytest.mark.zind


def _positions() -> list[dict[str, str]]:
    """pano_positions.csv's rows (the data folder's own table, not ZInD's), else skip."""
    path = zind_dir() / "pano_positions.csv"
    if not path.is_file():
        pytest.skip(f"{path} is absent: the positions are checked against it")
    return list(csv.DictReader(path.open()))


def _place_id(row: dict[str, str], rows: list[dict[str, str]]) -> str:
    """The place a row's panorama belongs to: its partial room, named by floor where the
    home has several (hal.world.zind)."""
    one_floor = len({r["floor"] for r in rows}) == 1
    return row["partial_room"] if one_floor else f"{row['floor']}.{row['partial_room']}"


def test_every_partial_room_is_a_place(zind_sample: World) -> None:
    """19 partial rooms become 19 places, 9 of them with two or more panoramas."""
    zind = zind_sample
    assert (19, 9) == (len(zind.places), sum(len(p.panoramas) > 1 for p in zind.places))
    # each on its floor (positions compare within one); the one complete room of several
    # partial rooms (kitchen, dining, hallway, living) is their area
    assert {"floor_01"} == {p.level for p in zind.places}
    areas = {p.id: p.area for p in zind.places if p.area}
    assert {f"partial_room_{n}" for n in ("06", "09", "10", "12", "17")} == set(areas)
    assert {"complete_room_06"} == set(areas.values())


def test_positions_are_the_floor_plan_mirrored_to_a_right_handed_frame(zind: World) -> None:
    """Each panorama stands at ZInD's (x, -y) in metres (pano_positions.csv)."""
    rows = _positions()
    want = {(_place_id(r, rows), r["pano"]): (float(r["x_m"]), -float(r["y_m"])) for r in rows}
    got = {
        (pl.id, p.id): (round(p.x_m, 3), round(p.y_m, 3))
        for pl in zind.places
        for p in pl.panoramas
    }
    assert {
        k: (pytest.approx(x, abs=2e-3), pytest.approx(y, abs=2e-3)) for k, (x, y) in want.items()
    } == got


def test_reference_is_the_primary_panorama(zind: World) -> None:
    """The first panorama of each place is ZInD's primary one (where it has one)."""
    rows = _positions()
    primary = {_place_id(r, rows): r["pano"] for r in rows if r["is_primary"] == "True"}
    assert primary == {pl.id: pl.reference.id for pl in zind.places if pl.id in primary}


def test_yaw_is_minus_90_minus_the_floor_plan_rotation(zind: World) -> None:
    """Each panorama's middle column looks at world azimuth -90 - rotation (mirrored frame)."""
    rows = _positions()
    want = {
        (_place_id(r, rows), r["pano"]): round(
            (-90.0 - float(r["rotation_deg"]) + 180.0) % 360.0 - 180.0, 1
        )
        for r in rows
    }
    got = {(pl.id, p.id): round(p.yaw_deg, 1) for pl in zind.places for p in pl.panoramas}
    assert want == got


def test_moving_towards_b_matches_b_better(zind_sample: World) -> None:
    """Panorama A rendered moved towards B correlates with B's real view better than unmoved."""
    place = zind_sample.place("partial_room_06")
    res = measure_pair(
        Views(ViewRenderer(zind_sample, CameraModel(320, 240)), Verifier(), place),
        "pano_12",
        "pano_11",
        [0.0, 60.0, 120.0, 180.0, 240.0, 300.0],
    )
    assert res["ncc"]["unmoved"] < res["ncc"]["moved_0.5m"] < res["ncc"]["moved_to_B"]


def test_a_house_of_two_floors_keeps_its_floors_apart(zind_sample: World, tmp_path) -> None:
    """Another home may have several floors, each with its own partial rooms numbered
    from 01: the sample tour's floor copied as a second one gives places named by floor,
    each on its level, with an area per floor's open plan; rendered, the benchmark's
    nearest-taught reference compares only within a floor. (Takes the `zind_sample`
    fixture for its skip where the sample is absent.)"""
    import json

    from hal.world.dataset_render import RenderOptions, render_dataset
    from hal.world.manifest import WorldManifest, load_world, save_world
    from hal.world.zind import import_zind
    from vision.bench_corpus import Fold, load_corpus
    from vision.bench_judge import nearest_taught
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


def test_a_floor_without_a_metric_scale_assumes_the_camera_height(zind: World, tmp_path) -> None:
    """ZInD gives some floors no metric scale (null): the import scales them by the camera
    height the sample's panoramas all stand at (1.435 m) instead of refusing the home, and
    says so in the world's description; on the sample that is the annotated scale."""
    import json

    from hal.world.manifest import load_world
    from hal.world.zind import import_zind

    data = json.loads((zind_dir() / "zind_data.json").read_text())
    floors = list(data["scale_meters_per_coordinate"])
    data["scale_meters_per_coordinate"] = {floor: None for floor in floors}
    tour = tmp_path / "tour"
    tour.mkdir()
    (tour / "zind_data.json").write_text(json.dumps(data))
    (tour / "panos").symlink_to(zind_dir() / "panos")
    world = load_world(import_zind(tour, tmp_path / "world").parent)
    assert "metres assume the camera 1.435 m above the floor" in world.manifest.description
    got = {(pl.id, p.id): (p.x_m, p.y_m) for pl in world.places for p in pl.panoramas}
    want = {(pl.id, p.id): (p.x_m, p.y_m) for pl in zind.places for p in pl.panoramas}
    assert got.keys() == want.keys()
    # the sample's annotated scale puts every camera at 1.435 m: the same positions
    worst = max(math.dist(got[k], want[k]) for k in want)
    assert worst < 0.05


def test_a_file_given_as_the_tour_is_asked_whether_it_is_a_tour_folder(tmp_path) -> None:
    """A file (a video, a zip of the tour) given as the tour folder is refused as a missing
    zind_data.json is, not with the OS's "[Errno 20] Not a directory"."""
    from hal.world.zind import import_zind
    from robotd.errors import DatasetError

    (tmp_path / "tour.zip").write_text("")
    want = f"tour.zip/zind_data.json: not found \\(is {tmp_path}/tour.zip a ZInD tour folder\\?\\)"
    with pytest.raises(DatasetError, match=want):
        import_zind(tmp_path / "tour.zip", tmp_path / "world")


def test_a_folder_of_homes_is_refused_by_the_import_with_its_tours_named(tmp_path) -> None:
    """ZInD ships one folder per home; given their parent, the import names them, and the
    benchmark finds each (hal.world.zind.zind_tours)."""
    from hal.world.zind import import_zind, zind_tours
    from robotd.errors import DatasetError

    for name in ("001", "000"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "zind_data.json").write_text("{}")
    (tmp_path / "notes").mkdir()
    assert [tmp_path / "000", tmp_path / "001"] == zind_tours(tmp_path)
    assert [tmp_path / "000"] == zind_tours(tmp_path / "000")
    with pytest.raises(DatasetError, match="it holds the tours 000, 001: import each"):
        import_zind(tmp_path, tmp_path / "world")


def test_an_import_that_fails_leaves_no_world_behind(zind: World, tmp_path) -> None:
    """A panorama the annotations name but the folder lacks is refused by name, and the
    output folder keeps what it held (a benchmark's cache must not keep a broken world)."""
    from hal.world.zind import import_zind
    from robotd.errors import DatasetError

    tour = tmp_path / "tour"
    (tour / "panos").mkdir(parents=True)
    (tour / "zind_data.json").symlink_to(zind_dir() / "zind_data.json")
    for f in sorted((zind_dir() / "panos").iterdir())[1:]:
        (tour / "panos" / f.name).symlink_to(f)
    missing = sorted((zind_dir() / "panos").iterdir())[0].name
    want = f"tour: zind_data.json names panos/{missing} \\(place .*\\), which is not there"
    with pytest.raises(DatasetError, match=want):
        import_zind(tour, tmp_path / "world")
    assert not (tmp_path / "world").exists()
    assert [] == [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_room_annotated_with_its_ceiling_below_the_camera_is_rendered_by_rotation(
    zind: World, tmp_path
) -> None:
    """An annotation the renderer cannot use as a room (here a ceiling below the camera)
    costs that room its parallax, not the home its import: the place keeps its
    panoramas with no layout, every other place its own."""
    import json

    from hal.world.manifest import load_world
    from hal.world.zind import import_zind

    data = json.loads((zind_dir() / "zind_data.json").read_text())
    floor = next(iter(data["merger"].values()))
    partial, panos = next(
        (p, panos) for rooms in floor.values() for p, panos in rooms.items() if len(panos) > 1
    )
    for pano in panos.values():
        pano["ceiling_height"] = 0.5 * float(pano["camera_height"])
    tour = tmp_path / "tour"
    tour.mkdir()
    (tour / "zind_data.json").write_text(json.dumps(data))
    (tour / "panos").symlink_to(zind_dir() / "panos")
    world = load_world(import_zind(tour, tmp_path / "world").parent)
    bad = next(p for p in world.places if p.id.endswith(partial))
    assert bad.layout is None and all(p.layout is None for p in bad.panoramas)
    assert len(bad.panoramas) == len(panos)
    others = {p.id: p.layout is None for p in world.places if p.id != bad.id}
    assert others == {p.id: p.layout is None for p in zind.places if p.id != bad.id}


def test_a_room_without_layouts_is_imported_from_what_ZInD_gives(zind: World, tmp_path) -> None:
    """ZInD leaves layouts out for some rooms (a closet annotated from outside): a place
    whose primary panorama has no raw layout takes its room from another panorama's, one
    whose panoramas have none is rendered by rotation, and a panorama without a visible
    layout keeps none; the home is imported all the same, every other place as before."""
    import json

    from hal.world.manifest import load_world
    from hal.world.zind import import_zind

    data = json.loads((zind_dir() / "zind_data.json").read_text())
    floor = next(iter(data["merger"].values()))
    several = [
        (p, panos) for rooms in floor.values() for p, panos in rooms.items() if len(panos) > 1
    ]
    (moved, moved_panos), (bare, bare_panos) = several[0], several[1]
    primary = next(n for n, p in moved_panos.items() if p.get("is_primary"))
    del moved_panos[primary]["layout_raw"], moved_panos[primary]["layout_visible"]
    for pano in bare_panos.values():
        pano.pop("layout_raw"), pano.pop("layout_visible", None), pano.pop("layout_complete", None)
    tour = tmp_path / "tour"
    tour.mkdir()
    (tour / "zind_data.json").write_text(json.dumps(data))
    (tour / "panos").symlink_to(zind_dir() / "panos")
    world = load_world(import_zind(tour, tmp_path / "world").parent)
    by_id = {p.id: p for p in world.places}
    was = {p.id: p for p in zind.places}
    m = next(i for i in by_id if i.endswith(moved))
    b = next(i for i in by_id if i.endswith(bare))
    assert by_id[m].panoramas[0].id == primary and by_id[m].panoramas[0].layout is None
    assert by_id[m].layout is not None
    # the same room as annotated from another panorama (in the sample, the very same)
    got, ref = by_id[m].layout.floor_polygon_m, was[m].layout.floor_polygon_m
    assert len(got) == len(ref)
    assert max(math.dist(min(ref, key=lambda r: math.dist(r, g)), g) for g in got) < 0.05
    assert by_id[b].layout is None and all(p.layout is None for p in by_id[b].panoramas)
    assert len(by_id[b].panoramas) == len(bare_panos)
    for i, p in was.items():
        if i not in (m, b):
            assert by_id[i].layout == p.layout
            assert [q.layout for q in by_id[i].panoramas] == [q.layout for q in p.panoramas]
