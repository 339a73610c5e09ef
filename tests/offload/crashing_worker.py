"""A real worker process (`offload serve --bind` minus the CLI) that dies, as a segfault in
the vision code would, each time it has worked out its answer to frame CRASH_SEQ of a sweep
it holds: `python -m tests.offload.crashing_worker DB bind|connect ENDPOINT CRASH_SEQ` (bind:
as `offload serve --bind`; connect: a pool worker, as `offload serve --connect`, beating
every 0.2 s). Tests restart it as systemd would (Restart=always) and watch what the robot's
client does."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from offload.codec import decode
from offload.pool_worker import serve_connect
from offload.protocol import DecisionMsg, Stored
from offload.transport import serve_bind
from offload.worker import Worker


class CrashingWorker(Worker):
    crash_seq = -1

    def handle(self, parts: Sequence[bytes], peer: str = "", route: Any = None) -> bytes | None:
        reply = super().handle(parts, peer, route)
        if reply is not None:
            msg, _ = decode([reply])
            if isinstance(msg, DecisionMsg | Stored) and msg.seq == self.crash_seq:
                os._exit(70)  # before the answer goes out, as a crash in the vision code
        return reply


def main() -> None:
    db, mode, endpoint, seq = sys.argv[1:5]
    CrashingWorker.crash_seq = int(seq)
    worker = CrashingWorker(Path(db))
    if mode == "connect":
        serve_connect(worker, endpoint, insecure=True, heartbeat_s=0.2)
    else:
        serve_bind(worker, endpoint, insecure=True)


if __name__ == "__main__":
    main()
