"""The allocator tuning the worker starts with, and the memory a model's load frees given
back (vision.alloc)."""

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


# a model's load in small: many small arrays, one in ten kept (as the model's own are), the
# rest freed; the resident memory before and after release_free, in MB
LOAD = """
import numpy as np
from vision.alloc import release_free, tune_for_frames
def rss():
    return int(open("/proc/self/status").read().split("VmRSS:")[1].split()[0]) // 1024
tune_for_frames()
parts = [np.ones(5000, np.float32) for _ in range(40000)]
kept = parts[::10]
del parts
before = rss()
print(release_free(), before, rss())
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_memory_freed_by_a_load_goes_back_to_the_system():
    """800 MB in 20 kB arrays, nine in ten freed: the heap keeps their pages (the tuned
    trim threshold, and the kept tenth between them) until release_free gives them back."""
    out = subprocess.run([sys.executable, "-c", LOAD], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    ok, before, after = out.stdout.split()
    assert "True" == ok
    assert int(before) - int(after) > 400, out.stdout
