"""`offload bench` on what a lab lays out by hand: hidden and OS files, linked visits,
empty folders, one place, runs without queries; and its JSON against docs/bench.md."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from offload.cli import main as offload
from robotd.errors import DatasetError
from tests.vision.conftest import make_pano, sweep_frames, visit_of
from vision.bench import run_benchmark
from vision.bench_corpus import PROTOCOLS, folds
from vision.bench_judge import summarise
from vision.bench_table import HEADER, summary_rows
from vision.dataset import scan


def _layout(root: Path, visits: dict[str, list[str]]) -> Path:
    """A dataset of placeholder frames (scan reads names, not images)."""
    for place, names in visits.items():
        for visit in names:
            d = root / place / visit
            d.mkdir(parents=True)
            for h in range(0, 360, 10):
                (d / f"{h:03d}.jpg").write_bytes(f"{place}/{visit}/{h}".encode())
    return root


def _real(root: Path, visits: dict[int, str]) -> Path:
    """Real 160x120 frames (quick to extract): room<i> with each of its visits' letters,
    B turned 37 deg from A."""
    for i, names in visits.items():
        pano = make_pano(100 + i)
        for visit in names:
            img = pano if visit == "A" else visit_of(pano, 37.0, i)
            d = root / f"room{i}" / visit
            d.mkdir(parents=True)
            for h, data in sweep_frames(img, (160, 120)):
                (d / f"{int(h):03d}.jpg").write_bytes(data)
    return root


@pytest.fixture(scope="module")
def uneven(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """room0 taught twice, room1 once: two leave-one-visit-out queries."""
    return _real(tmp_path_factory.mktemp("uneven"), {0: "AB", 1: "A"})


@pytest.fixture(scope="module")
def once(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 places taught once each: leave-one-visit-out has no queries."""
    return _real(tmp_path_factory.mktemp("once"), {0: "A", 1: "A"})


# the fields docs/bench.md's Output schema gives a run's summary, a query and a frame
SUMMARY = {
    *("queries", "top1", "top1_rate", "confident_right", "confident_wrong", "unknown"),
    *("confident_rate", "frames_to_decision", "frames_to_decision_median"),
    *("full_sweep_confident_right", "full_sweep_confident_wrong"),
    *("heading_error_median_deg", "heading_error_at_decision_median_deg"),
    *("wrong_answer_taught_nearer", "nearest_place_top1", "area_top1"),
    *("area_confident_right", "area_confident_wrong", "area_frames_to_decision_median"),
    *("db_keypoints", "extract_ms_per_frame", "match_ms_per_frame", "worker_over_extract"),
    "timed_frames",
}
QUERY = {
    *("fold", "place", "visit", "correct", "final_ranking", "ratio", "final_status"),
    "confident",
    *("heading_error_deg", "heading_error_at_decision_deg", "nearest_own_m"),
    *("nearest_answer_m", "nearest_place", "area_correct", "area_confident", "frames"),
}
FRAME = {
    *("heading_deg", "scores", "best", "ratio", "status", "area_safe", "heading_est_deg"),
    *("heading_visit", "index"),
}


def _no_queries(once: Path) -> dict:
    """The thesis's loo run on places taught once each (run_benchmark refuses to run it):
    a run without queries, as `pool` or an old result may hold."""
    from vision.bench import run_protocol
    from vision.bench_corpus import load_corpus
    from vision.config import preset

    return run_protocol(load_corpus(once, preset("thesis")), preset("thesis"), "loo", (True,))[0]


def test_a_run_without_queries_has_every_documented_summary_field(once):
    """Places taught once each: loo has no queries, and its summary still holds every
    field docs/bench.md lists, those it cannot measure null (worker_over_extract was
    missing)."""
    s = _no_queries(once)["summary"]
    assert SUMMARY == set(s)
    assert (None, None, None, 0) == (
        s["worker_over_extract"],
        s["match_ms_per_frame"],
        s["wrong_answer_taught_nearer"],
        s["timed_frames"],
    )


