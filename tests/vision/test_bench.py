"""The benchmark on a small real dataset: protocols, results, JSON and plots."""

import json

import pytest

from offload.cli import main as offload
from robotd.errors import DatasetError
from vision.bench import run_benchmark
from vision.bench_corpus import folds
from vision.dataset import scan


def test_loo_folds_hold_out_one_visit(dataset):
    """Leave-one-visit-out: one fold per visit of a multi-visit place, without it in the DB."""
    fs = folds(scan(dataset), "loo")
    assert (6, all(f.queries[0] not in f.db for f in fs)) == (len(fs), True)


def test_kfold_folds_by_visit_name(dataset):
    """k-fold: one fold per visit name; its visits are the queries."""
    fs = folds(scan(dataset), "kfold")
    assert [("A", 3), ("B", 3)] == [(f.name, len(f.queries)) for f in fs]


def test_kfold_is_refused_where_a_place_would_be_left_untaught(dataset, tmp_path):
    """Visits not named alike across places (ZInD's panorama names, a place taught once):
    a k-fold or robustness query whose place keeps no visit in the database would be an
    untaught one counted wrong, so the protocol is refused naming the place and loo."""
    import shutil

    uneven = tmp_path / "uneven"
    shutil.copytree(dataset, uneven)
    shutil.rmtree(uneven / "room1" / "A")
    (uneven / "room1" / "B").rename(uneven / "room1" / "C")  # room1 taught once, as C
    with pytest.raises(DatasetError, match=r"kfold fold C: room1 \(C\) would have no visit"):
        folds(scan(uneven), "kfold")
    with pytest.raises(DatasetError, match=r"robustness fold C: room1 \(C\)"):
        folds(scan(uneven), "robustness")
    with pytest.raises(DatasetError, match="use loo"):
        run_benchmark(uneven, ("default",), ("kfold",), (True,))


def test_lopo_folds_leave_every_visit_of_a_place_out(dataset):
    """Leave-one-place-out: one fold per place, all its visits the queries, none stored."""
    fs = folds(scan(dataset), "lopo")
    assert [(p, 2) for p in ("room0", "room1", "room2")] == [(f.name, len(f.queries)) for f in fs]
    assert all(k[0] != f.name for f in fs for k in f.db)


def test_a_robot_in_an_untaught_room_is_not_told_it_is_elsewhere(dataset):
    """lopo on rooms that share nothing: `default` names no place with confidence (all six
    queries end unknown); the table has no top-1 for it (no answer but unknown is right)."""
    from vision.bench_table import summary_rows

    # nothing timed: the answers are the same, and each timed frame is extracted again
    result = run_benchmark(dataset, ("default",), ("lopo",), (True,), timed_frames=0)
    s = result["configs"][0]["runs"][0]["summary"]
    assert (6, 0, 6) == (s["queries"], s["confident_wrong"], s["unknown"])
    row = summary_rows(result)[0][:9]
    assert ["default", "lopo", "pruned", "-", "-", "-", "0", "0", "6"] == row


def test_unknown_protocol_is_refused(dataset):
    """A misspelt protocol names the valid ones."""
    with pytest.raises(ValueError, match="loo, lopo, kfold or robustness"):
        folds(scan(dataset), "lou")


@pytest.fixture(scope="module")
def result(dataset):
    # 4 frames of each run timed, not 72 (each is extracted again, 288 extractions more
    # than the dataset's 216): enough for the times test_several_homes_pool_into_one_summary
    # pools
    return run_benchmark(dataset, ("thesis", "default"), ("loo",), (False, True), timed_frames=4)


def test_default_finds_every_place(result):
    """On the synthetic rooms `default` ranks the right place first for every query."""
    runs = {(c["config"], r["pruned"]): r["summary"] for c in result["configs"] for r in c["runs"]}
    assert (6, 6) == (runs[("default", False)]["top1"], runs[("default", False)]["queries"])


