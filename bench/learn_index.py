"""A learn's cost to the worker's HNSW graph: extended by the new visit (vision.hnsw.extend,
what a worker does) against built anew (what it did before), as the database grows; a
worker's start with the graph kept in its file (vision.hnsw_file) against building it; and
the memory a worker's model and graph hold, at a start and at a learn.

    python -m bench.learn_index [DATASET] [--copies 1,4,16] [--out bench/results/learn_index.json]

The database is `copies` copies of the dataset's visits (a copy's descriptors jittered, so
copies are distinct features as other houses' would be) less the last visit, which is then
learned. Both graphs are checked against exact search: of 500 stored descriptors with
noise added, how many of their 32 exact nearest rows each graph returns (recall@32).
The memory is measured in a fresh process per size (`--memory-of`), as its resident set
grows over the records it holds throughout: the model and graph of a start, their peak,
and the same after a learn (the last model dropped, as a worker does once its sweeps end).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, cast

import numpy as np

from vision.alloc import release_free, tune_for_frames
from vision.bench_corpus import load_corpus
from vision.config import VisionConfig, preset
from vision.hnsw import RowIndex, extend, row_index
from vision.hnsw_file import load, save
from vision.match import unit_descriptors
from vision.session import Model, build_model, make_scorer
from vision.visits import SetRecord

ROOT = Path(__file__).resolve().parents[1]
K = 32


def _records(base: list[SetRecord], copies: int) -> list[SetRecord]:
    rng = np.random.default_rng(0)
    out = []
    for c in range(copies):
        for r in base:
            d = r.descriptors
            if c:
                noisy = d.astype(np.float32) + rng.normal(0, 4, d.shape)
                d = np.clip(noisy, 0, 255).astype(d.dtype)
            # a heading stands in for the measured one: the graph does not use it, and
            # measuring a copy's turns would be most of this benchmark's time
            out.append(
                dataclasses.replace(
                    r, place=f"{c:02d}-{r.place}", descriptors=d, measured_heading_deg=r.heading_deg
                )
            )
    return out


def _recall(model: Model, built: RowIndex, rng: np.random.Generator) -> float:
    rows = rng.choice(model.desc.shape[0], min(500, model.desc.shape[0]), replace=False)
    q = unit_descriptors(model.desc[rows] + rng.normal(0, 0.02, (rows.size, 128)))
    # in chunks: 500 x a million rows of products would be 2 GB
    exact = np.concatenate(
        [np.argpartition(-(c @ model.desc.T), K, axis=1)[:, :K] for c in np.array_split(q, 20)]
    )
    _, ids = built.index.search(q, K)
    found = np.where(ids >= 0, built.rows[np.maximum(ids, 0)], -1)
    return float(np.mean([np.isin(e, f).mean() for e, f in zip(exact, found, strict=True)]))


def measure(base: list[SetRecord], copies: int, cfg: VisionConfig) -> dict[str, Any]:
    records = _records(base, copies)
    last = (records[-1].place, records[-1].visit)
    old = build_model([r for r in records if (r.place, r.visit) != last], cfg)
    row_index(old, cfg.votes)
    grown, fresh = build_model(records, cfg), build_model(records, cfg)
    t0 = time.perf_counter()
    extended = extend(old, grown, cfg.votes)
    t_extend = time.perf_counter() - t0
    t0 = time.perf_counter()
    row_index(fresh, cfg.votes)
    t_build = time.perf_counter() - t0
    kept = _kept(fresh, old, records, cfg)
    rng = np.random.default_rng(1)
    return {
        "copies": copies,
        "rows": int(grown.desc.shape[0]),
        "visits": len(grown.visit_names),
        "learned_rows": int(np.diff(grown.visit_rows[-1])[0]),
        "extended": extended,
        "extend_s": round(t_extend, 3),
        "build_s": round(t_build, 3),
        "speedup": round(t_build / t_extend, 1),
        "recall_extended": round(_recall(grown, row_index(grown, cfg.votes), rng), 4),
        "recall_built": round(_recall(fresh, row_index(fresh, cfg.votes), rng), 4),
        **kept,
    }


def _kept(fresh: Model, old: Model, records: list[SetRecord], cfg: VisionConfig) -> dict[str, Any]:
    """A worker's start with the graph file (vision.hnsw_file): `fresh`'s graph written and
    read onto a model of the same records (the same neighbours as the built graph, for a
    sample of queries), and `old`'s read onto them (a start after a learn: extended)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "graph"
        t0 = time.perf_counter()
        save(path, fresh, cfg.votes)
        t_save = time.perf_counter() - t0
        size = path.stat().st_size
        again = build_model(records, cfg)
        t0 = time.perf_counter()
        source = load(path, again, cfg.votes)
        t_read = time.perf_counter() - t0
        save(path, old, cfg.votes)
        later = build_model(records, cfg)
        t0 = time.perf_counter()
        later_source = load(path, later, cfg.votes)
        t_later = time.perf_counter() - t0
    q = fresh.desc[:: max(1, fresh.desc.shape[0] // 500)]
    a, b = row_index(fresh, cfg.votes), row_index(again, cfg.votes)
    same = np.array_equal(a.rows[a.index.search(q, K)[1]], b.rows[b.index.search(q, K)[1]])
    return {
        "file_mb": round(size / 2**20, 1),
        "save_s": round(t_save, 3),
        "read": source,
        "read_s": round(t_read, 3),
        "read_same_neighbours": same,
        "read_after_learn": later_source,
        "read_after_learn_s": round(t_later, 3),
    }


def _memory_mb() -> tuple[float, float]:
    """This process's resident and peak resident memory (Linux's /proc), in MB."""
    field = dict(ln.split(":", 1) for ln in Path("/proc/self/status").read_text().splitlines())
    kb = {k: int(field[k].split()[0]) for k in ("VmRSS", "VmHWM")}  # "  1234 kB"
    return kb["VmRSS"] / 1024, kb["VmHWM"] / 1024


def _reset_peak() -> None:
    """Start the peak resident memory again from now (Linux 4.0's clear_refs 5)."""
    Path("/proc/self/clear_refs").write_text("5")


def memory(base: list[SetRecord], copies: int, cfg: VisionConfig) -> dict[str, Any]:
    """A worker's memory for its model and graph (module docstring), in this process: a
    fresh one, so that nothing measured before is in it. In MB over the records' own."""
    records = _records(base, copies)
    last = (records[-1].place, records[-1].visit)
    release_free()
    held, _ = _memory_mb()
    _reset_peak()
    old = build_model([r for r in records if (r.place, r.visit) != last], cfg)
    make_scorer(old, cfg)  # the graph and what the votes derive, as a worker's start
    release_free()
    start, start_peak = _memory_mb()
    _reset_peak()
    grown = build_model(records, cfg)
    extend(old, grown, cfg.votes)
    make_scorer(grown, cfg)
    del old
    release_free()
    learned, learn_peak = _memory_mb()
    return {
        "rows": int(grown.desc.shape[0]),
        "descriptors_mb": round(grown.desc.nbytes / 2**20, 1),
        "start_mb": round(start - held, 1),
        "start_peak_mb": round(start_peak - held, 1),
        "learned_mb": round(learned - held, 1),
        "learn_peak_mb": round(learn_peak - held, 1),
    }


def _memory_apart(dataset: Path, copies: int) -> dict[str, Any]:
    """`memory` at `copies` in a process of its own."""
    cmd = [sys.executable, "-m", "bench.learn_index", str(dataset), "--memory-of", str(copies)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return cast("dict[str, Any]", json.loads(done.stdout.splitlines()[-1]))


def main(argv: list[str] | None = None) -> int:
    # the first paragraph: its first line alone stops mid-sentence
    description = " ".join(__doc__.split("\n\n")[0].split())
    p = argparse.ArgumentParser(prog="python -m bench.learn_index", description=description)
    p.add_argument(
        "dataset",
        nargs="?",
        type=Path,
        default=ROOT / "bench/cache/demo-real-320x240",
        help="a dataset folder whose visits are copied (default: make bench's demo render)",
    )
    p.add_argument(
        "--copies", default="1,4,16", help="database sizes, in copies of the dataset (1,4,16)"
    )
    p.add_argument(
        "--out", type=Path, default=ROOT / "bench/results/learn_index.json", help="results file"
    )
    p.add_argument(
        "--memory-of",
        type=int,
        metavar="COPIES",
        help="only the memory at this many copies, measured in this process, as a JSON line "
        "(what each size runs in a process of its own)",
    )
    args = p.parse_args(argv)
    if not args.dataset.is_dir():
        raise SystemExit(f"no dataset at {args.dataset}: `make bench` renders it (bench/cache)")
    tune_for_frames()  # as a worker (offload.cli)
    cfg = preset("default")
    corpus = load_corpus(args.dataset, cfg)
    base = [r for k in corpus.records for r in corpus.records[k]]
    if args.memory_of is not None:
        del corpus
        print(json.dumps(memory(base, args.memory_of, cfg)))
        return 0
    rows = [measure(base, int(c), cfg) for c in args.copies.split(",")]
    for r in rows:
        r["memory"] = _memory_apart(args.dataset, r["copies"])
    print(f"learn: HNSW graph extended vs built anew ({args.dataset.name})")
    head = "rows|visits|extend s|build s|x|recall ext|recall new|file MB|read s|same|read+learn s"
    widths = (9, 6, 9, 8, 5, 10, 10, 8, 7, 5, 12)
    print(" ".join(f"{h:>{w}}" for h, w in zip(head.split("|"), widths, strict=True)))
    for r in rows:
        print(
            f"{r['rows']:>9,} {r['visits']:>6} {r['extend_s']:>9.3f} {r['build_s']:>8.3f} "
            f"{r['speedup']:>5.1f} {r['recall_extended']:>10.3f} {r['recall_built']:>10.3f} "
            f"{r['file_mb']:>8.1f} {r['read_s']:>7.3f} "
            f"{'yes' if r['read_same_neighbours'] else 'NO':>5} "
            f"{r['read_after_learn_s']:>12.3f}"
        )
    print("a worker's model and graph, MB: the descriptors, at a start and after a learn")
    print(" ".join(f"{h:>9}" for h in ("rows", "descr.", "start", "peak", "learned", "peak")))
    for r in rows:
        m = r["memory"]
        print(
            f"{m['rows']:>9,} {m['descriptors_mb']:>9.0f} {m['start_mb']:>9.0f} "
            f"{m['start_peak_mb']:>9.0f} {m['learned_mb']:>9.0f} {m['learn_peak_mb']:>9.0f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"dataset": str(args.dataset), "k": K, "rows": rows}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
