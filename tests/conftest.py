"""Fixtures for more than one test folder."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.vision.conftest import three_visits


@pytest.fixture(scope="session")
def three_visits_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A keypoint database of room0/A, room0/B and room1/A (small frames), built once: for
    tests of the file and its commands rather than of the vision. Only read it."""
    return three_visits(tmp_path_factory.mktemp("three-visits") / "k.sqlite")


@pytest.fixture
def three_visits_copy(tmp_path: Path, three_visits_file: Path) -> Path:
    """A copy of `three_visits_file` in the test's own folder, for it to change or damage."""
    shutil.copyfile(three_visits_file, tmp_path / "k.sqlite")
    return tmp_path / "k.sqlite"
