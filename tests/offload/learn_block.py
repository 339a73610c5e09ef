"""How long a big learn's `end` keeps another robot waiting (a measurement, not a test).

    .venv/bin/python -m tests.offload.learn_block [FRAMES]

A real worker on loopback (a thread of this process, insecure) holding the demo world's
kitchen/A and office/A; robot L sends a learn of bedroom/A, FRAMES views (default 360, a
frame a degree), then its `end`; robot Q meanwhile sends localise frames of kitchen/B one at
a time, each after the last was answered. Prints how long the end took and Q's reply
latency while it ran (and before it, for comparison).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import zmq

from offload.codec import encode, pack
from offload.protocol import End, Frame
from tests.offload.conftest import H, W, dealer, render, thread_worker


def _frame(sweep: str, seq: int, h: float, jpeg: bytes, **kw: object) -> list[bytes]:
    f = Frame(sweep_id=sweep, seq=seq, heading_deg=h, width=W, height=H, nbytes=len(jpeg), **kw)  # type: ignore[arg-type]
    return encode(f, jpeg)


def _ask(s: zmq.Socket, parts: list[bytes], timeout_s: float = 120) -> dict:
    s.send_multipart(parts)
    if not s.poll(int(timeout_s * 1000)):
        raise TimeoutError("no reply")
    return dict(msgpack.unpackb(s.recv_multipart()[0]))


def main(n: int = 360) -> None:
    from vision.config import preset
    from vision.database import KeypointDB

    tmp = Path(tempfile.mkdtemp())
    try:
        db = tmp / "db.sqlite"
        with KeypointDB(db) as kdb:
            for place in ("kitchen", "office"):
                kdb.add_visit(
                    place, "A", render(f"{place}_A", list(range(0, 360, 10))), preset("default")
                )
        learn = render("bedroom_A", [i * 360 / n for i in range(n)])
        query = render("kitchen_B", [7.0 + 10 * i for i in range(36)])
        with thread_worker(db) as ep, dealer(ep) as lsock:
            for seq, (h, jpeg) in enumerate(learn):
                r = _ask(lsock, _frame("L", seq, h, jpeg, mode="learn", place="bedroom", visit="A"))
                assert r["kind"] == "stored", r
            lat: list[tuple[float, float]] = []  # (sent at, latency s)
            ending = threading.Event()
            done = threading.Event()

            def localise() -> None:
                with dealer(ep) as q:
                    seq = 0
                    while not done.is_set():
                        h, jpeg = query[seq % len(query)]
                        t0 = time.monotonic()
                        r = _ask(q, _frame(f"Q{seq // 36}", seq % 36, h, jpeg, mode="localise"))
                        assert r["kind"] == "decision", r
                        lat.append((t0, time.monotonic() - t0))
                        seq += 1
                        if seq % 36 == 0:
                            _ask(q, [pack(End(sweep_id=f"Q{seq // 36 - 1}", frame_count=36))])
                        if seq == 5:
                            ending.set()

            t = threading.Thread(target=localise)
            t.start()
            ending.wait(60)
            t_end = time.monotonic()
            r = _ask(lsock, [pack(End(sweep_id="L", frame_count=n))])
            t_final = time.monotonic()
            time.sleep(0.5)
            done.set()
            t.join(60)
        assert r["kind"] == "final", r
        before = [x for s, x in lat if s < t_end]
        during = [x for s, x in lat if t_end <= s < t_final] + [
            x for s, x in lat if s < t_end < s + x
        ]
        print(f"learn of {n} frames: end took {t_final - t_end:.2f} s")
        print(f"other robot before the end: {len(before)} replies, max {max(before):.3f} s")
        print(
            f"other robot during the end: {len(during)} replies, "
            f"max {max(during):.3f} s, all {sorted(round(x, 3) for x in during)}"
        )
    finally:
        shutil.rmtree(tmp)


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