def test_a_run_with_queries_has_every_documented_field(uneven):
    """A run's summary, a query and each of its frames carry exactly the fields
    docs/bench.md lists."""
    result = run_benchmark(uneven, ("thesis",), ("loo",), (True,))
    run = result["configs"][0]["runs"][0]
    assert (SUMMARY, QUERY, FRAME) == (
        set(run["summary"]),
        set(run["queries"][0]),
        set(run["queries"][0]["frames"][0]),
    )


def test_without_positions_no_mistake_is_counted_as_taught_nearer():
    """Without truth.json nothing says where a place was taught: the count of mistakes
    naming a place taught nearer is null (the table's "-"), not 0 as if none were."""
    wrong = {
        "place": "kitchen",
        "correct": False,
        "confident": None,
        "heading_error_deg": None,
        "nearest_own_m": None,
        "nearest_answer_m": None,
        "nearest_place": None,
        "area_correct": None,
    }
    s = summarise([wrong], 0)
    assert s["wrong_answer_taught_nearer"] is None
    result = {"configs": [{"config": "default", "runs": [{"protocol": "loo", "pruned": True}]}]}
    result["configs"][0]["runs"][0]["summary"] = {**s, "db_keypoints": 0}
    assert "-" == summary_rows(result)[0][5]


def _ended(correct: bool, first_sure: bool | None, final: str) -> dict:
    """A query's result: its last answer right or not, its first sure one (None: none;
    True or False: whether it was right), its status after every frame."""
    return {
        "correct": correct,
        "confident": None if first_sure is None else {"frame": 3, "correct": first_sure},
        "final_status": final,
        "heading_error_deg": None,
        "nearest_own_m": None,
        "nearest_answer_m": None,
    }


def test_a_sweep_sure_part_way_may_end_unknown_and_is_counted_so():
    """The first sure answer and the answer after every frame (robotctl sweep --full) are
    counted apart: sure part way and unknown at the end counts only as the first; sure of
    the right place at the end counts right, of another wrong, in the table as "2 / 1"."""
    results = [
        _ended(True, True, "confident"),
        _ended(True, True, "unknown"),
        _ended(True, None, "confident"),  # sure only once every frame was in
        _ended(False, False, "confident"),
        _ended(False, False, "unknown"),
    ]
    s = summarise(results, 0)
    assert (2, 2, 2, 1) == (
        s["confident_right"],
        s["confident_wrong"],
        s["full_sweep_confident_right"],
        s["full_sweep_confident_wrong"],
    )
    result = {"configs": [{"config": "default", "runs": [{"protocol": "loo", "pruned": True}]}]}
    result["configs"][0]["runs"][0]["summary"] = {**s, "db_keypoints": 0}
    assert "2 / 1" == summary_rows(result)[0][HEADER.index("all frames sure right / wrong")]


def test_a_report_of_runs_without_queries_draws_nothing(tmp_path, once):
    """A run without queries (loo on places taught once) gets no plots, and no folder of
    empty axes is made for it (it raised: an empty score matrix has no maximum); it is
    named as unplotted."""
    from vision.bench_plots import unplotted, write_report

    result = {"places": ["room0", "room1"]}
    result["configs"] = [{"config": "thesis", "runs": [_no_queries(once)]}]
    rep = tmp_path / "rep"
    assert ([], False) == (write_report(result, rep), rep.exists())
    assert ["thesis-loo-pruned"] == unplotted(result)


def test_a_report_beside_a_skipped_protocol_plots_the_one_run(tmp_path, once, capsys):
    """`--protocol loo,lopo --report` on places taught once: loo is skipped, lopo's four
    plots are written, and nothing is said to be unplotted."""
    rep = tmp_path / "rep"
    argv = ["bench", str(once), "--config", "thesis", "--db", "pruned", "--report", str(rep)]
    assert 0 == offload([*argv, "--protocol", "loo,lopo"])
    names = sorted(p.name.removeprefix("thesis-lopo-pruned-") for p in rep.iterdir())
    assert ["frames.png", "progress.png", "ratio.png", "scores.png"] == names
    out, err = capsys.readouterr()
    assert ("no plots" not in out, "loo skipped" in err) == (True, True)


