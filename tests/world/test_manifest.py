"""The world format: the demo world loads, and malformed manifests name what is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hal.world.manifest import World, load_world
from robotd.errors import DatasetError


def _write(root: Path, doc: dict) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "world.json").write_text(json.dumps(doc))
    return root


def _doc(**place_kw: object) -> dict:
    place = {
        "id": "room",
        "panoramas": [{"id": "A", "file": "a.jpg", "x_m": 1.0, "y_m": 1.0}],
        "layout": {
            "floor_polygon_m": [[0, 0], [4, 0], [4, 3], [0, 3]],
            "camera_height_m": 1.0,
            "ceiling_height_m": 2.5,
        },
    }
    place.update(place_kw)
    return {"format": "placerec-world", "version": 1, "name": "t", "places": [place]}


def test_demo_world_has_six_places_of_three_visits(demo: World) -> None:
    """The embedded demo world holds 6 places with visits A, B, C each."""
    assert [["A", "B", "C"]] * 6 == [[p.id for p in pl.panoramas] for pl in demo.places]


def test_demo_world_visits_are_decimetres_apart(demo: World) -> None:
    """Every demo visit stands 0.2-0.5 m from the place's reference panorama."""
    ref_dist = [
        round(((p.x_m - pl.reference.x_m) ** 2 + (p.y_m - pl.reference.y_m) ** 2) ** 0.5, 2)
        for pl in demo.places
        for p in pl.panoramas[1:]
    ]
    assert all(0.2 <= d <= 0.5 for d in ref_dist)


def test_misspelt_key_is_named(tmp_path: Path) -> None:
    """An unknown key is refused with its location in the message."""
    doc = _doc()
    doc["places"][0]["panoramas"][0]["yaw"] = 3.0
    with pytest.raises(DatasetError, match=r"places\.0\.panoramas\.0\.yaw"):
        load_world(_write(tmp_path / "w", doc), check_files=False)


def test_panorama_outside_floor_polygon_is_refused(tmp_path: Path) -> None:
    """A panorama standing outside its room's floor polygon is an error naming it."""
    doc = _doc(panoramas=[{"id": "A", "file": "a.jpg", "x_m": 9.0, "y_m": 1.0}])
    with pytest.raises(DatasetError, match=r"room/A.*outside the floor polygon"):
        load_world(_write(tmp_path / "w", doc), check_files=False)


def test_camera_above_ceiling_is_refused(tmp_path: Path) -> None:
    """A layout whose camera is above its ceiling is refused."""
    doc = _doc()
    doc["places"][0]["layout"]["camera_height_m"] = 3.0
    with pytest.raises(DatasetError, match="camera_height_m"):
        load_world(_write(tmp_path / "w", doc), check_files=False)


def test_missing_panorama_file_is_named(tmp_path: Path) -> None:
    """A manifest naming a panorama file that does not exist is refused, naming the file."""
    with pytest.raises(DatasetError, match=r"a\.jpg"):
        load_world(_write(tmp_path / "w", _doc()))


def test_duplicate_place_ids_are_refused(tmp_path: Path) -> None:
    """Two places with one id are refused."""
    doc = _doc()
    doc["places"].append(doc["places"][0])
    with pytest.raises(DatasetError, match="duplicate place ids"):
        load_world(_write(tmp_path / "w", doc), check_files=False)


def test_missing_manifest_is_named(tmp_path: Path) -> None:
    """A folder without world.json is refused, naming the expected file."""
    with pytest.raises(DatasetError, match=r"world\.json"):
        load_world(tmp_path)


@pytest.mark.parametrize("bad", ["..", ".", ".hidden", "-x", "_x", "x" * 129])
def test_place_id_that_is_not_a_folder_name_is_refused(tmp_path: Path, bad: str) -> None:
    """A place id such as ".." (its dataset folder would be outside the dataset), or one
    a dataset's name rule refuses (vision.names: "_x" would render a dataset that `offload
    bench` cannot read), is refused naming places.0.id."""
    with pytest.raises(DatasetError, match=r"places\.0\.id"):
        load_world(_write(tmp_path / "w", _doc(id=bad)), check_files=False)


def test_panorama_id_that_is_not_a_folder_name_is_refused(tmp_path: Path) -> None:
    """A panorama id ".." (a real-mode visit folder) is refused naming it."""
    doc = _doc(panoramas=[{"id": "..", "file": "a.jpg", "x_m": 1.0, "y_m": 1.0}])
    with pytest.raises(DatasetError, match=r"places\.0\.panoramas\.0\.id"):
        load_world(_write(tmp_path / "w", doc), check_files=False)


def test_nan_in_world_json_is_refused(tmp_path: Path) -> None:
    """NaN (which json reads) as a panorama's yaw is refused naming the key, not
    rendered as garbage."""
    doc = _doc(panoramas=[{"id": "A", "file": "a.jpg", "x_m": 1.0, "y_m": 1.0, "yaw_deg": "X"}])
    root = _write(tmp_path / "w", doc)
    (root / "world.json").write_text((root / "world.json").read_text().replace('"X"', "NaN"))
    with pytest.raises(DatasetError, match=r"places\.0\.panoramas\.0\.yaw_deg"):
        load_world(root, check_files=False)


def test_nan_in_a_polygon_is_refused(tmp_path: Path) -> None:
    """A floor polygon with Infinity in it is refused naming floor_polygon_m."""
    root = _write(tmp_path / "w", _doc())
    text = (root / "world.json").read_text().replace("[4, 3]", "[Infinity, 3]")
    (root / "world.json").write_text(text)
    with pytest.raises(DatasetError, match=r"floor_polygon_m"):
        load_world(root, check_files=False)
