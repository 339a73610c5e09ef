"""`offload dataset render` as a real process: a new folder holds a whole dataset or
nothing; a folder with anything in it, or a file, is refused by name as `db export` does."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tests.offload.conftest import run_offload

SIZE = "32x24"  # the refusals are the point, not the frames


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two generated places, one panorama each (tiny)."""
    out = tmp_path_factory.mktemp("render") / "world"
    run = run_offload(
        "world", "generate", "--places", 2, "--visits", 1, "--pano-width", 64, "--out", out
    )
    assert 0 == run.returncode, run.stderr
    return out


def _render(world: Path, out: Path) -> object:
    return run_offload("dataset", "render", "--world", world, "--out", out, "--size", SIZE)


def test_a_folder_with_something_in_it_is_refused_and_left_as_it_was(tmp_path, world):
    """A dataset of another size there stays alone: no new dataset.json beside it."""
    out = tmp_path / "ds"
    (out / "g00000" / "A").mkdir(parents=True)
    (out / "g00000" / "A" / "000.jpg").write_bytes(b"an old frame")
    run = _render(world, out)
    assert 2 == run.returncode
    assert f"offload: error: {out}: already exists and is not empty" in run.stderr
    assert ["g00000"] == [p.name for p in out.iterdir()]
    assert ["ds"] == [p.name for p in tmp_path.iterdir()]  # no staging folder left


def test_a_file_is_refused_by_name(tmp_path, world):
    (tmp_path / "ds").write_text("notes\n")
    run = _render(world, tmp_path / "ds")
    assert 2 == run.returncode
    assert f"offload: error: {tmp_path / 'ds'}: already exists and is a file" in run.stderr
    assert "Traceback" not in run.stderr
    assert "notes\n" == (tmp_path / "ds").read_text()


def test_a_new_or_empty_folder_gets_the_whole_dataset_and_no_staging_is_left(tmp_path, world):
    (tmp_path / "empty").mkdir()
    for name in ("new", "empty"):
        assert 0 == _render(world, tmp_path / name).returncode
        meta = json.loads((tmp_path / name / "dataset.json").read_text())
        assert {"g00000": ["A"], "g00001": ["A"]} == meta["places"]
    assert ["empty", "new"] == sorted(p.name for p in tmp_path.iterdir())


def test_a_render_that_fails_midway_leaves_nothing(tmp_path, world):
    """The second place's panorama does not decode: the first place's frames, written by
    then, go too."""
    broken = tmp_path / "world"
    shutil.copytree(world, broken)
    (broken / "panos" / "g00001_A.jpg").write_bytes(b"not a panorama")
    run = _render(broken, tmp_path / "ds")
    assert 2 == run.returncode
    assert "g00001_A.jpg" in run.stderr
    assert ["world"] == [p.name for p in tmp_path.iterdir()]
