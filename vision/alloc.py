"""The C allocator tuned for SIFT's per-frame buffers (glibc only).

Why: OpenCV's SIFT allocates and frees its scale-space images (several MB) for every frame.
glibc serves an allocation above its mmap threshold (128 kB at start) with a fresh mmap,
and gives the heap's free top back to the system above its trim threshold (128 kB), so
every frame faults its buffers in again. Raising both keeps them in the heap: extraction
of ZInD's 320x240 frames took 19-21 -> 12 ms a frame (36 frames, a fresh process), at the
same peak memory (83 MB). glibc raises its mmap threshold by itself once it frees a large
mmapped block, which a faiss index build does: a worker that had built an HNSW graph
extracted at 12 ms, one that had not (the thesis model) at 19-21.

A model's load is the other way round: it reads every set's keypoints into many small
arrays, joins them and frees them, and the holes they leave in the heap stay the process's
(165 MB of a worker's 818 MB at 488,000 rows). `release_free` gives them back once a model
is built.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from typing import Any

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 2**20  # above a 640x480 frame's largest scale-space image
TRIM_THRESHOLD = 128 * 2**20  # at most this much freed memory is kept from the system


def _libc(function: str) -> Any:
    """The C library's `function`, or None where it has none (macOS, musl)."""
    name = ctypes.util.find_library("c")
    return None if name is None else getattr(ctypes.CDLL(name), function, None)


def tune_for_frames() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; False where the C library
    has no mallopt (macOS, musl), which changes nothing."""
    mallopt = _libc("mallopt")
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )


def release_free() -> bool:
    """Give the heap's free pages back to the system (glibc's malloc_trim, a few ms after a
    model's load); False where the C library has none, which changes nothing."""
    trim = _libc("malloc_trim")
    if trim is None:
        return False
    trim(ctypes.c_size_t(0))  # its answer, whether there was any, is not needed
    return True
