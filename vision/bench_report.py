"""Tables and plots of benchmark results (the thesis's figures 4, 6 and 8, and ours).

Plots: percentual place-score matrix per fold (fig. 4), cumulative score progress of a
query (fig. 6), next-best/best ratio per place (fig. 8), frames to a confident decision,
and accuracy against frames seen.
"""

from __future__ import annotations

import json
import os
import statistics
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vision.bench_judge import median_interval, told_apart, wilson

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def summary_rows(result: dict[str, Any]) -> list[list[str]]:
    rows = []
    for cfg in result["configs"]:
        for run in cfg["runs"]:
            s = run["summary"]
            # lopo: the query's place is not in the database, so no answer is right but
            # "unknown"; a confident one is a false alarm
            untaught = run["protocol"] == "lopo"
            rows.append(
                [
                    cfg["config"],
                    run["protocol"],
                    "pruned" if run["pruned"] else "unpruned",
                    "-" if untaught else f"{s['top1']}/{s['queries']}",
                    "-" if untaught else _count(s.get("nearest_place_top1"), s["queries"]),
                    "-" if untaught else _int(s.get("wrong_answer_taught_nearer")),
                    f"{s['confident_right']}",
                    f"{s['confident_wrong']}",
                    f"{s['unknown']}",
                    _fmt(s["frames_to_decision_median"]),
                    _fmt(s["heading_error_median_deg"]),
                    _fmt(s.get("heading_error_at_decision_median_deg")),
                    _count(s.get("area_top1"), s["queries"]),
                    _areas_sure(s),
                    f"{s['db_keypoints']:,}",
                    _fmt(s["extract_ms_per_frame"]),
                    _fmt(s["match_ms_per_frame"]),
                ]
            )
    return rows


HEADER = [
    "config",
    "protocol",
    "db",
    "top-1",
    "nearest taught (reference)",
    "wrong, taught nearer",
    "conf. right",
    "conf. wrong",
    "unknown",
    "frames (median)",
    "heading err (deg)",
    "at decision (deg)",
    "area top-1",
    "area sure right / wrong",
    "db keypoints",
    "extract ms",
    "per frame ms",
]


IDENTIFYING = ("config", "protocol", "db")  # the columns that say which run a row is


def _int(v: int | None) -> str:
    return "-" if v is None else f"{v}"


def _count(v: int | None, n: int) -> str:
    return "-" if v is None else f"{v}/{n}"


def _areas_sure(s: dict[str, Any]) -> str:
    if s.get("area_confident_right") is None:
        return "-"
    return f"{s['area_confident_right']} / {s['area_confident_wrong']}"


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def filled(header: list[str], rows: list[list[str]]) -> tuple[list[str], list[list[str]]]:
    """The table without the columns that are "-" in every row (a robot's own export, no
    truth.json: its distances and headings; a dataset without areas: its area columns), but
    those that name a run: six of seventeen columns of nothing made the table wrap."""
    keep = [i for i, h in enumerate(header) if h in IDENTIFYING or any(r[i] != "-" for r in rows)]
    return [header[i] for i in keep], [[r[i] for i in keep] for r in rows]


def print_table(result: dict[str, Any]) -> None:
    """The summary table on stdout, as wide as COLUMNS where set, else the terminal, else
    (a file, a pipe) 170 characters, without the columns no run has a value for
    (`filled`); what names a run (config, protocol, db) is never cut short, nor any
    value: the headers wrap between words where the table would be wider, and a table
    that cannot fit even so is printed wider than asked."""
    from rich.console import Console
    from rich.measure import Measurement

    console = Console()
    if not console.is_terminal and not os.environ.get("COLUMNS", "").isdigit():
        console = Console(width=170)
    header, rows = filled(HEADER, summary_rows(result))
    t = _table(result, header, rows, narrow=False)
    unlimited = console.options.update_width(10_000)
    if Measurement.get(console, unlimited, t).maximum > console.width:
        t = _table(result, header, rows, narrow=True)
        need = Measurement.get(console, unlimited, t).minimum
        if need > console.width:
            console = Console(width=need)
    console.print(t)
    import textwrap

    from rich.text import Text

    for line in key_lines(result, header) + how_sure_lines(result):
        indent = " " * (len(line) - len(line.lstrip()) + 2)
        # names are text, never rich markup
        console.print(Text(textwrap.fill(line, console.width, subsequent_indent=indent)))
    runs = [r for c in result["configs"] for r in c["runs"]]
    if any(r["protocol"] == "loo" and not r["queries"] for r in runs):  # not a 0/0 result
        console.print("loo: no queries, no place holds two or more visits (teach one twice)")
    for cfg in result["configs"]:
        for run in cfg["runs"]:
            if len(run["folds"]) > 1 and run["protocol"] == "kfold":
                folds = ", ".join(f"{f['fold']}: {f['top1']}/{f['queries']}" for f in run["folds"])
                console.print(
                    f"{cfg['config']} {run['protocol']} "
                    f"{'pruned' if run['pruned'] else 'unpruned'} per fold: {folds}"
                )


