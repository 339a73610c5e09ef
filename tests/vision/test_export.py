"""`offload db export`: a database's stored sweeps as a dataset folder, for `offload bench`
on a lab's own places."""

from __future__ import annotations

import json

import pytest

from offload.cli import main as offload
from robotd.errors import DatasetError
from tests.vision.conftest import sweep_frames
from vision.database import KeypointDB
from vision.dataset import nominal_headings, scan, write_dataset


def test_an_imported_dataset_comes_back_byte_for_byte_and_benches_alike(tmp_path, dataset, capsys):
    """Imported, grouped into an area and exported: every frame file is the one imported,
    dataset.json carries the area and the field of view a worker would read at, and the
    benchmark on the export gives the same answers as on the original."""
    db, out = tmp_path / "k.sqlite", tmp_path / "export"
    assert 0 == offload(["db", "import", str(dataset), "--db", str(db)])
    assert 0 == offload(["db", "area", "room0", "room1", "--area", "open", "--db", str(db)])
    capsys.readouterr()
    assert 0 == offload(["db", "export", "--db", str(db), "--out", str(out)])
    assert f"{out}: 6 visits of 3 places" in capsys.readouterr().out
    original = {(v.place, v.visit): v for v in scan(dataset)}
    exported = {(v.place, v.visit): v for v in scan(out)}
    assert original.keys() == exported.keys()
    for key, v in exported.items():
        assert [(h, p.read_bytes()) for h, p in original[key].frames] == [
            (h, p.read_bytes()) for h, p in v.frames
        ]
    meta = json.loads((out / "dataset.json").read_text())
    assert ({"room0": "open", "room1": "open"}, 48.8) == (meta["areas"], meta["hfov_deg"])
    answers = []
    bench = ["--config", "default", "--db", "pruned", "--json", str(tmp_path / "r.json")]
    bench += ["--timed-frames", "0"]  # answers compared, not times: none re-extracted
    for root in (dataset, out):
        assert 0 == offload(["bench", str(root), *bench])
        run = json.loads((tmp_path / "r.json").read_text())["configs"][0]["runs"][0]
        answers.append([(q["place"], q["visit"], q["final_ranking"][0]) for q in run["queries"]])
    assert answers[0] == answers[1]


def test_a_robots_headings_are_named_by_their_nominal_ones(tmp_path, panos):
    """A robot's frames come at odometry headings a little off the nominal ones: they are
    written under the nominal names."""
    frames = [
        (h + (0.4 if i % 2 else -0.3), data)
        for i, (h, data) in enumerate(sweep_frames(panos["room0"]))
    ]
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("lab", "20261217T093000", frames)
    out = tmp_path / "export"
    assert 0 == offload(["db", "export", "--db", str(tmp_path / "k.sqlite"), "--out", str(out)])
    (v,) = scan(out)
    assert [h for h, _ in v.frames] == list(range(0, 360, 10))
    assert [p.read_bytes() for _, p in v.frames] == [d for _, d in sorted(frames)]


def test_a_sweep_that_is_not_the_whole_turn_is_refused_and_nothing_is_written(
    tmp_path, panos, capsys
):
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("lab", "A", sweep_frames(panos["room0"]))
        db.add_visit("hall", "short", sweep_frames(panos["room1"])[:12])
    out = tmp_path / "export"
    args = ["db", "export", "--db", str(tmp_path / "k.sqlite"), "--out", str(out)]
    assert 2 == offload(args)
    err = capsys.readouterr().err
    assert "hall/short: its 12 frames are not one at each of 0, 10, ... 350 deg" in err
    assert "`offload db remove PLACE/VISIT --db DB` takes a visit out" in err  # lab/A's way
    assert "or `offload db export --skip-part-turns` leaves the part turns out" in err
    assert [] == list(tmp_path.glob("*export*"))  # nor a partial folder
    out.mkdir()
    assert 2 == offload(args)
    assert f"{out}: already exists" in capsys.readouterr().err


def test_part_turns_skipped_are_named_and_the_whole_turns_exported(tmp_path, panos, capsys):
    """`--skip-part-turns`: the part turns named on stderr and left out, the others written;
    a database holding only part turns is refused, nothing written."""
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("lab", "A", sweep_frames(panos["room0"]))
        db.add_visit("hall", "short", sweep_frames(panos["room1"])[:12])
        db.add_visit("hall", "half", sweep_frames(panos["room1"])[:18])
    out = tmp_path / "export"
    args = ["db", "export", "--db", str(tmp_path / "k.sqlite"), "--out", str(out)]
    assert 0 == offload([*args, "--skip-part-turns"])
    said = capsys.readouterr()
    assert "offload db export: left out 2 part turns: hall/half, hall/short\n" == said.err
    assert f"{out}: 1 visit of 1 place" in said.out
    assert [("lab", "A")] == [(v.place, v.visit) for v in scan(out)]
    assert 1 == json.loads((out / "dataset.json").read_text())["visits"]
    with KeypointDB(tmp_path / "short.sqlite") as db:
        db.add_visit("hall", "short", sweep_frames(panos["room1"])[:12])
    only = ["db", "export", "--db", str(tmp_path / "short.sqlite"), "--out", str(tmp_path / "o")]
    assert 2 == offload([*only, "--skip-part-turns"])
    assert "short.sqlite holds no whole turn to export, only part turns" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_nominal_headings():
    odo = [h + (4.0 if h % 20 else -4.0) for h in range(0, 360, 10)]
    assert list(range(0, 360, 10)) == nominal_headings(odo, 10)
    assert nominal_headings(odo[:12], 10) is None  # not the whole turn
    assert nominal_headings([*odo[:-1], 5.5], 10) is None  # two at 10, none at 350


def test_nothing_to_export_or_no_folder_to_export_into_is_refused_and_nothing_written(tmp_path):
    with pytest.raises(DatasetError, match=r"mine: no visits to export"):
        write_dataset(tmp_path / "mine", [], lambda p, v: [], {})
    with pytest.raises(DatasetError, match=r"mine: no folder .*nodir to export into"):
        write_dataset(tmp_path / "nodir" / "mine", [], lambda p, v: [], {})
    assert [] == list(tmp_path.iterdir())
