"""OffloadClient in a lab's own program: with structlog routed into `logging` as
docs/offload.md shows, the client's lines leave the program's stdout alone and its
warnings reach logging's handler, by name."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from robotd.stack import free_port

PROGRAM = """
import logging, sys, structlog
structlog.configure(
    processors=[
        structlog.stdlib.add_log_level,
        structlog.processors.KeyValueRenderer(key_order=["event"]),
    ],
    logger_factory=structlog.stdlib.LoggerFactory(),
    wrapper_class=structlog.stdlib.BoundLogger,
)
logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
from offload.client import OffloadClient
from robotd.errors import WorkerUnavailableError
with OffloadClient([sys.argv[1]], sys.argv[2], insecure=True, timeout_s=0.3, retries=1) as c:
    c.start_sweep("s", "localise")
    c.send_frame("s", 0, heading_deg=0.0, odometry=None, jpeg_bytes=bytes(16), width=4,
                 height=4, capture_time=0.0, encoding="gray8")
    try:
        c.end_sweep("s", timeout_s=0.3)
    except WorkerUnavailableError:
        print("unavailable")
"""


def test_the_clients_lines_go_to_logging_not_stdout(tmp_path: Path) -> None:
    """No worker at the endpoint: stdout holds only the program's own line; stderr has
    the client's reconnect warning under offload.client."""
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            textwrap.dedent(PROGRAM),
            f"tcp://127.0.0.1:{free_port()}",
            str(tmp_path / "spool"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert ("unavailable\n", True, False) == (
        r.stdout,
        "offload.client WARNING event='reconnect'" in r.stderr,
        "sweep_start" in r.stderr,  # info, below logging's WARNING
    ), r.stdout + r.stderr