# what each column means, said under the table for the columns it shows
KEY = {
    "top-1": "queries whose best place after all their frames is their own (the thesis's "
    "measure; '-' under lopo, where no answer but unknown is right)",
    "nearest taught (reference)": "queries whose nearest taught visit (truth.json) is of "
    "their own place: what position alone would answer, a reference",
    "wrong, taught nearer": "top-1 mistakes naming a place taught at least as near as "
    "the query's own",
    "conf. right": "queries whose first confident answer (the one the robot acts on) "
    "named their place; conf. wrong: another place; unknown: none came in all their frames",
    "frames (median)": "frames seen before that first confident answer, median over the "
    "queries that gave one",
    "heading err (deg)": "heading error after the last frame, median over the queries "
    "answered right; at decision: at the first confident answer",
    "area top-1": "top-1 judged by area (dataset.json areas); area sure right / wrong: the "
    "first answer sure of its area",
    "db keypoints": "stored keypoints the run's database matches against",
}
KEY_LOPO = (
    "lopo (each place untaught in turn): the only right answer is unknown, so conf. wrong "
    "counts false alarms and frames (median) is over the false alarms only"
)


def key_lines(result: dict[str, Any], header: list[str]) -> list[str]:
    """What the table's columns mean (those of `header`), per protocol where they differ,
    and that its times move with the machine's load: compare within a row."""
    # each named by its first words (the header's own, as wrapped, stays the table's)
    out = [f"{h.split(' (')[0]}: {KEY[h]}" for h in header if h in KEY]
    runs = [(c, r) for c in result["configs"] for r in c["runs"]]
    if any(r["protocol"] == "lopo" for _, r in runs):
        out.append(KEY_LOPO)
    if "extract ms" in header:
        out.append(
            "extract ms: reading and extracting a timed frame; per frame ms: all a worker "
            "does with it after (match, score, decide); means over the timed frames. Both "
            f"move with the machine's load{_load_seen(runs)}: compare per frame ms with "
            "extract ms within a row, not rows or runs with each other"
        )
    return ["Key: " + out[0], *(f"  {line}" for line in out[1:])] if out else []


def _load_seen(runs: list[tuple[dict[str, Any], dict[str, Any]]]) -> str:
    """The widest spread of extract ms between rows that extract alike (the same
    frames, the same work: only the load differs), where one is more than a tenth."""
    by_setting: dict[str, list[float]] = {}
    for cfg, run in runs:
        ms = run["summary"]["extract_ms_per_frame"]
        if ms is not None:
            key = json.dumps(cfg.get("settings", {}).get("extract"), sort_keys=True)
            by_setting.setdefault(key, []).append(ms)
    spreads = [(max(v) / min(v), min(v), max(v)) for v in by_setting.values() if min(v) > 0]
    if not spreads or max(spreads)[0] < 1.1:
        return ""
    _, low, high = max(spreads)
    return f" (here {low:.1f} to {high:.1f} ms between rows extracting alike)"


def _pct(interval: tuple[float, float]) -> str:
    return f"{100 * interval[0]:.0f}-{100 * interval[1]:.0f} %"


def _measures(
    run: dict[str, Any],
) -> dict[str, tuple[str, tuple[float, tuple[float, float]] | None]]:
    """A run's rates for `how_sure_lines`: name: (as said, (rate, its 95 % interval) or
    None where there is none)."""
    s, n = run["summary"], run["summary"]["queries"]
    out: dict[str, tuple[str, tuple[float, tuple[float, float]] | None]] = {}
    counts = (
        [("false alarms", s["confident_wrong"])]
        if run["protocol"] == "lopo"
        else [("top-1", s["top1"]), ("confident right", s["confident_right"])]
    )
    for name, k in counts:
        ci = wilson(k, n)
        out[name] = (f"{k}/{n} ({_pct(ci)})" if ci else f"{k}/{n}", (k / n, ci) if ci else None)
    frames = s["frames_to_decision"]
    if frames:
        med, ci_m = statistics.median(frames), median_interval(frames)
        said = (
            f"{med:g} ({ci_m[0]:g}-{ci_m[1]:g})" if ci_m else f"{med:g} (too few for an interval)"
        )
        out["frames"] = (said, (med, ci_m) if ci_m else None)
    return out


