"""Sweeps too dark or clipped to localise from are said: by `offload db import` (a line a
visit, the import kept), by `offload db stats`, and in a learn's final, which robotctl
says instead of the good news that nothing was told from it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tests.offload.conftest import dealer, render, run_offload, thread_worker
from tests.offload.test_learn import _final, _learn_parts, _printed
from tests.vision.test_exposure import scaled

HEADINGS = [float(h) for h in range(0, 360, 10)]


@pytest.fixture(scope="module")
def sweeps() -> dict[str, list[tuple[float, bytes]]]:
    """kitchen/A well exposed; kitchen/B at a gain of 0.03 (the walk's black visit);
    lab/A at x6 (93 % clipped)."""
    good = render("kitchen_A", HEADINGS)
    return {
        "kitchen/A": good,
        "kitchen/B": [(h, scaled(d, 0.03)) for h, d in render("kitchen_B", HEADINGS)],
        "lab/A": [(h, scaled(d, 6.0)) for h, d in render("lab_A", HEADINGS)],
    }


@pytest.fixture(scope="module")
def imported(
    tmp_path_factory: pytest.TempPathFactory, sweeps: dict[str, list[tuple[float, bytes]]]
) -> tuple[Path, Any]:
    """The three sweeps as a dataset, imported by `offload db import`: (database, run)."""
    root = tmp_path_factory.mktemp("walk")
    ds = root / "ds"
    for name, frames in sweeps.items():
        d = ds / name
        d.mkdir(parents=True)
        for h, data in frames:
            (d / f"{h:03.0f}.jpg").write_bytes(data)
    db = root / "walk.sqlite"
    return db, run_offload("db", "import", ds, "--db", db)


def _warnings(text: str) -> list[str]:
    return [line for line in text.splitlines() if "warning: " in line]


def test_import_keeps_the_dark_and_clipped_visits(imported: tuple[Path, Any]) -> None:
    """Nothing refused: a lab may want them."""
    _, run = imported
    assert (0, True) == (run.returncode, run.stdout.startswith("imported 3 visits of 2 places"))


_IMPORT_STARTS = [
    "offload db import: warning: kitchen/B: 36 of 36 frames too dark (mean grey 5,",
    "offload db import: warning: lab/A: 36 of 36 frames too clipped (9",
]


def test_import_warnings_name_the_visits(imported: tuple[Path, Any]) -> None:
    """A line for kitchen/B (too dark) and one for lab/A (too clipped), each with the way
    forward; none for kitchen/A."""
    said = _warnings(imported[1].stderr)
    assert _IMPORT_STARTS == [s[: len(w)] for s, w in zip(said, _IMPORT_STARTS, strict=True)]
    tail = ": check the camera's exposure (its gain, the room's lights, a lens cap); a place"
    assert tail in said[0], said
    assert all(
        s.endswith("a place taught from it is recognised poorly or not at all") for s in said
    )


def test_stats_says_the_same_visits(imported: tuple[Path, Any]) -> None:
    """`offload db stats` warns of kitchen/B and lab/A, from the frames the database holds."""
    run = run_offload("db", "stats", "--db", imported[0])
    said = [s.split(":")[1].strip() for s in _warnings(run.stdout)]
    assert (0, ["kitchen/B", "lab/A"]) == (run.returncode, said), run.stdout


def test_stats_json_gives_every_visits_exposure(imported: tuple[Path, Any]) -> None:
    """`--json`: each visit's problem (None for kitchen/A), mean grey and keypoints a frame."""
    run = run_offload("db", "stats", "--db", imported[0], "--json")
    got = json.loads(run.stdout)["exposure"]
    assert {"kitchen/A": None, "kitchen/B": "dark", "lab/A": "clipped"} == {
        k: v["problem"] for k, v in got.items()
    }
    assert (True, True) == (got["kitchen/B"]["mean_grey"] < 25, got["kitchen/A"]["keypoints"] > 20)


def test_a_dark_learn_says_so_instead_of_nothing_told(
    db_copy: Path, sweeps: dict[str, list[tuple[float, bytes]]]
) -> None:
    """A learn of a black sweep against kitchen/A and office/A: the final's visit carries
    the exposure, and robotctl warns of it where it would say no place was told."""
    with thread_worker(db_copy) as ep, dealer(ep) as s:
        stored = _final(s, _learn_parts("black", sweeps["kitchen/B"], place="pantry")).visit
    said = " ".join(_printed("pantry", stored).split())
    assert ("dark", 36) == (stored["exposure"]["problem"], stored["exposure"]["bad"])
    assert "warning: pantry/A: 36 of 36 frames too dark (mean grey 5" in said, said
    assert "`offload db remove pantry/A --db DB`" in said
    assert "no place taught before was told with confidence" not in said


def test_a_well_exposed_learn_carries_its_exposure_and_no_warning(
    db_copy: Path, sweeps: dict[str, list[tuple[float, bytes]]]
) -> None:
    """12 well exposed frames: the exposure is in the final, fit; robotctl warns of nothing."""
    frames = sweeps["kitchen/A"][::3]
    with thread_worker(db_copy) as ep, dealer(ep) as s:
        stored = _final(s, _learn_parts("good", frames, place="pantry")).visit
    assert (None, 12, False) == (
        stored["exposure"]["problem"],
        stored["exposure"]["frames"],
        "warning" in _printed("pantry", stored),
    )