def test_hidden_and_os_files_are_skipped_everywhere(tmp_path):
    """What a Mac or Windows leaves in a copied dataset (.DS_Store, ._000.jpg, Thumbs.db,
    desktop.ini), at the top, in a place and in a visit folder, is not a frame or a place."""
    ds = _layout(tmp_path / "ds", {"hall": ["A", "B"], "lab": ["A"]})
    for folder in (ds, ds / "hall", ds / "hall" / "A"):
        for junk in (".DS_Store", "Thumbs.db", "desktop.ini", "._000.jpg"):
            (folder / junk).write_bytes(b"\0")
    got = [(v.place, v.visit, len(v.frames)) for v in scan(ds)]
    assert [("hall", "A", 36), ("hall", "B", 36), ("lab", "A", 36)] == got


def test_a_visit_linked_to_another_is_refused(tmp_path):
    """A visit folder symlinked to another (or frames linked one by one) is the same
    sweep twice: benched, it is a query against its own frames (on the synthetic rooms a
    ratio of 0.0015 where a second real visit gives 0.0095). Refused, naming both files."""
    ds = _layout(tmp_path / "ds", {"hall": ["A"], "lab": ["A", "B"]})
    (ds / "hall" / "B").symlink_to(ds / "hall" / "A")
    said = f"{ds / 'hall' / 'B' / '000.jpg'}: the same file as {ds / 'hall' / 'A' / '000.jpg'}"
    with pytest.raises(DatasetError, match=re.escape(said)):
        scan(ds)
    (ds / "hall" / "B").unlink()
    (ds / "hall" / "B").mkdir()
    for f in sorted((ds / "lab" / "A").iterdir()):
        (ds / "hall" / "B" / f.name).hardlink_to(f)
    with pytest.raises(DatasetError, match="a symlink or hard link"):
        scan(ds)


def test_a_visit_folder_kept_elsewhere_and_linked_in_is_read(tmp_path):
    """A symlink to a visit stored outside the dataset is a visit like any other."""
    ds = _layout(tmp_path / "ds", {"hall": ["A"], "lab": ["A"]})
    _layout(tmp_path / "store", {"hall": ["B"]})
    (ds / "hall" / "B").symlink_to(tmp_path / "store" / "hall" / "B")
    assert [("hall", "A"), ("hall", "B"), ("lab", "A")] == [(v.place, v.visit) for v in scan(ds)]


def test_an_empty_visit_folder_is_refused_as_empty(tmp_path):
    """An empty visit folder (a copy that failed) says so, not 36 missing headings."""
    ds = _layout(tmp_path / "ds", {"hall": ["A"], "lab": ["A"]})
    (ds / "lab" / "B").mkdir()
    with pytest.raises(DatasetError, match=re.escape(f"{ds / 'lab' / 'B'}: empty visit folder")):
        scan(ds)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a_dataset_of_one_place_is_refused_by_every_protocol(tmp_path, protocol):
    """One place taught twice: every answer names it, so loo, k-fold and robustness would
    count each query right whatever the robot saw (2/2 top-1 and confident); every
    protocol refuses it, naming the place."""
    ds = _layout(tmp_path / "ds", {"hall": ["A", "B"]})
    with pytest.raises(DatasetError, match=f"{protocol} needs two or more places: .*'hall'"):
        folds(scan(ds), protocol)


def test_a_request_of_nothing_to_ask_is_refused_before_a_frame_is_read(tmp_path):
    """Places taught once each, `loo` alone: refused naming why and what to do, before a
    frame is read (the placeholder frames would be refused as undecodable)."""
    ds = _layout(tmp_path / "ds", {"hall": ["A"], "lab": ["A"]})
    with pytest.raises(DatasetError, match=r"^loo has no query to ask: every place is taught"):
        run_benchmark(ds, ("default",), ("loo",), (True,))


def test_a_protocol_with_nothing_to_ask_is_skipped_with_why(tmp_path):
    """Beside a protocol that asks something, one that asks nothing is skipped, with why;
    the others keep their order."""
    from vision.bench_corpus import askable

    visits = scan(_layout(tmp_path / "ds", {"hall": ["A"], "lab": ["A"]}))
    asked, skipped = askable(visits, ["lopo", "loo"])
    assert (["lopo"], ["loo"]) == (asked, list(skipped))
    assert skipped["loo"].endswith("teach a place again from another spot")