def how_sure_lines(result: dict[str, Any]) -> list[str]:
    """How sure the counts are: each run's rates with their 95 % intervals (Wilson; the
    median frames' from order statistics), and, for two configurations run alike (same
    protocol and database), which measures their queries tell apart (intervals apart)
    and which not (each within the other's interval)."""
    runs = [(c["config"], r) for c in result["configs"] for r in c["runs"] if r["queries"]]
    if not runs:
        return []
    out = [
        "How sure, from this many queries (95 % intervals: Wilson's for the counts, the "
        "order statistics' for the median frames):"
    ]
    measured = {}
    for name, run in runs:
        m = measured[(name, run["protocol"], run["pruned"])] = _measures(run)
        db = "pruned" if run["pruned"] else "unpruned"
        out.append(
            f"  {name} {run['protocol']} {db}: " + ", ".join(f"{k} {v[0]}" for k, v in m.items())
        )
    for i, (a, run) in enumerate(runs):
        for b, other in runs[i + 1 :]:
            if (other["protocol"], other["pruned"]) != (run["protocol"], run["pruned"]):
                continue
            ma, mb = (
                measured[(a, run["protocol"], run["pruned"])],
                measured[(b, run["protocol"], run["pruned"])],
            )
            said: dict[bool, list[str]] = {True: [], False: []}
            for k in ma.keys() & mb.keys():
                ra, rb = ma[k][1], mb[k][1]
                verdict = None if ra is None or rb is None else told_apart(ra, rb)
                if verdict is not None:
                    said[verdict].append(k)
            parts = [
                f"{'apart' if v else 'not told apart'}: {', '.join(k for k in ma if k in said[v])}"
                for v in (True, False)
                if said[v]
            ]
            if parts:
                db = "pruned" if run["pruned"] else "unpruned"
                n = run["summary"]["queries"]
                out.append(
                    f"  {a} vs {b}, {run['protocol']} {db}, {n} queries: " + "; ".join(parts)
                )
    return out


def _table(result: dict[str, Any], header: list[str], rows: list[list[str]], narrow: bool) -> Any:
    """The summary as a rich Table: each column as wide as its widest cell (and header),
    or, `narrow`, its widest cell and header word, the headers wrapped between words."""
    from rich.cells import cell_len
    from rich.table import Table
    from rich.text import Text

    t = Table(title=f"offload bench {result['dataset']}")
    for i, h in enumerate(header):
        ident = h in IDENTIFYING  # one line each, whatever the width
        head = max(cell_len(w) for w in h.split()) if narrow and not ident else cell_len(h)
        width = max([head, *(cell_len(row[i]) for row in rows)])
        t.add_column(
            h,
            justify="left" if ident else "right",
            no_wrap=ident,
            min_width=width,
            max_width=width,
            overflow="fold",
        )
    for row in rows:
        t.add_row(*(Text(cell) for cell in row))  # a name is text, never rich markup
    return t


def run_tag(cfg: dict[str, Any], run: dict[str, Any]) -> str:
    """What names a run's plots: config-protocol-db."""
    return f"{cfg['config']}-{run['protocol']}-{'pruned' if run['pruned'] else 'unpruned'}"


def unplotted(result: dict[str, Any]) -> list[str]:
    """The runs `write_report` draws nothing for: those without queries (a
    leave-one-visit-out on places taught once each), whose plots would be empty axes."""
    return [run_tag(c, r) for c in result["configs"] for r in c["runs"] if not r["queries"]]


def write_report(result: dict[str, Any], out: Path) -> list[Path]:
    """PNG plots of every run with queries into `out` (made only where there is one);
    returns the files written. All or nothing: drawn into a hidden folder beside `out`
    (in the nearest folder there is), then moved in, so Ctrl-C while drawing leaves
    neither plots nor a folder."""
    import shutil

    above = out.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    staging = above / f".offload-report-{os.getpid()}"
    try:
        drawn = _draw(result, staging)
        if drawn:
            out.mkdir(parents=True, exist_ok=True)
        return [path.replace(out / path.name) for path in drawn]
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _draw(result: dict[str, Any], out: Path) -> list[Path]:
    """`write_report`'s plots, drawn into `out` (made where there is one)."""
    written: list[Path] = []
    for name, fig in figures(result):
        out.mkdir(parents=True, exist_ok=True)
        written.append(_save(fig, out / name))
    return written


