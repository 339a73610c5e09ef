"""`python -m hal.world.build_demo` where scikit-image, its build-time source of photographs,
is not installed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# sys.modules[name] = None makes `import name` raise ImportError, as a venv without it does
_WITHOUT_SKIMAGE = (
    "import sys; sys.modules['skimage'] = None; sys.modules['skimage.data'] = None; "
    "from hal.world.build_demo import main; sys.exit(main(sys.argv[1:]))"
)


def test_without_scikit_image_it_says_what_to_install_and_writes_nothing(tmp_path: Path) -> None:
    """Exit 2 with one line naming scikit-image and how to install it, no traceback, and
    no half-built world at --out."""
    out = tmp_path / "demo"
    run = subprocess.run(
        [sys.executable, "-c", _WITHOUT_SKIMAGE, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    said = run.stderr.strip().splitlines()
    assert (2, 1, False) == (run.returncode, len(said), out.exists())
    assert "needs scikit-image 0.26" in said[0] and "pip install" in said[0]