def test_kfold_on_visits_named_apart_is_refused(tmp_path):
    """A robot's visits, named by when they were taught: each k-fold "fold" was one visit
    of one place, and the last-named (office/...T3) was taken for the later visit E and
    left out of every fold, query and database alike. Refused, naming it, and loo."""
    ds = _layout(
        tmp_path / "ds",
        {
            "kitchen": ["20261217T1", "20261218T1", "20261219T1"],
            "office": ["20261217T2", "20261218T2", "20261219T3"],
        },
    )
    said = (
        "kfold fold 20261217T1: only kitchen has a visit 20261217T1 (and 4 more names); "
        "20261219T3 would be left out of every fold as the later visit"
    )
    with pytest.raises(DatasetError, match=re.escape(said) + ".*use loo"):
        folds(scan(ds), "kfold")


def test_kfold_runs_on_visits_named_alike(tmp_path):
    """The thesis's layout, A-D at every place and E the later: a fold per name, each
    querying every place's visit of it against the other A-D visits."""
    ds = _layout(tmp_path / "ds", {"hall": list("ABCDE"), "lab": list("ABCDE")})
    got = [(f.name, len(f.queries), len(f.db)) for f in folds(scan(ds), "kfold")]
    assert [("A", 2, 6), ("B", 2, 6), ("C", 2, 6), ("D", 2, 6)] == got


def test_a_report_stopped_while_drawing_leaves_nothing(tmp_path):
    """A report that fails (or is stopped) after its first run's plots: no plots folder,
    nor the hidden one they were drawn in (the first run's four plots stayed)."""
    from vision.bench_plots import write_report

    frame = {"scores": {"hall": 2.0, "lab": 1.0}, "best": "hall"}
    query = {"place": "hall", "visit": "B", "ratio": 0.5, "correct": True, "frames": [frame]}
    runs = [
        {"protocol": "loo", "pruned": True, "queries": [query]},
        {"protocol": "lopo", "pruned": True, "queries": [{"place": "hall"}]},  # no frames
    ]
    for run in runs:
        run["summary"] = {"frames_to_decision": [1]}
    result = {"places": ["hall", "lab"], "configs": [{"config": "default", "runs": runs}]}
    with pytest.raises(KeyError, match="frames"):
        write_report(result, tmp_path / "rep")
    assert [] == list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("truth", "said"),
    [
        ("[]", "expected a JSON object, found []"),
        ('{"headings_deg": [0, 10, 20]}', "headings_deg must be 36 numbers, one for each"),
        ('{"headings_deg": "0-350"}', "headings_deg must be 36 numbers"),
        ('{"start_heading_deg": "north"}', 'start_heading_deg "north" is not a number'),
        ('{"world_x_m": 1.5}', "world_x_m and world_y_m go together"),
        ('{"world_x_m": 1.5, "world_y_m": null}', "world_y_m null is not a number"),
        ('{"level": 1}', "level 1 is not a name"),
    ],
)
def test_a_hand_written_truth_json_is_checked_by_name(tmp_path, truth, said):
    """A lab's own truth.json: what the benchmark reads of it must be of its kind, or it
    is refused naming the file and the field before anything is extracted (three
    headings for 36 frames was an IndexError once the whole run had extracted)."""
    ds = _layout(tmp_path / "ds", {"hall": ["A", "B"], "lab": ["A"]})
    (ds / "hall" / "B" / "truth.json").write_text(truth)
    with pytest.raises(
        DatasetError, match=re.escape(f"{ds / 'hall' / 'B' / 'truth.json'}: {said}")
    ):
        scan(ds)


def test_a_truth_json_with_a_heading_for_each_frame_is_read(tmp_path):
    """A whole truth.json (as the renderer writes it) is kept as it is."""
    ds = _layout(tmp_path / "ds", {"hall": ["A"], "lab": ["A"]})
    truth = {"start_heading_deg": 3.5, "headings_deg": [3.5 + 10 * k for k in range(36)]}
    truth |= {"world_x_m": 1, "world_y_m": -2.25, "level": "floor_01", "notes": ["kept"]}
    (ds / "hall" / "A" / "truth.json").write_text(json.dumps(truth))
    assert truth == scan(ds)[0].truth