def test_pruned_database_is_smaller(result):
    """The pruned run matches fewer database keypoints than the unpruned one."""
    runs = {(c["config"], r["pruned"]): r["summary"] for c in result["configs"] for r in c["runs"]}
    assert runs[("thesis", True)]["db_keypoints"] < runs[("thesis", False)]["db_keypoints"]


def test_every_query_has_per_frame_scores(result):
    """Each query carries 36 frames of cumulative scores for every place."""
    q = result["configs"][0]["runs"][0]["queries"][0]
    assert (36, set(result["places"])) == (len(q["frames"]), set(q["frames"][-1]["scores"]))


def test_several_homes_pool_into_one_summary(result, tmp_path):
    """A folder of homes (bench.run) is also summarised as one: every run's queries
    together, so two homes' counts add and the rates stay those of the queries; the
    pooled result is written and plotted like any other."""
    from vision.bench import pool
    from vision.bench_plots import write_report

    pooled = pool([result, result], "two homes")
    runs = {(c["config"], r["pruned"]): r for c in pooled["configs"] for r in c["runs"]}
    one = {(c["config"], r["pruned"]): r for c in result["configs"] for r in c["runs"]}
    assert one.keys() == runs.keys()
    for key, run in runs.items():
        s, s1 = run["summary"], one[key]["summary"]
        assert (2 * s1["queries"], 2 * s1["top1"]) == (s["queries"], s["top1"])
        assert (2 * s1["confident_right"], 2 * s1["unknown"]) == (
            s["confident_right"],
            s["unknown"],
        )
        assert (s1["top1_rate"], s1["frames_to_decision_median"]) == (
            s["top1_rate"],
            s["frames_to_decision_median"],
        )
        assert s1["match_ms_per_frame"] == pytest.approx(s["match_ms_per_frame"])
    assert 2 * result["visits"] == pooled["visits"]
    assert write_report(pooled, tmp_path / "rep")


@pytest.fixture
def once(tmp_path, dataset):
    """The dataset with each place taught once (its B visits gone)."""
    import shutil

    once = tmp_path / "once"
    shutil.copytree(dataset, once)
    for room in once.iterdir():
        if (room / "B").is_dir():
            shutil.rmtree(room / "B")
    return once


def test_a_loo_with_nothing_to_ask_is_refused_before_extraction(once, capsys):
    """Places taught once each: leave-one-visit-out has nothing to ask, so it is refused
    (exit 2) before a frame is extracted, saying why and what to do, where it extracted
    every frame to print a table of 0/0."""
    assert 2 == offload(["bench", str(once), "--config", "default", "--db", "pruned"])
    out, err = capsys.readouterr()
    assert "" == out.strip()  # no table
    assert "extracted" not in err
    said = (
        "offload: error: loo has no query to ask: every place is taught once, and "
        "leave-one-visit-out asks each visit of a place against the place's other visits: "
        "teach a place again from another spot (--protocol lopo asks each place as if "
        "never taught)\n"
    )
    assert said == err


def test_a_protocol_with_nothing_to_ask_is_skipped_beside_one_that_asks(once, capsys):
    """`--protocol loo,lopo` where every place is taught once: lopo runs, loo is said to
    be skipped (before extraction, with why) and has no row of 0/0."""
    argv = ["bench", str(once), "--config", "default", "--db", "pruned", "--protocol", "loo,lopo"]
    assert 0 == offload([*argv, "--timed-frames", "0"])  # timing is not what is asked here
    out, err = capsys.readouterr()
    lines = [line.removeprefix("offload bench: ") for line in err.splitlines()]
    # after what the check says of the camera (this dataset.json gives no hfov_deg)
    lines = [line for line in lines if not line.startswith("dataset.json gives no hfov_deg")]
    assert lines[0].startswith("loo skipped, no query to ask: every place is taught once")
    assert lines[1].startswith("extracted ")
    rows = [line.split("│")[1:3] for line in out.splitlines() if line.startswith("│")]
    assert [["default", "lopo"]] == [[cell.strip() for cell in row] for row in rows]


