"""`offload db import` and `offload bench` on a lab's own JPEGs, through the real CLI: a
frame above the worker's pixel limit refused before extraction (and `--max-pixels`), a
frame cut short found from its header, mixed sizes said, a line a visit where stderr is
no terminal, and the bench scored at the camera the sweeps measure."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from tests.offload.conftest import run_offload
from tests.vision.test_lab_frames import PANOS, lab_sweep


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """kitchen and bedroom taught twice (A, B) by a 60 deg camera at 160x120."""
    root = tmp_path_factory.mktemp("lab")
    for place in ("kitchen", "bedroom"):
        for visit in ("A", "B"):
            lab_sweep(root / place / visit, cv2.imread(str(PANOS / f"{place}_{visit}.jpg")))
    return root


def test_import_says_a_line_a_visit_where_stderr_is_no_terminal(tmp_path, lab):
    """A pipe gets `extracted PLACE/VISIT (i/n, s)` lines, not a bar's empty line."""
    run = run_offload("db", "import", lab, "--db", tmp_path / "k.sqlite")
    assert 0 == run.returncode, run.stderr
    lines = run.stderr.splitlines()
    assert 4 == len(lines)
    assert lines[0].startswith("offload db import: extracted bedroom/A (1/4, ")
    assert lines[3].startswith("offload db import: extracted kitchen/B (4/4, ")
    assert run.stdout.startswith("imported 4 visits of 2 places")


def test_import_refuses_a_frame_above_max_pixels_before_extracting(tmp_path, lab):
    """The limit named with the file and its size, and the option that raises it; no
    visit extracted, no file written."""
    db = tmp_path / "k.sqlite"
    run = run_offload("db", "import", lab, "--db", db, "--max-pixels", 160 * 120 - 1)
    assert 2 == run.returncode
    assert (
        f"offload: error: {lab / 'bedroom' / 'A' / '000.jpg'}: 160x120 is 19,200 pixels, more "
        "than the 19,199 a worker takes (offload serve --max-pixels): downscale the photos (a "
        "robot's camera gives 640x480), or raise the limit with --max-pixels N here and on "
        "the worker that serves them\n"
    ) == run.stderr
    assert not db.exists()


def test_import_takes_frames_at_a_raised_max_pixels(tmp_path, lab):
    """--max-pixels at the frames' size imports them."""
    run = run_offload("db", "import", lab, "--db", tmp_path / "k.sqlite", "--max-pixels", 19200)
    assert 0 == run.returncode, run.stderr
    assert run.stdout.startswith("imported 4 visits of 2 places")


def test_import_finds_a_frame_cut_short_before_extracting(tmp_path, lab):
    """A truncated JPEG is named before any visit is extracted."""
    ds = tmp_path / "ds"
    for place in ("kitchen", "bedroom"):
        (ds / place).mkdir(parents=True)
        (ds / place / "A").symlink_to(lab / place / "A")
    cut = ds / "kitchen" / "B"
    cut.mkdir()
    for h in range(0, 360, 10):
        (cut / f"{h:03d}.jpg").write_bytes((lab / "kitchen" / "B" / f"{h:03d}.jpg").read_bytes())
    (cut / "200.jpg").write_bytes((cut / "200.jpg").read_bytes()[:-500])
    run = run_offload("db", "import", ds, "--db", tmp_path / "k.sqlite")
    assert 2 == run.returncode
    assert f"offload: error: {cut / '200.jpg'}: not a decodable JPEG/PNG image\n" == run.stderr


def test_import_says_frames_of_different_sizes_in_a_place(tmp_path, lab):
    """One visit at 320x240 beside one at 160x120: imported, with a line naming them."""
    ds = tmp_path / "ds"
    (ds / "kitchen").mkdir(parents=True)
    (ds / "kitchen" / "A").symlink_to(lab / "kitchen" / "A")
    lab_sweep(ds / "kitchen" / "B", cv2.imread(str(PANOS / "kitchen_B.jpg")), (320, 240))
    run = run_offload("db", "import", ds, "--db", tmp_path / "k.sqlite")
    assert 0 == run.returncode, run.stderr
    assert run.stderr.startswith(
        "offload db import: frames of different sizes within a place: kitchen (A 160x120, "
        "B 320x240); "
    )


def test_bench_scores_a_lab_camera_at_the_field_of_view_its_sweeps_measure(tmp_path, lab):
    """No dataset.json: the run's settings hold the measured 60 deg, not default's 48.8."""
    out = tmp_path / "b.json"
    run = run_offload(
        "bench", lab, "--config", "default", "--db", "pruned", "--timed-frames", "0",
        "--json", out, timeout_s=300,
    )  # fmt: skip
    assert 0 == run.returncode, run.stderr
    hfov = json.loads(out.read_text())["configs"][0]["settings"]["votes"]["hfov_deg"]
    assert abs(hfov - 60.0) < 0.5


def test_bench_says_the_camera_it_measured_on_stderr(tmp_path, lab):
    """`offload bench: dataset.json gives no hfov_deg; the camera measured ...` on stderr."""
    run = run_offload(
        "bench", lab, "--config", "default", "--protocol", "lopo", "--db", "pruned",
        "--timed-frames", "0", timeout_s=300,
    )  # fmt: skip
    assert 0 == run.returncode, run.stderr
    assert "offload bench: dataset.json gives no hfov_deg; the camera measured" in run.stderr


def test_bench_refuses_a_frame_above_its_max_pixels_naming_the_option(tmp_path, lab):
    """`offload bench --max-pixels` is the import's: a frame above it is refused before
    anything is extracted, naming the file and the option that raises it."""
    run = run_offload(
        "bench", lab, "--config", "default", "--protocol", "lopo", "--db", "pruned",
        "--max-pixels", "1000", "--timed-frames", "0", timeout_s=300,
    )  # fmt: skip
    assert (2, True, True) == (
        run.returncode,
        "pixels, more than the 1,000" in run.stderr,
        "--max-pixels N" in run.stderr,
    ), run.stderr
