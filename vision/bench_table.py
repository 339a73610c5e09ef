"""The benchmark's summary table as printed: one row per run, the columns some run has a
value for, and under it the key to those columns (then `vision.bench_sure`'s lines on how
sure the counts are).
"""

from __future__ import annotations

import json
import os
from typing import Any

from vision.bench_sure import how_sure_lines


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
                    _full_sure(s),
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
    "all frames sure right / wrong",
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


def _full_sure(s: dict[str, Any]) -> str:
    if s.get("full_sweep_confident_right") is None:  # results written before it was kept
        return "-"
    return f"{s['full_sweep_confident_right']} / {s['full_sweep_confident_wrong']}"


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
    import textwrap

    from rich.console import Console
    from rich.measure import Measurement
    from rich.text import Text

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
    "all frames sure right / wrong": "the answer after all the frames (a sweep turned all "
    "the way round, `robotctl sweep --full`), judged again on every one of them: sure of "
    "its place / of another (false alarms under lopo); a sweep sure part way may end unknown",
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