def test_cli_writes_json_and_plots(tmp_path, dataset, capsys):
    """`offload bench --json --report` writes the results file (into a folder it makes)
    and PNG plots, each whole: no partial file is left beside them. It times as many
    frames of a run as `--timed-frames` says; fewer than none is refused, naming it."""
    out, rep = tmp_path / "new" / "r.json", tmp_path / "rep"
    argv = ["bench", str(dataset), "--config", "default", "--db", "pruned", "--json", str(out)]
    assert 2 == offload([*argv, "--timed-frames", "-1"])
    assert "--timed-frames -1: expected 0 or more frames" in capsys.readouterr().err
    assert not out.exists()
    assert 0 == offload([*argv, "--timed-frames", "5", "--report", str(rep)])
    result = json.loads(out.read_text())
    assert "placerec-bench/1" == result["schema"]
    summary = result["configs"][0]["runs"][0]["summary"]
    assert 5 == summary["timed_frames"]
    assert summary["worker_over_extract"] > 1.0
    assert 4 == len(list(rep.glob("*.png")))
    assert [] == [p for p in tmp_path.rglob("*") if "partial" in p.name]


def test_a_coarse_first_sweep_is_benched_in_its_order(tmp_path, dataset, capsys):
    """`offload bench --coarse 30` feeds each query's frames as `robotctl sweep --coarse
    30` takes them (0, 30, ... then 10, 40, ...), names the configuration with it, and
    still finds every place; a step that is no multiple of the dataset's is refused."""
    out = tmp_path / "r.json"
    argv = ["bench", str(dataset), "--config", "default", "--db", "pruned", "--json", str(out)]
    assert 0 == offload([*argv, "--coarse", "30", "--timed-frames", "0"])  # order, not time
    cfg = json.loads(out.read_text())["configs"][0]
    assert ("default@coarse30", 30.0) == (cfg["config"], cfg["coarse_deg"])
    run = cfg["runs"][0]
    frames = run["queries"][0]["frames"]
    assert [0, 3, 6] == [f["index"] for f in frames[:3]]
    assert [0.0, 30.0, 60.0] == [f["heading_deg"] for f in frames[:3]]
    assert [1, 4] == [f["index"] for f in frames[12:14]]
    assert (6, 6) == (run["summary"]["top1"], run["summary"]["queries"])
    assert 2 == offload([*argv, "--coarse", "25"])
    assert "coarse_deg 25 is not a multiple of the sweep's step 10 deg" in capsys.readouterr().err


def test_the_heading_is_judged_by_where_the_robot_truly_points(tmp_path, panos):
    """Visits rendered at true headings that drift from the nominal ones in their file
    names (0.3 deg too far a step, as the simulated robot turns), with truth.json: the
    heading `default` reports at the end is within 1 deg of where the query truly points
    in the matched sweep's frame, and within a few at its first confident decision."""
    import cv2
    import numpy as np

    from hal.world.equirect import render_view

    for place in ("room0", "room1"):
        for visit, start in (("A", 0.0), ("B", 23.0)):
            d = tmp_path / "ds" / place / visit
            d.mkdir(parents=True)
            true = [start + k * 10.3 for k in range(36)]
            for k, h in enumerate(true):
                _, buf = cv2.imencode(".jpg", render_view(panos[place], h, 320, 240))
                (d / f"{k * 10:03d}.jpg").write_bytes(buf.tobytes())
            truth = {"start_heading_deg": start, "headings_deg": [h % 360 for h in true]}
            (d / "truth.json").write_text(json.dumps(truth))
    res = run_benchmark(tmp_path / "ds", ("default",), ("loo",), (True,), timed_frames=0)
    queries = res["configs"][0]["runs"][0]["queries"]
    assert len(queries) == 4 and all(q["correct"] for q in queries)
    final = [q["heading_error_deg"] for q in queries]
    decided = [q["heading_error_at_decision_deg"] for q in queries]
    assert max(final) < 1.0, final
    # decided after 2-3 frames: over that narrow a view the votes' turn is the estimate
    # (vision.votes `refine_min_view_deg`), good to a few degrees
    assert max(decided) < 5.0, decided
    assert np.isfinite(
        res["configs"][0]["runs"][0]["summary"]["heading_error_at_decision_median_deg"]
    )


