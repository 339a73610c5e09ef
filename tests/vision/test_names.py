"""One rule for place and visit names (vision.names): the dataset scan and the export
hold to it, and it can be checked without importing the vision stack."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from offload.cli import main as offload
from robotd.errors import DatasetError
from vision.database import KeypointDB
from vision.dataset import scan
from vision.names import NAME_RULE, check_name, is_name

from .conftest import make_pano, sweep_frames

ROOT = Path(__file__).resolve().parents[2]
GOOD = ["kitchen", "A", "20261217T093000", "floor_01.partial_room_06", "pano-2", "x" * 128]
BAD = ["my kitchen", "küche", "kitchen\n", ".hidden", "-a", "a/b", "a\\b", "", "x" * 129]


@pytest.mark.parametrize("name", GOOD)
def test_names_robots_and_datasets_use_follow_the_rule(name):
    assert check_name(name) == name


@pytest.mark.parametrize("name", BAD)
def test_a_name_no_folder_can_hold_everywhere_is_refused_naming_the_rule(name):
    assert not is_name(name)
    with pytest.raises(ValueError, match=re.escape(f"bad place name {name!r}: {NAME_RULE}")):
        check_name(name, "place")


def test_the_rule_imports_nothing_heavy():
    """robotd checks a learn's name with it before turning: no OpenCV, no numpy."""
    code = (
        "import sys, vision.names\n"
        "print(sorted(m for m in ('cv2', 'numpy', 'vision.database') if m in sys.modules))"
    )
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert "[]" == run.stdout.strip(), run.stderr


def test_the_dataset_scan_refuses_a_place_against_the_rule(tmp_path):
    (tmp_path / "küche" / "A").mkdir(parents=True)
    with pytest.raises(DatasetError, match=re.escape(f"bad place name 'küche' ({NAME_RULE})")):
        scan(tmp_path)


def test_an_export_of_a_visit_named_against_the_rule_names_it_and_the_rule(tmp_path, capsys):
    """A database written before the rule held learns may hold such a name."""
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("my kitchen", "A", sweep_frames(make_pano(5), (160, 120)))
    out = tmp_path / "mine"
    assert 2 == offload(["db", "export", "--db", str(tmp_path / "k.sqlite"), "--out", str(out)])
    err = capsys.readouterr().err
    assert "my kitchen/A: name 'my kitchen' cannot be a folder name" in err
    assert NAME_RULE in err
    assert not out.exists()
