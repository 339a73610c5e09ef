"""`offload bench`'s table and plots on a real run: columns without values left out, and
the plots' threshold line, query names, legends and titles."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from offload.cli import main as offload
from vision.bench import run_benchmark
from vision.bench_plots import figures
from vision.bench_table import HEADER, filled

# the columns of a dataset without truth.json or areas (the test rooms), without times
UNTIMED = [
    *("config", "protocol", "db", "top-1", "conf. right", "conf. wrong", "unknown"),
    *("all frames sure right / wrong", "frames (median)", "db keypoints"),
]
LONG = "default+decide.max_ratio=0.25+votes.ef_search=48"  # a long tag, its own ratio


def header(out: str) -> list[str]:
    """The column names of a table printed on one header line (COLUMNS wide enough)."""
    line = next(line for line in out.splitlines() if line.startswith("┃"))
    return [cell.strip() for cell in line.strip("┃").split("┃")]


def test_a_column_with_a_value_in_any_row_is_kept():
    """Columns "-" in every row go, one with a value in any row stays; the columns that
    name a run stay whatever they hold."""
    rows = [["default", "loo", "pruned", "-", "-"], ["thesis", "loo", "-", "-", "3"]]
    head = ["config", "protocol", "db", "top-1", "unknown"]
    assert (["config", "protocol", "db", "unknown"], [r[:3] + r[4:] for r in rows]) == filled(
        head, rows
    )


def test_timed_frames_0_leaves_the_time_columns_out(tmp_path, dataset, capsys, monkeypatch):
    """`--timed-frames 0` times nothing: the table has no time columns (nor, on rooms
    without truth.json or areas, heading, distance or area ones), the JSON every field
    with its times null."""
    monkeypatch.setenv("COLUMNS", "400")
    out = tmp_path / "r.json"
    argv = ["bench", str(dataset), "--config", "default", "--db", "pruned", "--json", str(out)]
    assert 0 == offload([*argv, "--timed-frames", "0"])
    assert UNTIMED == header(capsys.readouterr().out)
    s = json.loads(out.read_text())["configs"][0]["runs"][0]["summary"]
    assert (0, None, None) == (
        s["timed_frames"],
        s["match_ms_per_frame"],
        s["extract_ms_per_frame"],
    )


def test_every_column_is_shown_where_it_has_a_value(dataset, capsys, monkeypatch):
    """With times (the default) the two time columns are back, after the others."""
    monkeypatch.setenv("COLUMNS", "400")
    argv = ["bench", str(dataset), "--config", "default", "--db", "pruned", "--timed-frames", "3"]
    assert 0 == offload(argv)
    assert [*UNTIMED, *HEADER[-2:]] == header(capsys.readouterr().out)


@pytest.fixture(scope="module")
def drawn(dataset: Path) -> Any:
    """Each plot of a real thesis and LONG run (loo, pruned), by file name; closed after."""
    import matplotlib.pyplot as plt

    result = run_benchmark(dataset, ("thesis", LONG), ("loo",), (True,), timed_frames=0)
    figs = dict(figures(result))
    yield figs
    for fig in figs.values():
        plt.close(fig)


def test_the_ratio_plot_draws_the_configurations_own_line(drawn):
    """`*-ratio.png` draws the line each configuration decides below, labelled: the
    thesis's 0.6, and 0.25 where the configuration says so (it was 0.6 for every one)."""
    got = {}
    for name in (f"{LONG}-loo-pruned-ratio.png", "thesis-loo-pruned-ratio.png"):
        (line,) = [ln for ln in drawn[name].axes[0].get_lines() if ln.get_linestyle() == "--"]
        got[name.split("-loo")[0]] = (line.get_ydata()[0], line.get_label())
    assert {
        LONG: (0.25, "decides below 0.25 (decide.max_ratio)"),
        "thesis": (0.6, "decides below 0.6 (decide.max_ratio)"),
    } == got


def test_the_ratio_plot_names_its_queries(drawn):
    """`*-ratio.png`'s x axis names each query place/visit, not its number."""
    ax = drawn["thesis-loo-pruned-ratio.png"].axes[0]
    names = [f"room{i}/{v}" for i in range(3) for v in "AB"]
    assert names == [t.get_text() for t in ax.get_xticklabels()]


def test_the_progress_plot_labels_the_other_places(drawn):
    """`*-progress.png`'s legend names the true place and, once, the other places."""
    legend = drawn["thesis-loo-pruned-progress.png"].axes[0].get_legend()
    assert ["other places", "room1 (answered at frame 1)", "room0 (true)"] == [
        t.get_text() for t in legend.get_texts()
    ]


def test_every_title_fits_its_figure(drawn):
    """No plot's title runs off its figure, a long configuration's tag included (the
    scores plot's was cut at both edges)."""
    out = []
    for name, fig in drawn.items():
        renderer = fig.canvas.get_renderer()
        fig.canvas.draw()
        texts = [ax.title for ax in fig.axes] + ([fig._suptitle] if fig._suptitle else [])
        for text in texts:
            box = text.get_window_extent(renderer)
            if box.x0 < 0 or box.x1 > fig.bbox.width or box.y1 > fig.bbox.height:
                out.append((name, text.get_text()))
    assert [] == out
