"""`offload bench` on a lab's walk: progress while it works, a key and how sure its counts
are under the table, a timing note, `NAME@coarseN` configurations, and lopo plots that
show false alarms (real frames of a place with a look-alike twin: under lopo each names
the other)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from offload.cli import main as offload
from offload.cli_bench import Ticker
from robotd.errors import ConfigError
from tests.vision.conftest import make_pano, sweep_frames, visit_of
from vision.bench import run_benchmark
from vision.bench_judge import mcnemar, median_interval, told_apart, wilson
from vision.bench_plots import figures, shown_query
from vision.bench_sure import how_sure_lines, paired_line
from vision.bench_table import _load_seen, key_lines


def _write(root: Path, place: str, visit: str, pano: Any) -> None:
    d = root / place / visit
    d.mkdir(parents=True)
    for h, data in sweep_frames(pano, (160, 120)):  # small frames: quick to extract
        (d / f"{int(h):03d}.jpg").write_bytes(data)


@pytest.fixture(scope="module")
def twins(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """annex and bath (two visits each), study (two visits) and kitchen, one visit of
    study's own panorama turned 90 deg: a look-alike, so with either untaught (lopo) the
    robot names the other, the first false alarm at kitchen/A, not the first query."""
    root = tmp_path_factory.mktemp("twins")
    study = make_pano(100)
    for place, i in (("annex", 101), ("bath", 102)):
        _write(root, place, "A", make_pano(i))
        _write(root, place, "B", visit_of(make_pano(i), 37.0, i))
    _write(root, "study", "A", study)
    _write(root, "study", "B", visit_of(study, 37.0, 0))
    _write(root, "kitchen", "A", visit_of(study, 90.0, 5))
    return root


@pytest.fixture(scope="module")
def walk(twins: Path) -> tuple[dict[str, Any], list[str]]:
    """One real run of `default` step by step and coarse first (`default@coarse30`), loo
    and lopo, pruned, four frames a run timed, its progress told to a Ticker that writes
    a line at every call; the result and the lines."""
    lines: list[str] = []
    ticker = Ticker(terminal=False, every_s=0.0, write=lines.append)
    result = run_benchmark(
        twins,
        ("default", "default@coarse30"),
        ("loo", "lopo"),
        (True,),
        timed_frames=4,
        progress=ticker,
    )
    return result, lines


def _run(result: dict[str, Any], config: str, protocol: str) -> dict[str, Any]:
    cfg = next(c for c in result["configs"] if c["config"] == config)
    return next(r for r in cfg["runs"] if r["protocol"] == protocol)


def test_wilson_interval_of_hand_computed_counts():
    """95 % Wilson intervals, by hand (z = 1.96): 8/16 is 0.5 -+ 0.2200 (0.2800-0.7200);
    0/16 is 0 to z^2/(n+z^2) = 3.8415/19.8415 = 0.1936; 16/16 its mirror; 12/16 is
    centre 0.7016 -+ 0.1966; no queries, no interval."""
    got = [wilson(8, 16), wilson(0, 16), wilson(16, 16), wilson(12, 16)]
    want = [(0.2800, 0.7200), (0.0, 0.1936), (0.8064, 1.0), (0.5050, 0.8982)]
    assert want == [(round(lo, 4), round(hi, 4)) for lo, hi in got]
    assert wilson(0, 0) is None


def test_median_interval_from_order_statistics():
    """The median's 95 % interval: of 9 values the 2nd and 8th (P(B(9,1/2) <= 1) = 10/512
    = 0.0195 <= 0.025, P(<= 2) = 46/512 too much); of 6 the smallest and largest (1/64);
    of 5 none (1/32 = 0.031 > 0.025)."""
    assert ((2, 8), (1, 6), None) == (
        median_interval([5, 1, 9, 3, 7, 2, 8, 4, 6]),
        median_interval([6, 1, 5, 2, 4, 3]),
        median_interval([1, 2, 3, 4, 5]),
    )


def test_two_rates_are_told_apart_only_where_their_intervals_do_not_overlap():
    """0/16 against 12/16 (0-0.19, 0.51-0.90): apart; 8/16 against 8/16: each within the
    other's, not told apart; 3/18 against 7/18 (0.06-0.39, 0.20-0.61): overlapping but
    7/18 = 0.39 outside 3/18's interval, so neither is said."""

    def rate(k: int, n: int) -> tuple[float, tuple[float, float]]:
        ci = wilson(k, n)
        assert ci is not None
        return k / n, ci

    assert [True, False, None] == [
        told_apart(rate(0, 16), rate(12, 16)),
        told_apart(rate(8, 16), rate(8, 16)),
        told_apart(rate(3, 18), rate(7, 18)),
    ]


