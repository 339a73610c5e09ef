"""`make bench-real` (python -m bench.run --real) where no ZInD tour is found."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_real_without_zind_is_refused_once_not_also_skipped(tmp_path: Path) -> None:
    """Exit 2 with the refusal alone: not also `skipping the ZInD benchmarks`, which
    said the run would go on without them."""
    run = subprocess.run(
        [sys.executable, "-m", "bench.run", "--real"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, "PLACEREC_ZIND": str(tmp_path)},
    )
    said = f"python -m bench.run: error: --real: no ZInD tour in {tmp_path} (set PLACEREC_ZIND)"
    assert (2, "", said) == (run.returncode, run.stdout, run.stderr.strip().splitlines()[-1])
