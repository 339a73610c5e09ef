"""The benchmark modules' --help, as docs/bench.md and docs/world.md tell a lab to run them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("module", ["parallax", "learn_index", "offload_bench", "robot_sweeps"])
def test_help_names_the_command_and_says_whole_sentences(module: str) -> None:
    """Usage names `python -m bench.MODULE` (not its file), and the description ends a
    sentence (learn_index's stopped mid-sentence at its docstring's first line)."""
    run = subprocess.run(
        [sys.executable, "-m", f"bench.{module}", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    usage, description = run.stdout.split("\n\n")[:2]
    assert (0, True, True) == (
        run.returncode,
        usage.startswith(f"usage: python -m bench.{module} "),
        description.rstrip().endswith((".", ")", "`")),
    )