def test_plain_progress_says_count_time_and_what_is_left():
    """Off a terminal a line at most every `every_s` seconds, with the count, the time so
    far and what the pace gives; a new stage is timed from its own start, and a stage's
    last step is not said (the next status line follows)."""
    lines: list[str] = []
    now = [0.0]
    ticker = Ticker(terminal=False, every_s=10.0, clock=lambda: now[0], write=lines.append)
    for t, args in [
        (0.0, ("extracting", 1, 100, "frames")),
        (4.0, ("extracting", 20, 100, "frames")),  # too soon
        (10.0, ("extracting", 50, 100, "frames")),
        (12.0, ("extracting", 100, 100, "frames")),  # done
        (12.0, ("thesis lopo (2/4)", 0, 4, "queries")),
        (102.0, ("thesis lopo (2/4)", 1, 4, "queries")),
    ]:
        now[0] = t
        ticker(*args)
    assert [
        "offload bench: extracting: 50/100 frames in 10 s, about 10 s left",
        "offload bench: thesis lopo (2/4): 1/4 queries in 1 min 30 s, about 4 min 30 s left",
    ] == lines


def test_a_real_run_tells_its_progress_within_extraction_and_each_run(walk):
    """A real run tells the Ticker each frame extracted and each query sweep done, each
    run named with its place among the runs."""
    _, lines = walk
    said = {line.split(": ")[1] for line in lines}
    assert {
        "extracting",
        "default loo (1/4)",
        "default lopo (2/4)",
        "default@coarse30 loo (3/4)",
        "default@coarse30 lopo (4/4)",
    } == said
    assert "offload bench: default lopo (2/4): 1/7 queries in" in next(
        line for line in lines if "default lopo (2/4): 1/" in line
    )


def test_a_configuration_named_coarse_first_runs_coarse_first_beside_one_step(walk):
    """`default@coarse30` beside `default` in one run: the first is taken 0, 30, 60 ...
    first (frame indices 0, 3, 6 ...), the other one step at a time, each recorded."""
    result, _ = walk
    got = {
        c["config"]: (
            c["coarse_deg"],
            [f["index"] for f in c["runs"][0]["queries"][0]["frames"][:4]],
        )
        for c in result["configs"]
    }
    assert {"default": (0.0, [0, 1, 2, 3]), "default@coarse30": (30.0, [0, 3, 6, 9])} == got


@pytest.mark.parametrize(
    ("configs", "coarse", "said"),
    [
        (("default@fine30",), 0.0, "expected a vision configuration, or one taken coarse first"),
        (("default", "default@coarse30"), 30.0, "'default@coarse30' is given twice"),
        (("default@coarse25",), 0.0, "coarse_deg 25 is not a multiple of the sweep's step"),
    ],
)
def test_a_coarse_first_name_is_checked_before_extraction(twins, configs, coarse, said):
    """A misspelt `@`, the same run named twice (`default@coarse30` with --coarse 30), a
    step off the sweep's grid: refused saying why, before a frame is extracted."""
    with pytest.raises(ConfigError, match=said):
        run_benchmark(twins, configs, ("loo",), (True,), coarse_deg=coarse)


def test_the_key_says_what_lopo_counts_and_that_times_move_with_load(walk):
    """Under the table: what each shown column means, that lopo's conf. wrong are false
    alarms and its frames the false alarms' only, and that the times move with the
    machine's load, to be compared within a row."""
    result, _ = walk
    header = ["config", "protocol", "db", "top-1", "conf. right", "frames (median)", "extract ms"]
    text = "\n".join(key_lines(result, header))
    assert (True, True, True, True) == (
        text.startswith("Key: top-1: queries whose best place"),
        "conf. wrong counts false alarms and frames (median) is over the false alarms" in text,
        "move with the machine's load" in text,
        "within a row" in text,
    )


