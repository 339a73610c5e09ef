"""The thesis's experiments on any dataset (DESIGN.md "Benchmark"): each protocol's folds
(vision.bench_corpus: loo, lopo, kfold, robustness) run query sweep by query sweep, frame
by frame, with the decisions, headings and times summarised. Each runs with the unpruned
and the pruned database. Features are extracted once per extraction setting and shared by
every run.
"""

from __future__ import annotations

import hashlib
import json
import re
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from functools import cache, partial
from pathlib import Path
from typing import Any

import numpy as np

from robotd.errors import ConfigError
from robotd.order import sweep_order
from vision.bench_corpus import (
    Corpus,
    Fold,
    folds,
    load_corpora,
    read_frame,
)
from vision.bench_judge import query_result, summarise
from vision.bench_pairs import VisitPairs, share
from vision.bench_request import check_request
from vision.config import VisionConfig
from vision.dataset import MAX_PIXELS
from vision.decide import Decision
from vision.extract import extract
from vision.match import unit_descriptors
from vision.session import Model, Sweep, build_model

SCHEMA = "placerec-bench/1"


def _frame_row(d: Decision, h: float, index: int, sweep: Sweep) -> dict[str, Any]:
    v = sweep.best_visit()
    return {
        "heading_deg": h,
        "scores": d.scores,
        "best": d.best_place,
        "ratio": d.ratio,
        "status": d.status,
        "area_safe": d.area_safe,
        "heading_est_deg": d.heading_deg,
        # the stored sweep the heading is in
        "heading_visit": None if v is None else list(sweep.model.visit_names[v]),
        # the frame's place in the visit's heading order (the robot may take them otherwise)
        "index": index,
    }


# frames timed per run (`offload bench --timed-frames`): each is read and extracted again
TIMED_FRAMES = 72


