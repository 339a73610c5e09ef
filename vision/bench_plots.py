"""The benchmark's plots (the thesis's figures 4, 6 and 8, and ours), written as PNGs.

Plots: percentual place-score matrix per fold (fig. 4), cumulative score progress of a
query (fig. 6), next-best/best ratio per place (fig. 8), frames to a confident decision,
and accuracy against frames seen.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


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
