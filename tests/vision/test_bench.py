"""The benchmark on a small real dataset: protocols, results, JSON and plots."""

import json

import pytest

from offload.cli import main as offload
from vision.bench import folds, run_benchmark
from vision.dataset import scan


def test_loo_folds_hold_out_one_visit(dataset):
    """Leave-one-visit-out: one fold per visit of a multi-visit place, without it in the DB."""
    fs = folds(scan(dataset), "loo")
    assert (6, all(f.queries[0] not in f.db for f in fs)) == (len(fs), True)


def test_kfold_folds_by_visit_name(dataset):
    """k-fold: one fold per visit name; its visits are the queries."""
    fs = folds(scan(dataset), "kfold")
    assert [("A", 3), ("B", 3)] == [(f.name, len(f.queries)) for f in fs]


def test_unknown_protocol_is_refused(dataset):
    """A misspelt protocol names the valid ones."""
    with pytest.raises(ValueError, match="loo, kfold or robustness"):
        folds(scan(dataset), "lou")


@pytest.fixture(scope="module")
def result(dataset):
    return run_benchmark(dataset, ("thesis", "default"), ("loo",), (False, True))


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


def test_cli_writes_json_and_plots(tmp_path, dataset, capsys):
    """`offload bench --json --report` writes the results file and PNG plots."""
    out, rep = tmp_path / "r.json", tmp_path / "rep"
    assert 0 == offload(
        [
            "bench",
            str(dataset),
            "--config",
            "default",
            "--db",
            "pruned",
            "--json",
            str(out),
            "--report",
            str(rep),
        ]
    )
    assert "placerec-bench/1" == json.loads(out.read_text())["schema"]
    assert 4 == len(list(rep.glob("*.png")))
