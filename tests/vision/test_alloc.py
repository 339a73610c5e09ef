"""The allocator tuning the worker starts with (vision.alloc)."""

import platform
import subprocess
import sys

import pytest

CHILD = """
import time
import cv2
import numpy as np
from vision.alloc import tune_for_frames
from vision.config import preset
from vision.extract import extract
rng = np.random.default_rng(0)
frame = cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (3, 3), 0)
print(tune_for_frames(), len(extract(frame, preset("default").extract)))
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_the_allocator_is_tuned_and_extraction_is_unchanged():
    """In a fresh process (the tuning is per process): glibc takes both settings, and a
    frame gives the same keypoints as without them."""
    tuned = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True)
    plain = subprocess.run(
        [sys.executable, "-c", CHILD.replace("print(tune_for_frames(), ", "print(None, ")],
        capture_output=True,
        text=True,
    )
    assert tuned.returncode == 0, tuned.stderr
    ok, n = tuned.stdout.split()
    assert "True" == ok
    assert n == plain.stdout.split()[1]
