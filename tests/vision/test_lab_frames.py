"""A lab's own frames, checked before a benchmark's minutes of extraction
(vision.bench_request.check_request, vision.dataset): the camera measured where
dataset.json does not say it, frames too large or cut short refused by name, frames of
different sizes in a place said, and refusals that say what to do."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.world.equirect import render_view
from robotd.errors import DatasetError
from vision.bench_request import check_request
from vision.dataset import MAX_PIXELS, frame_size, scan

PANOS = Path(__file__).resolve().parents[2] / "hal" / "world" / "demo" / "panos"


def lab_sweep(folder: Path, pano: np.ndarray, size=(160, 120), hfov_deg=60.0) -> None:
    """36 frames of `pano` at `hfov_deg`, as a lab's own camera takes them (no truth.json)."""
    folder.mkdir(parents=True)
    for h in range(0, 360, 10):
        cv2.imwrite(str(folder / f"{h:03d}.jpg"), render_view(pano, h, *size, hfov_deg))


@pytest.fixture(scope="module")
def lab60(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two places, one visit each, taken at 60 deg, no dataset.json."""
    root = tmp_path_factory.mktemp("lab60")
    for place in ("kitchen", "bedroom"):
        lab_sweep(root / place / "A", cv2.imread(str(PANOS / f"{place}_A.jpg")))
    return root


def test_a_lab_camera_is_measured_and_scored_at_where_dataset_json_has_none(lab60):
    """No hfov_deg in dataset.json: the benchmark measures the camera as an import stores
    it and scores at what a worker would read the sweeps at, saying so."""
    said: list[str] = []
    got = check_request(lab60, ["default"], ["lopo"], 0.0, say=said.append)
    assert abs(got.configs[0].votes.hfov_deg - 60.0) < 0.5
    assert 1 == len(said)
    hfov = f"{got.configs[0].votes.hfov_deg:.1f}"
    assert said[0].startswith("dataset.json gives no hfov_deg; the camera measured bedroom/A ")
    assert f"scoring default at {hfov} deg, as a worker reads these sweeps" in said[0]
    assert said[0].endswith(f'"hfov_deg": {hfov} in {lab60 / "dataset.json"}')


def test_a_configuration_that_sets_its_field_of_view_is_not_measured_for(lab60):
    """default+votes.hfov_deg=55 is scored at 55, with nothing measured or said."""
    said: list[str] = []
    got = check_request(lab60, ["default+votes.hfov_deg=55"], ["lopo"], 0.0, say=said.append)
    assert (55.0, []) == (got.configs[0].votes.hfov_deg, said)


def test_a_dataset_json_field_of_view_is_used_unmeasured(tmp_path, lab60):
    """make bench's renders and exports carry hfov_deg: used as it is, nothing said."""
    ds = tmp_path / "ds"
    for place in ("kitchen", "bedroom"):
        (ds / place).mkdir(parents=True)
        (ds / place / "A").symlink_to(lab60 / place / "A")
    (ds / "dataset.json").write_text(json.dumps({"hfov_deg": 48.8}))
    said: list[str] = []
    got = check_request(ds, ["default"], ["lopo"], 0.0, say=said.append)
    assert (48.8, []) == (got.configs[0].votes.hfov_deg, said)


def test_sweeps_too_bare_to_measure_are_said_with_the_field_of_view_used(tmp_path):
    """Bare walls: nothing measured, and the line says so and what it scores at."""
    rng = np.random.default_rng(0)
    for place in ("hall", "lab"):
        (tmp_path / place / "A").mkdir(parents=True)
        for h in range(0, 360, 10):
            grey = np.full((120, 160, 3), int(rng.integers(90, 110)), np.uint8)
            cv2.imwrite(str(tmp_path / place / "A" / f"{h:03d}.jpg"), grey)
    said: list[str] = []
    got = check_request(tmp_path, ["default"], ["lopo"], 0.0, say=said.append)
    assert 48.8 == got.configs[0].votes.hfov_deg
    assert [
        "dataset.json gives no hfov_deg, and the camera's field of view could not be measured "
        "(too few matches between neighbouring frames of hall/A, lab/A): scoring default at "
        f'48.8 deg; give the camera\'s as "hfov_deg": N in {tmp_path / "dataset.json"}'
    ] == said


def test_a_frame_above_the_workers_limit_is_refused_by_name_before_extraction(tmp_path, lab60):
    """A 12-megapixel photo took minutes and gigabytes: refused from its header."""
    ds = tmp_path / "ds"
    for place in ("kitchen", "bedroom"):
        (ds / place).mkdir(parents=True)
        (ds / place / "A").symlink_to(lab60 / place / "A")
    big = ds / "hall" / "A"
    big.mkdir(parents=True)
    for h in range(0, 360, 10):
        cv2.imwrite(str(big / f"{h:03d}.jpg"), np.zeros((1200, 2000, 3), np.uint8))
    said = (
        f"{big / '000.jpg'}: 2000x1200 is 2,400,000 pixels, more than the {MAX_PIXELS:,} a "
        "worker takes (offload serve --max-pixels): downscale the photos"
    )
    with pytest.raises(DatasetError, match=re.escape(said)):
        check_request(ds, ["default"], ["lopo"], 0.0)


def test_frames_of_different_sizes_in_a_place_are_said_in_a_line(tmp_path, lab60):
    """One visit at 320x240 beside one at 160x120: not refused, said."""
    ds = tmp_path / "ds"
    (ds / "kitchen").mkdir(parents=True)
    (ds / "kitchen" / "A").symlink_to(lab60 / "kitchen" / "A")
    (ds / "bedroom").mkdir()
    (ds / "bedroom" / "A").symlink_to(lab60 / "bedroom" / "A")
    lab_sweep(ds / "kitchen" / "B", cv2.imread(str(PANOS / "kitchen_B.jpg")), (320, 240))
    (ds / "dataset.json").write_text('{"hfov_deg": 60}')
    said: list[str] = []
    check_request(ds, ["default"], ["loo"], 0.0, say=said.append)
    assert 1 == len(said)
    assert said[0].startswith(
        "frames of different sizes within a place: kitchen (A 160x120, B 320x240)"
    )


def _exif_turned(image: np.ndarray) -> bytes:
    """`image` stored as a phone stores a portrait: turned, with EXIF Orientation 6."""
    ok, buf = cv2.imencode(".jpg", cv2.rotate(image, cv2.ROTATE_90_COUNTERCLOCKWISE))
    assert ok
    ifd = struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, 6, 0) + b"\0\0\0\0"
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + ifd
    app1 = b"Exif\x00\x00" + tiff
    data = buf.tobytes()
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:]