def test_the_spread_of_extraction_times_between_rows_is_said():
    """Rows extracting alike whose extract ms differ by more than a tenth: the spread is
    said (the lab's 74.8 to 154.3 ms in one run); within a tenth, or across extraction
    settings (thesis describes keypoints otherwise), nothing."""

    def run(extract: str, ms: float) -> tuple[dict[str, Any], dict[str, Any]]:
        return {"settings": {"extract": {"d": extract}}}, {"summary": {"extract_ms_per_frame": ms}}

    assert [" (here 74.8 to 154.3 ms between rows extracting alike)", "", ""] == [
        _load_seen([run("a", 154.3), run("a", 74.8), run("a", 100.0)]),
        _load_seen([run("a", 100.0), run("a", 105.0)]),
        _load_seen([run("a", 100.0), run("b", 170.0)]),
    ]


def test_how_sure_gives_each_rate_its_interval_and_says_what_is_not_told_apart(walk):
    """Each run's counts with their 95 % intervals (lopo: its false alarms), and two
    configurations run alike compared: on 7 queries default's and its coarse-first
    run's false alarms cannot be told apart."""
    result, _ = walk
    lines = how_sure_lines(result)
    lopo = _run(result, "default", "lopo")["summary"]
    k, n = lopo["confident_wrong"], lopo["queries"]
    lo, hi = wilson(k, n) or (0.0, 0.0)
    assert f"  default lopo pruned: false alarms {k}/{n} ({100 * lo:.0f}-{100 * hi:.0f} %)" in [
        line.split(", frames")[0] for line in lines
    ]
    pair = next(line for line in lines if line.startswith("  default vs default@coarse30, lopo"))
    assert pair.startswith(
        f"  default vs default@coarse30, lopo pruned, {n} queries: not told apart: false alarms"
    )


def test_the_cli_accepts_coarse_first_names_and_prints_the_key(twins, capsys, monkeypatch):
    """`offload bench --config thesis,default@coarse30` runs (`default@coarse30` was refused
    as an unknown configuration), saying before it extracts that thesis is the slow one;
    the key and how sure the counts are follow the table."""
    monkeypatch.setenv("COLUMNS", "200")
    argv = ["bench", str(twins), "--config", "thesis,default@coarse30", "--protocol", "lopo"]
    assert 0 == offload([*argv, "--db", "pruned", "--timed-frames", "0"])
    out, err = capsys.readouterr()
    assert (True, True, True, True) == (
        "│ default@coarse30 │ lopo" in out,
        "\nKey: conf. right: " in out,
        "\nHow sure" in out,
        # after what the check says of the frames and camera (this dataset gives no lens)
        "offload bench: 2 runs (thesis, default@coarse30; lopo); thesis matches every "
        "frame with every stored keypoint: its runs take ten or more times as long" in err,
    )