def run_protocol(
    corpus: Corpus,
    config: VisionConfig,
    protocol: str,
    pruned: Sequence[bool] = (False, True),
    timing_frames: int = TIMED_FRAMES,
    coarse_deg: float = 0.0,
    graphs: Path | None = None,
    on_query: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """One run per entry of `pruned`, in lockstep; `on_query(done, queries)` is told as
    each query sweep is done (a run takes minutes). Matching time is measured honestly on
    about `timing_frames` frames of each run, spread evenly over all its queries' frames
    (every room, early and late in a sweep, where a sweep's matches have piled up: the
    first frames alone were one or two queries' start; `make bench` times 360: 72 could
    not tell a 1 ms change of a 6 ms step from a 2-core machine's noise), where each run
    matches on its own, each frame read and extracted just before it is matched (the
    baseline it is compared with, on the same frames at the same moment: the machine's
    load moves both alike); the other frames share the work: the thesis model's pairs are
    found ahead for a whole query sweep (vision.bench_pairs), and a scorer that takes
    products gets each frame's products with the unpruned database, computed once and
    sliced for the pruned one. `graphs`: a folder where each fold's HNSW graph is kept
    (`fold_graph`) for the runs after this one."""
    cfgs = {
        p: config.model_copy(update={"score": config.score.model_copy(update={"use_pruned": p})})
        for p in pruned
    }
    results: dict[bool, list[dict[str, Any]]] = {p: [] for p in pruned}
    per_fold: dict[bool, list[dict[str, Any]]] = {p: [] for p in pruned}
    match_ms: dict[bool, list[float]] = {p: [] for p in pruned}
    extract_ms: dict[bool, list[float]] = {p: [] for p in pruned}
    base_flag = min(pruned)  # the unpruned database holds every row of the pruned one
    protocol_folds = folds(corpus.visits, protocol)
    # every stride-th frame of the run is timed
    run_frames = sum(len(corpus.features[q]) for f in protocol_folds for q in f.queries)
    stride = max(1, run_frames // timing_frames) if timing_frames else 0
    frame_no = 0
    queries_done, n_queries = 0, sum(len(f.queries) for f in protocol_folds)
    if on_query is not None:  # the run's pace is timed from here
        on_query(0, n_queries)
    visit_pairs = None
    if config.score.model == "thesis" and not base_flag:  # found ahead (vision.bench_pairs)
        uses = ((q, s) for f in protocol_folds for q in f.queries for s in f.db)
        visit_pairs = VisitPairs(corpus.features, config.match.threshold, uses)
    for fold in protocol_folds:
        records = [r for k in fold.db for r in corpus.records[k]]
        models = {p: build_model(records, cfgs[p], corpus.areas) for p in pruned}
        if graphs is not None and config.searches_graph:
            for p in pruned:
                fold_graph(graphs, fold, models[p], cfgs[p])
        base = models[base_flag]
        cols = {p: np.searchsorted(base.source_rows, models[p].source_rows) for p in pruned}
        correct = dict.fromkeys(pruned, 0)
        for q in fold.queries:
            vd = next(v for v in corpus.visits if (v.place, v.visit) == q)
            headings = [float(h) for h, _ in vd.frames]
            # in the order the robot takes them (robotd.order: coarse first, or one step at
            # a time)
            order = sweep_order(len(headings), 360.0 / len(headings), coarse_deg)
            # the query's frames, read again only where a turn needs the whole image, and
            # once for every run
            images = [cache(partial(read_frame, path)) for _, path in vd.frames]
            known = None
            if visit_pairs is not None:
                known = share(models, base, cols, visit_pairs.sweep(q, base))
            sweeps = {p: Sweep(models[p], cfgs[p]) for p in pruned}
            rows: dict[bool, list[dict[str, Any]]] = {p: [] for p in pruned}
            for i in order:
                f, h = corpus.features[q][i], headings[i]
                shared = None
                timed = stride > 0 and frame_no % stride == 0 and frame_no // stride < timing_frames
                frame_no += 1
                for p in pruned:
                    if timed:
                        # read and extracted as a worker does (the features are those
                        # extracted ahead: the same)
                        t0 = time.perf_counter()
                        frame = read_frame(vd.frames[i][1])
                        extract(frame, config.extract)
                        extract_ms[p].append((time.perf_counter() - t0) * 1e3)
                        # the frame it extracted, as a worker holds it
                        d = sweeps[p].add_features(f, h, image=frame)
                        # all a worker does with a frame after extracting it
                        t = d.timings_ms
                        match_ms[p].append(sum(v for k, v in t.items() if k != "extract"))
                    elif known is not None:  # the thesis model's pairs, found ahead
                        d = sweeps[p].add_features(f, h, pairs=known[p][i], image=images[i])
                    elif not sweeps[p].takes_products:  # it searches an index instead
                        d = sweeps[p].add_features(f, h, image=images[i])
                    else:
                        if shared is None:
                            shared = unit_descriptors(f.descriptors) @ base.desc.T
                        dots = shared if p == base_flag else shared[:, cols[p]]
                        d = sweeps[p].add_features(f, h, dots=dots, image=images[i])
                    rows[p].append(_frame_row(d, h, i, sweeps[p]))
            for p in pruned:
                res = query_result(corpus, fold, q, sweeps[p], rows[p], models[p])
                correct[p] += res["correct"]
                results[p].append(res)
            queries_done += 1
            if on_query is not None:
                on_query(queries_done, n_queries)
        for p in pruned:
            per_fold[p].append(
                {"fold": fold.name, "queries": len(fold.queries), "top1": correct[p]}
            )
    runs = []
    for p in pruned:
        # rows the full database would match: every keypoint, or the pruned ones
        db_rows = sum(
            int(r.keep.sum()) if p else len(r.keep) for rs in corpus.records.values() for r in rs
        )
        summary = summarise(results[p], db_rows)
        summary["match_ms_per_frame"] = float(np.mean(match_ms[p])) if match_ms[p] else None
        summary["extract_ms_per_frame"] = float(np.mean(extract_ms[p])) if extract_ms[p] else None
        summary["timed_frames"] = len(match_ms[p])
        if summary["match_ms_per_frame"] is not None and summary["extract_ms_per_frame"]:
            # the worker's per-frame time (extract + match + score) over extraction alone
            summary["worker_over_extract"] = (
                1.0 + summary["match_ms_per_frame"] / summary["extract_ms_per_frame"]
            )
        runs.append(
            {
                "protocol": protocol,
                "pruned": p,
                "folds": per_fold[p],
                "queries": results[p],
                "summary": summary,
            }
        )
    return runs


def keypoint_counts(corpus: Corpus) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for (p, _), recs in corpus.records.items():
        d = out.setdefault(p, {"unpruned": 0, "pruned": 0})
        d["unpruned"] += sum(len(r.keep) for r in recs)
        d["pruned"] += sum(int(r.keep.sum()) for r in recs)
    return out


def fold_graph(graphs: Path, fold: Fold, model: Model, config: VisionConfig) -> str:
    """Give a fold's `model` its HNSW graph from the file kept in `graphs` for the fold's
    database, pruned or not, else built and kept there (vision.hnsw_file; what it did, as
    `Attached.source`). Why: `default`, `cautious` and their coarse-first runs match the
    same rows, and a fold's graph build was most of a run's time (18.8 of 30 s of ZInD's
    leave-one-visit-out). The file's visit digests make a graph of other rows rebuilt, and
    a build is deterministic, so a kept graph is the one the run would have built."""
    from vision.hnsw_file import attach

    key = json.dumps([sorted(fold.db), config.score.use_pruned, config.votes.hnsw_m])
    name = hashlib.blake2b(key.encode(), digest_size=8).hexdigest()
    return attach(graphs / f"{name}.hnsw", model, config.votes).source


# a configuration's coarse-first step, as its runs are named ("default@coarse30")
_COARSE = re.compile(r"(?P<spec>.*?)@coarse(?P<deg>[0-9]+(?:\.[0-9]+)?)")

# what a benchmark is told as it works: (what, done, total, unit), "extracting" frames,
# then each run's query sweeps ("default loo (2/4)")
Progress = Callable[[str, int, int, str], None]


def split_coarse(spec: str, coarse_deg: float) -> tuple[str, float]:
    """A configuration as `--config` names it, "default+votes.hfov_deg=60@coarse30" (the
    name runs are given with `coarse_deg`), as (spec, coarse step in deg): the step its
    `@coarseN` says, else `coarse_deg`. Raises ConfigError for an `@` of any other form."""
    m = _COARSE.fullmatch(spec.strip())
    if m:
        return m["spec"].strip(), float(m["deg"])
    if "@" in spec:
        raise ConfigError(
            f"{spec!r}: expected a vision configuration, or one taken coarse first as "
            "NAME@coarseDEG (e.g. default@coarse30, as --coarse 30 names its runs)"
        )
    return spec.strip(), coarse_deg


def run_name(spec: str, coarse_deg: float) -> str:
    """What a configuration's runs are called: its spec, with "@coarseN" where coarse first."""
    return f"{spec}@coarse{coarse_deg:g}" if coarse_deg else spec


def _told(tell: Progress, what: str, done: int, total: int) -> None:
    tell(what, done, total, "queries")


def run_benchmark(
    root: str | Path,
    configs: Sequence[str] = ("thesis", "default"),
    protocols: Sequence[str] = ("loo",),
    pruned: Sequence[bool] = (False, True),
    coarse_deg: float = 0.0,
    status: Callable[[str], None] | None = None,
    timed_frames: int = TIMED_FRAMES,
    graphs: Path | None = None,
    progress: Progress | None = None,
    max_pixels: int = MAX_PIXELS,
    raise_pixels_with: str | None = None,
) -> dict[str, Any]:
    """Every (configuration, protocol, pruned) run on the dataset at `root`, as one dict
    (the JSON schema of docs/bench.md). With `coarse_deg` the queries' frames are taken
    coarse first (robotd.order), and each configuration is named with it
    ("default@coarse30"); a configuration named so ("default@coarse30", `split_coarse`)
    is taken coarse first at its own step, so one run compares both orders. Everything
    asked is checked first (`check_request`); a protocol that would ask nothing is
    skipped, beside others that ask. `status` is told, in a line, which were skipped,
    what will run, when extraction is done and as each run starts; `progress` as each
    frame is extracted and each query sweep done (without it, a bar of the extraction
    on a terminal). `timed_frames`: how many frames of each run are timed
    (`run_protocol`). `graphs`: the folder where the folds' HNSW graphs are kept between
    runs (`fold_graph`), else one of its own for this call. `max_pixels`: the largest
    frame taken (`check_request`; `raise_pixels_with` the option that raises it)."""
    if graphs is None:
        with tempfile.TemporaryDirectory(prefix="placerec-graphs-") as kept:
            return run_benchmark(
                root,
                configs,
                protocols,
                pruned,
                coarse_deg=coarse_deg,
                status=status,
                timed_frames=timed_frames,
                graphs=Path(kept),
                progress=progress,
                max_pixels=max_pixels,
                raise_pixels_with=raise_pixels_with,
            )

    asked = [split_coarse(c, coarse_deg) for c in configs]
    names = [run_name(spec, deg) for spec, deg in asked]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:  # "default@coarse30" beside "default" with --coarse 30
        raise ConfigError(f"configuration {twice[0]!r} is given twice: name each once")
    specs = list(dict.fromkeys(spec for spec, _ in asked))
    by_spec: dict[str, VisionConfig] = {}
    say = status or (lambda _: None)
    for i, deg in enumerate(dict.fromkeys(deg for _, deg in asked) or [coarse_deg]):
        # each step checked against the dataset (a multiple of its sweeps' step); what the
        # check says of the frames and the camera said once
        cfgs_of, asked_protocols, skipped = check_request(
            root,
            specs,
            protocols,
            deg,
            say=say if i == 0 else None,
            max_pixels=max_pixels,
            raise_pixels_with=raise_pixels_with,
        )
        by_spec = dict(zip(specs, cfgs_of, strict=True))
    protocols = asked_protocols
    cfgs = [by_spec[spec] for spec, _ in asked]
    for protocol, why in skipped.items():  # said before the minutes of extraction
        say(f"{protocol} skipped, no query to ask: {why}")
    slow = [n for n, c in zip(names, cfgs, strict=True) if c.score.model == "thesis"]
    if slow:  # said before its minutes (a lab's: 9.5 of 15.7)
        say(
            f"{len(cfgs) * len(protocols)} runs ({', '.join(names)}; {', '.join(protocols)}); "
            f"{', '.join(slow)} matches every frame with every stored keypoint: its runs take "
            "ten or more times as long as default's (a lab's 10 rooms: 430-500 ms a frame "
            "against 30; leave it out of --config for a quicker run)"
        )
    total = len(cfgs) * len(protocols)
    tell = progress or (lambda *_: None)
    t0 = time.perf_counter()
    if progress is None:
        from rich.progress import Progress as Bar

        with Bar(transient=True) as bar:
            task = bar.add_task("extracting", total=None)
            corpora = load_corpora(
                root, cfgs, progress=lambda i, n: bar.update(task, completed=i, total=n)
            )
    else:
        corpora = load_corpora(root, cfgs, progress=lambda i, n: tell("extracting", i, n, "frames"))
    extract_seconds = time.perf_counter() - t0
    say(
        f"extracted {sum(len(v.frames) for v in corpora[0].visits)} frames of "
        f"{len(corpora[0].visits)} visits in {extract_seconds:.1f} s"
    )
    taught = Counter(v.place for v in corpora[0].visits)
    once = sorted(p for p, n in taught.items() if n < 2)
    if "loo" in protocols and once:
        # else a lab's table counts fewer queries than its places without a word
        say(
            f"loo: {', '.join(once)} taught once, so not asked (leave-one-visit-out needs"
            " two visits of a place: teach each again from another spot)"
        )
    out_cfgs = []
    for k, (cfg, corpus, name, (_, deg)) in enumerate(
        zip(cfgs, corpora, names, asked, strict=True)
    ):
        runs = []
        for j, protocol in enumerate(protocols):
            what = f"{name} {protocol} ({k * len(protocols) + j + 1}/{total})"
            say(f"running {what}")
            t0 = time.perf_counter()
            runs_of = run_protocol(
                corpus,
                cfg,
                protocol,
                pruned,
                timed_frames,
                deg,
                graphs,
                on_query=partial(_told, tell, what),
            )
            for run in runs_of:
                run["seconds"] = time.perf_counter() - t0
                runs.append(run)
        out_cfgs.append(
            {
                "config": name,
                "settings": cfg.model_dump(),
                "coarse_deg": deg,
                "runs": runs,
                "keypoints_per_place": keypoint_counts(corpus),
            }
        )
    return {
        "schema": SCHEMA,
        "dataset": str(root),
        "places": sorted({v.place for v in corpora[0].visits}),
        "visits": len(corpora[0].visits),
        "extract_seconds": extract_seconds,
        "configs": out_cfgs,
    }


def pool(results: Sequence[dict[str, Any]], name: str) -> dict[str, Any]:
    """Several datasets' results (each home of a folder of ZInD tours) as one: every
    (configuration, protocol, database) run's queries together, summarised afresh; times
    are the mean of the datasets' (each home has its own database)."""
    runs: dict[tuple[str, str, bool], list[dict[str, Any]]] = {}
    settings: dict[str, dict[str, Any]] = {}
    for result in results:
        for cfg in result["configs"]:
            settings.setdefault(cfg["config"], cfg["settings"])
            for run in cfg["runs"]:
                runs.setdefault((cfg["config"], run["protocol"], run["pruned"]), []).append(run)
    configs: dict[str, list[dict[str, Any]]] = {}
    for (config, protocol, pruned), parts in runs.items():
        queries = [q for run in parts for q in run["queries"]]
        summary = summarise(queries, sum(r["summary"]["db_keypoints"] for r in parts))
        for key in ("extract_ms_per_frame", "match_ms_per_frame", "worker_over_extract"):
            values = [r["summary"][key] for r in parts if r["summary"].get(key) is not None]
            summary[key] = float(np.mean(values)) if values else None
        summary["timed_frames"] = sum(r["summary"]["timed_frames"] for r in parts)
        configs.setdefault(config, []).append(
            {
                "protocol": protocol,
                "pruned": pruned,
                "seconds": sum(r["seconds"] for r in parts),
                "folds": [f for r in parts for f in r["folds"]],
                "summary": summary,
                "queries": queries,
            }
        )
    return {
        "schema": SCHEMA,
        "dataset": name,
        "datasets": [r["dataset"] for r in results],
        "places": sorted({p for r in results for p in r["places"]}),
        "visits": sum(r["visits"] for r in results),
        "extract_seconds": sum(r["extract_seconds"] for r in results),
        "configs": [
            {"config": c, "settings": settings[c], "runs": rs, "keypoints_per_place": {}}
            for c, rs in configs.items()
        ],
    }