def test_the_votes_take_the_field_of_view_the_dataset_was_rendered_with(tmp_path):
    """A dataset rendered at 60 deg is scored with bearings of a 60 deg camera; without a
    dataset.json, or with the same field of view, the configuration is left as it is."""
    from robotd.errors import DatasetError
    from vision.bench_request import for_camera
    from vision.config import preset

    cfg = preset("default")
    assert for_camera(cfg, tmp_path) is cfg
    (tmp_path / "dataset.json").write_text('{"hfov_deg": 60.0}')
    assert (60.0, "default") == (for_camera(cfg, tmp_path).votes.hfov_deg, cfg.name)
    (tmp_path / "dataset.json").write_text('{"hfov_deg": 48.8}')
    assert for_camera(cfg, tmp_path) is cfg
    # a configuration that sets its own keeps it (to measure what a wrong one costs)
    (tmp_path / "dataset.json").write_text('{"hfov_deg": 60.0}')
    own = preset("default+votes.hfov_deg=50")
    assert 50.0 == for_camera(own, tmp_path).votes.hfov_deg
    (tmp_path / "dataset.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"dataset\.json: unreadable"):
        for_camera(cfg, tmp_path)


def test_a_folds_graph_is_kept_for_the_runs_after_and_gives_the_same_answers(dataset, tmp_path):
    """`default` builds each fold's graph and keeps it (one file per fold and database);
    `cautious` on the same pruned database reads them, and a fold's kept graph returns what
    a graph built for it returns. The answers are those of runs that build their own."""
    import numpy as np

    from vision.bench import fold_graph
    from vision.bench_corpus import load_corpus
    from vision.config import preset
    from vision.hnsw import row_index
    from vision.session import build_model

    graphs = tmp_path / "graphs"
    graphs.mkdir()
    # nothing timed in either run (each timed frame is extracted again): the answers
    # compared do not depend on it
    kept = run_benchmark(
        dataset, ("default", "cautious"), ("loo",), (True,), graphs=graphs, timed_frames=0
    )
    fs = folds(scan(dataset), "loo")
    assert len(fs) == len(list(graphs.iterdir()))
    alone = run_benchmark(dataset, ("default", "cautious"), ("loo",), (True,), timed_frames=0)

    def frames(result):
        return [f for c in result["configs"] for q in c["runs"][0]["queries"] for f in q["frames"]]

    fk, fa = frames(kept), frames(alone)
    assert [(f["best"], f["status"], f["ratio"], f["scores"]) for f in fk] == [
        (f["best"], f["status"], f["ratio"], f["scores"]) for f in fa
    ]
    # the heading to 1e-6 deg, as two runs of the same code agree
    heading = [[f["heading_est_deg"] for f in fs] for fs in (fk, fa)]
    assert np.allclose(heading[0], heading[1], rtol=0, atol=1e-6)
    cfg = preset("cautious")
    cfg = cfg.model_copy(update={"score": cfg.score.model_copy(update={"use_pruned": True})})
    corpus = load_corpus(dataset, cfg)
    records = [r for k in fs[0].db for r in corpus.records[k]]
    read, built = build_model(records, cfg), build_model(records, cfg)
    assert "loaded" == fold_graph(graphs, fs[0], read, cfg)
    q = built.desc[::3]
    ids = [row_index(m, cfg.votes).index.search(q, 8)[1] for m in (read, built)]
    assert np.array_equal(ids[0], ids[1])
