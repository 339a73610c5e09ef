"""Offload link benchmark: JPEG vs raw 640x480 frames, one and two pool workers.

    python -m bench.offload_bench [--frames 12] [--out bench/results/offload.json]

Reports bytes per frame, robot-side encode ms per frame, worker frames per second and
per-frame latency p50/p95 (send to decision, CURVE on, as the robot sees it). Setup: a
pool broker in this process, workers as real `offload serve --connect` processes, a
database of two demo places taught at 640x480, and two robots (threads, one client each)
localising at once, each with one frame in flight (a robot turns between frames).
Writes JSON and prints a table; takes well under a minute on two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal.world.equirect import render_view
from offload.client import OffloadClient
from offload.codec import encode_image, pack
from offload.keys import init_keys
from offload.pool import Broker
from offload.protocol import Frame

ROOT = Path(__file__).resolve().parents[1]
PANOS = ROOT / "hal" / "world" / "demo" / "panos"
W, H = 640, 480
ROBOTS = 2


def _views(name: str, headings: list[float]) -> list[np.ndarray]:
    pano = cv2.imread(str(PANOS / f"{name}.jpg"))
    if pano is None:
        raise SystemExit(f"demo panorama {name} missing under {PANOS}")
    return [render_view(pano, h, W, H) for h in headings]


def _teach(db_path: Path) -> None:
    from vision.config import preset
    from vision.database import KeypointDB

    with KeypointDB(db_path) as db:
        for place in ("kitchen", "office"):
            views = _views(f"{place}_A", list(range(0, 360, 10)))
            db.add_visit(
                place,
                "A",
                [(float(i * 10), encode_image(v)) for i, v in enumerate(views)],
                config=preset("default"),
            )


def _encode_all(views: list[np.ndarray], encoding: str) -> tuple[list[bytes], float]:
    t0 = time.perf_counter()
    out = [encode_image(v, encoding) for v in views]
    return out, (time.perf_counter() - t0) * 1e3 / len(views)


def _robot(
    i: int,
    ep: str,
    keys: Path,
    spool: Path,
    frames: list[bytes],
    encoding: str,
    latencies: list[float],
    compute: list[float],
    errors: list[BaseException],
) -> None:
    try:
        with OffloadClient(
            [ep],
            spool / f"r{i}",
            server_public_key=keys / "worker.key",
            client_keys=keys / "robot.key_secret",
            max_in_flight=1,
            timeout_s=30,
        ) as c:
            sid = f"bench-{encoding}-{i}-{time.monotonic_ns()}"
            c.start_sweep(sid, "localise")
            for seq, data in enumerate(frames):
                t0 = time.perf_counter()
                c.send_frame(sid, seq, 7.0 + 10 * seq, None, data, W, H, encoding=encoding)
                d = c.decision_for(sid, seq, 30)
                latencies.append((time.perf_counter() - t0) * 1e3)
                if d is not None:  # the worker's own time: decode + SIFT + match + score
                    compute.append(d.timings_ms.get("total", float("nan")))  # type: ignore[union-attr]
            c.end_sweep(sid, timeout_s=30)
    except BaseException as err:  # reported by the caller
        errors.append(err)


def _run(ep: str, keys: Path, spool: Path, frames: list[bytes], encoding: str) -> dict[str, Any]:
    latencies: list[float] = []
    compute: list[float] = []
    errors: list[BaseException] = []
    threads = [
        threading.Thread(
            target=_robot, args=(i, ep, keys, spool, frames, encoding, latencies, compute, errors)
        )
        for i in range(ROBOTS)
    ]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        raise errors[0]
    q = statistics.quantiles(latencies, n=20)
    return {
        "frames": len(latencies),
        "fps": len(latencies) / wall,
        "latency_p50_ms": statistics.median(latencies),
        "latency_p95_ms": q[18],
        "worker_compute_p50_ms": statistics.median(compute),
    }


def _wait_members(broker: Broker, n: int, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while len(broker.members) < n:
        if time.monotonic() > deadline:
            raise SystemExit(f"only {len(broker.members)} of {n} workers joined the pool")
        time.sleep(0.05)


def run(frames_per_sweep: int = 12) -> dict[str, Any]:
    """Run the benchmark; returns the results dict (see module docstring)."""
    tmp = Path(tempfile.mkdtemp(prefix="offload-bench-"))
    keys = tmp / "keys"
    init_keys(keys)
    db = tmp / "bench.sqlite"
    _teach(db)
    views = _views("kitchen_B", [7.0 + 10 * i for i in range(frames_per_sweep)])
    encoded = {enc: _encode_all(views, enc) for enc in ("jpeg", "bgr8")}
    stop, eps = threading.Event(), []
    broker = Broker("tcp://127.0.0.1:*", "tcp://127.0.0.1:*", keys)
    bt = threading.Thread(
        target=broker.run, args=(stop, lambda f, b: eps.extend([f, b])), daemon=True
    )
    bt.start()
    while len(eps) < 2:
        time.sleep(0.02)
    procs: list[subprocess.Popen[bytes]] = []
    # The machine's load matters: the workers' SIFT competes with everything else.
    results: dict[str, Any] = {
        "width": W,
        "height": H,
        "robots": ROBOTS,
        "frames_per_sweep": frames_per_sweep,
        "cpus": os.cpu_count(),
        "load_avg_1min_before": os.getloadavg()[0],
        "header_bytes": len(
            pack(
                Frame(
                    sweep_id="bench-jpeg-0",
                    seq=11,
                    mode="localise",
                    heading_deg=117.0,
                    width=W,
                    height=H,
                    nbytes=18000,
                )
            )
        ),
        "encodings": {},
    }
    try:
        for n_workers in (1, 2):
            while len(procs) < n_workers:
                procs.append(
                    subprocess.Popen(
                        [
                            sys.executable,
                            "-m",
                            "offload.cli",
                            "serve",
                            "--db",
                            str(db),
                            "--connect",
                            eps[1],
                            "--keys",
                            str(keys),
                            "--log-level",
                            "warning",
                        ],
                        cwd=ROOT,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )
            _wait_members(broker, n_workers)
            for enc, (frames, encode_ms) in encoded.items():
                size = statistics.mean(len(f) for f in frames)
                r = results["encodings"].setdefault(
                    enc,
                    {
                        "bytes_per_frame": size,
                        "encode_ms_per_frame": encode_ms,
                        # 127.0.0.1 hides the link; this is what a robot's Wi-Fi would add.
                        "transfer_ms_at_20_mbit_s": size * 8 / 20e6 * 1e3,
                    },
                )
                r[f"workers_{n_workers}"] = _run(eps[0], keys, tmp / "spool", frames, enc)
    finally:
        stop.set()  # the broker first, so it does not log the workers' exit as a loss
        bt.join(5)
        for p in procs:
            p.terminate()
            p.wait(10)
    results["load_avg_1min_after"] = os.getloadavg()[0]
    return results


def _table(res: dict[str, Any]) -> str:
    head = f"{'encoding':8s} {'bytes/frame':>11s} {'encode ms':>9s} {'20Mb/s ms':>9s} " + " ".join(
        f"{c:>7s}" for c in ("fps 1w", "p50 1w", "p95 1w", "fps 2w", "p50 2w", "p95 2w")
    )
    rows = [head]
    for enc, r in res["encodings"].items():
        one, two = r["workers_1"], r["workers_2"]
        rows.append(
            f"{enc:8s} {r['bytes_per_frame']:11.0f} {r['encode_ms_per_frame']:9.2f} "
            f"{r['transfer_ms_at_20_mbit_s']:9.1f} "
            f"{one['fps']:7.2f} {one['latency_p50_ms']:7.0f} {one['latency_p95_ms']:7.0f} "
            f"{two['fps']:7.2f} {two['latency_p50_ms']:7.0f} {two['latency_p95_ms']:7.0f}"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """CLI entry: run, write JSON, print the table."""
    p = argparse.ArgumentParser(
        prog="python -m bench.offload_bench", description=__doc__.splitlines()[0]
    )
    p.add_argument("--frames", type=int, default=12, help="frames per sweep per robot")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "offload.json")
    args = p.parse_args(argv)
    from offload.logs import configure_logging

    configure_logging("warning")
    res = run(args.frames)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(
        f"offload link, {W}x{H}, {ROBOTS} robots at once, latency in ms (send to decision), "
        f"header {res['header_bytes']} B, load {res['load_avg_1min_before']:.1f} on "
        f"{res['cpus']} cpus"
    )
    print(_table(res))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