def test_a_lopo_progress_plot_shows_the_first_false_alarm_and_names_who_led(walk):
    """lopo's progress plot shows its first false alarm (kitchen/A, not the first query
    annex/A), named in the title, the place it named drawn and labelled, and no line
    for the untaught place's own (always zero)."""
    import matplotlib.pyplot as plt

    result, _ = walk
    run = _run(result, "default", "lopo")
    q, _ = shown_query(run["queries"], untaught=True)
    c = q["confident"]
    figs = dict(figures(result))
    try:
        ax = figs["default-lopo-pruned-progress.png"].axes[0]
        assert (
            ("kitchen", "A", "study"),
            f"default-lopo-pruned: score progress of kitchen/A (untaught), first false alarm: "
            f"study at frame {c['frame']}",
            ["other places", f"study (answered at frame {c['frame']})"],
        ) == (
            (q["place"], q["visit"], c["place"]),
            ax.get_title().replace("\n", " "),
            [t.get_text() for t in ax.get_legend().get_texts()],
        )
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_a_loo_progress_plot_without_mistakes_shows_the_first_query(walk):
    """Where no query made a confident mistake, the progress plot shows the first query,
    saying so, its own place thick and the others under one legend entry."""
    import matplotlib.pyplot as plt

    result, _ = walk
    figs = dict(figures(result))
    try:
        ax = figs["default-loo-pruned-progress.png"].axes[0]
        assert (
            "default-loo-pruned: score progress of annex/A, first query; no confident "
            "mistake in the run",
            ["other places", "annex (true)"],
        ) == (
            ax.get_title().replace("\n", " "),
            [t.get_text() for t in ax.get_legend().get_texts()],
        )
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_a_lopo_frames_plot_counts_false_alarms_not_top1(walk, tmp_path):
    """lopo's frames plot draws the false alarms given by each frame (ending at the run's
    count), not a top-1 accuracy that means nothing there; loo's keeps top-1. The PNGs
    are written."""
    from vision.bench_plots import write_report

    result, _ = walk
    files = {p.name: p for p in write_report(result, tmp_path / "rep")}
    figs = dict(figures(result))
    import matplotlib.pyplot as plt

    try:
        lopo = figs["default-lopo-pruned-frames.png"].axes
        loo = figs["default-loo-pruned-frames.png"].axes
        alarms = _run(result, "default", "lopo")["summary"]["confident_wrong"]
        assert (
            "false alarms (of 7 queries)",
            alarms,
            f"{alarms}/7 false alarms",
            "frames to a false alarm",
            "top-1 accuracy",
        ) == (
            lopo[0].get_ylabel(),
            lopo[0].get_lines()[0].get_ydata()[-1],
            lopo[1].get_title(),
            lopo[1].get_xlabel(),
            loo[0].get_ylabel(),
        )
        assert files["default-lopo-pruned-frames.png"].stat().st_size > 0
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_mcnemar_of_hand_computed_splits():
    """The exact two-sided p of a discordant split, by hand: 14 against 0 is 2 / 2**14;
    3 against 1 is 2 (1 + 4) / 16 = 0.625; 6 against 1 is 2 (1 + 7) / 128 = 0.125; an
    even split or none at all is 1."""
    assert (2 / 2**14, 0.625, 0.125, 1.0, 1.0) == (
        mcnemar(14, 0),
        mcnemar(1, 3),
        mcnemar(6, 1),
        mcnemar(4, 4),
        mcnemar(0, 0),
    )


def _loo(hits: list[tuple[bool, bool]]) -> dict[str, Any]:
    """A loo run whose queries are (top-1 right, confident and right) as given."""
    queries = [
        {
            "fold": f"p{i}/A",
            "place": f"p{i}",
            "visit": "A",
            "correct": top1,
            "confident": {"place": f"p{i}", "frame": 3, "correct": True} if sure else None,
        }
        for i, (top1, sure) in enumerate(hits)
    ]
    return {"protocol": "loo", "pruned": True, "queries": queries}


def test_two_runs_on_the_same_queries_are_compared_query_by_query():
    """A pair of configurations on the same 16 queries, compared query by query: 8 of 16
    confident right against 0, all 8 under the first only, is apart (2 / 2**8 = 0.008),
    though top-1 is the same on every query; 2 against 1 right under one only is not told
    apart (p = 1); runs on other queries are not paired."""
    a = _loo([(True, True)] * 8 + [(False, False)] * 8)
    b = _loo([(True, False)] * 8 + [(False, False)] * 8)
    assert paired_line("x", a, "y", b) == (
        "    paired, query by query (McNemar's exact test): top-1 the same on every query; "
        "confident right 8 only x, 0 only y, p = 0.008 (apart)"
    )
    c = _loo([(True, False)] * 2 + [(False, False)] * 14)
    d = _loo([(False, False)] * 2 + [(True, False)] * 1 + [(False, False)] * 13)
    assert paired_line("x", c, "y", d) == (
        "    paired, query by query (McNemar's exact test): top-1 2 only x, 1 only y, p = 1 "
        "(not told apart); confident right the same on every query"
    )
    other = _loo([(True, True)] * 17)
    assert paired_line("x", a, "y", other) is None