def figures(result: dict[str, Any]) -> Iterator[tuple[str, Figure]]:
    """Each plot of `write_report` as (file name, figure), drawn as it is asked for (one
    figure at a time, not every run's held at once); runs without queries have none
    (`unplotted`: an empty matrix has no maximum). The caller closes each figure."""
    import matplotlib

    matplotlib.use("Agg")
    places = result["places"]
    for cfg in result["configs"]:
        for run in cfg["runs"]:
            tag, qs = run_tag(cfg, run), run["queries"]
            if not qs:
                continue
            yield f"{tag}-scores.png", _scores_figure(places, qs, tag)
            yield f"{tag}-ratio.png", _ratio_figure(qs, tag, decide_ratio(cfg))
            untaught = run["protocol"] == "lopo"
            q, why = shown_query(qs, untaught)
            yield f"{tag}-progress.png", _progress_figure(places, q, tag, why, untaught)
            yield f"{tag}-frames.png", _frames_figure(qs, run["summary"], tag, untaught)


def decide_ratio(cfg: dict[str, Any]) -> float | None:
    """The next-best/best ratio below which the configuration decides (its
    `decide.max_ratio`: the thesis's 0.6, `default`'s 0.3); None where its settings are
    not in the result."""
    ratio = cfg.get("settings", {}).get("decide", {}).get("max_ratio")
    return None if ratio is None else float(ratio)


def _wrapped(fig: Figure, text: str, size: float = 12.0) -> str:
    """`text` wrapped to the width of `fig` in a `size`-point font (a title's, by
    default): a long configuration's tag in a title ran off the figure's edges."""
    import textwrap

    # a character is about 0.6 of the font's size wide, at 72 points an inch; a title is
    # centred on its axes, which the y axis's labels push right
    chars = max(20, int(0.85 * fig.get_figwidth() * 72 / (0.6 * size)))
    return textwrap.fill(text, chars)