@pytest.mark.parametrize("kind", ["jpeg", "png", "exif"])
def test_a_frames_header_gives_the_size_opencv_decodes_it_at(tmp_path, kind):
    """The size read from a few header bytes is the decoded one (EXIF turned upright)."""
    image = np.random.default_rng(1).integers(0, 255, (120, 160, 3), np.uint8)
    path = tmp_path / ("f.png" if kind == "png" else "f.jpg")
    if kind == "exif":
        path.write_bytes(_exif_turned(image))
    else:
        cv2.imwrite(str(path), image)
    decoded = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert (decoded.shape[1], decoded.shape[0]) == frame_size(path)


def test_a_frame_cut_short_is_refused_from_its_missing_end(tmp_path):
    """A truncated JPEG has no end marker: decoded then, and refused naming it."""
    path = tmp_path / "000.jpg"
    cv2.imwrite(str(path), np.random.default_rng(2).integers(0, 255, (120, 160, 3), np.uint8))
    path.write_bytes(path.read_bytes()[:-400])
    with pytest.raises(DatasetError, match=re.escape(f"{path}: not a decodable JPEG/PNG image")):
        frame_size(path)


def _names(root: Path, visits: dict[str, list[str]], frames=range(0, 360, 10)) -> Path:
    """A layout of placeholder frames (scan reads names only)."""
    for place, names in visits.items():
        for visit in names:
            (root / place / visit).mkdir(parents=True)
            for h in frames:
                (root / place / visit / f"{h:03d}.jpg").write_bytes(b"x")
    return root


def test_notes_beside_frames_and_visits_are_skipped(tmp_path):
    """notes.txt in a visit folder and README.md in a place folder, as at the top."""
    ds = _names(tmp_path / "ds", {"hall": ["A"], "lab": ["A"]})
    (ds / "hall" / "A" / "notes.txt").write_text("lights off")
    (ds / "hall" / "README.md").write_text("the hall")
    assert [("hall", "A", 36), ("lab", "A", 36)] == [
        (v.place, v.visit, len(v.frames)) for v in scan(ds)
    ]


def test_a_sweep_at_5_deg_says_to_keep_every_other_frame_or_the_step(tmp_path):
    """72 frames at 5 deg: the way forward, every other frame or score.step_deg=5."""
    ds = _names(tmp_path / "ds", {"hall": ["A"]}, range(0, 360, 5))
    with pytest.raises(DatasetError) as got:
        scan(ds)
    assert str(got.value).startswith(
        f"{ds / 'hall' / 'A' / '005.jpg'}: heading 5 is not one of 0, 10, ... 350: the visit "
        "holds a frame every 5 deg (72 frames), a sweep one every 10: keep every 2nd frame"
    )
    assert "--config default+score.step_deg=5" in str(got.value)
    assert 1 == len(scan(ds, 5))  # the step the message names is one the layout takes


def test_a_cameras_own_file_names_are_refused_with_the_names_to_use(tmp_path):
    """IMG_0000.JPG: the message says frames are named by their heading, 000.jpg ..."""
    ds = _names(tmp_path / "ds", {"hall": ["A"]})
    (ds / "hall" / "A" / "IMG_0000.JPG").write_bytes(b"x")
    with pytest.raises(DatasetError, match=re.escape("000.jpg, 010.jpg ... 350.jpg")):
        scan(ds)


@pytest.mark.parametrize(("name", "example"), [("Room 101", "Room-101"), ("küche", "kuche")])
def test_a_place_name_out_of_the_rule_is_refused_with_one_that_keeps_it(tmp_path, name, example):
    """The rule stays (a wire and folder contract); the message shows an allowed spelling."""
    ds = _names(tmp_path / "ds", {name: ["A"], "lab": ["A"]})
    with pytest.raises(DatasetError, match=re.escape(f"rename the folder, e.g. {example!r}")):
        scan(ds)