def _query_ticks(ax: Axes, qs: list[dict[str, Any]], most: int = 50) -> None:
    """Name the queries along the x axis (place/visit, upright text read sideways), every
    one where there are at most `most`, else every k-th (they would overlap)."""
    every = -(-len(qs) // most)  # ceil
    at = range(0, len(qs), every)
    ax.set_xticks(at, [f"{qs[j]['place']}/{qs[j]['visit']}" for j in at], rotation=90, fontsize=6)


def _scores_figure(places: list[str], qs: list[dict[str, Any]], tag: str) -> Figure:
    """fig. 4: percentual place scores after the last frame, one column per query."""
    import matplotlib.pyplot as plt

    m = np.zeros((len(places), len(qs)))
    for j, q in enumerate(qs):
        sc = q["frames"][-1]["scores"]
        tot = sum(sc.values()) or 1.0
        for i, p in enumerate(places):
            m[i, j] = sc.get(p, 0.0) / tot
    fig, ax = plt.subplots(figsize=(max(6, len(qs) * 0.35), max(4, len(places) * 0.3)))
    ax.imshow(m, aspect="auto", cmap="gray", origin="lower", vmin=0, vmax=max(m.max(), 1e-9))
    for j, q in enumerate(qs):
        ax.plot(j, int(np.argmax(m[:, j])), "o", color="lime", ms=4)
        ax.plot(j, places.index(q["place"]), "x", color="red", ms=4)
    _query_ticks(ax, qs, most=len(qs))  # the figure widens with the queries
    ax.set_yticks(range(len(places)), places, fontsize=6)
    ax.set_title(_wrapped(fig, f"{tag}: place scores, % (o best, x true)"))
    fig.tight_layout()
    return fig


def _ratio_figure(qs: list[dict[str, Any]], tag: str, decides_below: float | None) -> Figure:
    """fig. 8: the final next-best/best ratio of each query, with the line the
    configuration decides below (the thesis's figure draws its own 0.6)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ratios = [q["ratio"] if q["ratio"] is not None else 1.0 for q in qs]
    colours = ["tab:green" if q["correct"] else "tab:red" for q in qs]
    ax.scatter(range(len(qs)), ratios, c=colours)
    if decides_below is not None:
        label = f"decides below {decides_below:g} (decide.max_ratio)"
        ax.axhline(decides_below, ls="--", color="gray", label=label)
        ax.legend(fontsize=7)  # where it hides fewest queries
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("next-best / best")
    _query_ticks(ax, qs)
    ax.set_title(_wrapped(fig, f"{tag}: final ratio per query (green right, red wrong)"))
    fig.tight_layout()
    return fig


def shown_query(qs: list[dict[str, Any]], untaught: bool) -> tuple[dict[str, Any], str]:
    """The query a run's progress plot shows, and why: its first confident mistake (under
    lopo, its first false alarm), the one worth seeing, else its first query."""
    mistake = "false alarm" if untaught else "confident mistake"
    for q in qs:
        c = q.get("confident")
        if c is not None and not c["correct"]:
            return q, f"first {mistake}: {c['place']} at frame {c['frame']}"
    return qs[0], f"first query; no {mistake} in the run"


def _progress_figure(
    places: list[str], q: dict[str, Any], tag: str, why: str, untaught: bool
) -> Figure:
    """fig. 6: the cumulative score of every place over the query's frames: the places
    that led it (its first confident answer, the last frame's best) named and coloured,
    its own place drawn thick (not under lopo: untaught, it has no score), the others
    thin and grey under one legend entry. The title says which query and why it."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    c = q.get("confident")
    led = {}  # place: its label
    if c is not None and c["place"] != q["place"]:
        led[c["place"]] = f"{c['place']} (answered at frame {c['frame']})"
    final = q["frames"][-1]["best"]
    if final is not None and final != q["place"] and final not in led:
        led[final] = f"{final} (best at the last frame)"
    others = [p for p in places if p != q["place"] and p not in led]
    for k, p in enumerate(others):
        ax.plot(*_progress(q, p), lw=0.8, color="gray", label=None if k else "other places")
    for p, colour in zip(led, ("tab:red", "tab:orange"), strict=False):
        ax.plot(*_progress(q, p), lw=2.0, color=colour, label=led[p])
    if not untaught:
        ax.plot(*_progress(q, q["place"]), lw=2.5, color="tab:blue", label=f"{q['place']} (true)")
    ax.set_xlabel("frames")
    ax.set_ylabel("cumulative place score")
    said = f"{q['place']}/{q['visit']}" + (" (untaught)" if untaught else "")
    ax.set_title(_wrapped(fig, f"{tag}: score progress of {said}, {why}", 10.0), fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _progress(q: dict[str, Any], place: str) -> tuple[range, list[float]]:
    ys = [f["scores"].get(place, 0.0) for f in q["frames"]]
    return range(1, len(ys) + 1), ys


def _frames_figure(
    qs: list[dict[str, Any]], summary: dict[str, Any], tag: str, untaught: bool
) -> Figure:
    """Ours: top-1 accuracy against frames seen (under lopo, where top-1 means nothing,
    the queries that have given a false alarm by then), and frames to a confident
    decision (under lopo, to a false alarm)."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    n_frames = max(len(q["frames"]) for q in qs)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
    seen = range(1, n_frames + 1)
    if untaught:
        alarms = [
            sum(1 for q in qs if q["confident"] and q["confident"]["frame"] <= k) for k in seen
        ]
        a1.step(seen, alarms, where="post", color="tab:red")
        a1.set_ylim(0, len(qs) + 0.5)
        a1.set_ylabel(f"false alarms (of {len(qs)} queries)")
    else:
        acc = [np.mean([q["frames"][k - 1]["best"] == q["place"] for q in qs]) for k in seen]
        a1.plot(seen, acc)
        a1.set_ylim(0, 1.02)
        a1.set_ylabel("top-1 accuracy")
    a1.set_xlabel("frames seen")
    for ax in (a1, a2) if untaught else (a2,):  # counts of queries
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ftd = summary["frames_to_decision"]
    a2.hist(ftd, bins=range(1, n_frames + 2), color="tab:red" if untaught else None)
    a2.set_xlabel("frames to a false alarm" if untaught else "frames to a confident decision")
    a2.set_title(
        f"{len(ftd)}/{len(qs)} false alarms" if untaught else f"{len(ftd)}/{len(qs)} confident"
    )
    fig.suptitle(_wrapped(fig, tag))
    fig.tight_layout()
    return fig


def _save(fig: Figure, path: Path) -> Path:
    """Save `fig` as the PNG `path`, whole or not at all (written beside it, renamed)."""
    import matplotlib.pyplot as plt

    partial = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        fig.savefig(partial, dpi=110, format="png")
        partial.replace(path)
    finally:
        plt.close(fig)
        partial.unlink(missing_ok=True)
    return path
