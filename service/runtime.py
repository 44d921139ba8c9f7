"""Process-wide settings the frame path runs best with: OpenCV's threads and the allocator.

Set once at a process's start (the service, ``sidestep detect``, the benchmarks), before the
frame path's threads exist.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

import cv2

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Every allocation below this comes from the heap, none from a fresh mapping: glibc's largest
# allowed threshold on a 64-bit system. A 640x480 frame's working arrays are 0.3-1.5 MB.
_MMAP_THRESHOLD_B = 32 << 20
# Free memory at the top of a heap kept for reuse, not returned to the system, up to this.
_TRIM_THRESHOLD_B = 64 << 20


def set_opencv_threads(threads: int) -> None:
    """OpenCV's worker threads for the process: ``threads``, or its default (one per core) for 0
    (OpenCV's own 0 would mean "none": a negative number restores its default)."""
    cv2.setNumThreads(threads if threads > 0 else -1)


def set_up_frame_path(threads: int, *, reuse_memory: bool) -> None:
    """Both settings, as a process that runs the frame path starts: OpenCV's ``threads``
    (``set_opencv_threads``) and, if ``reuse_memory``, the allocator's (``reuse_freed_memory``)."""
    set_opencv_threads(threads)
    if reuse_memory:
        reuse_freed_memory()


@functools.cache
def reuse_freed_memory() -> bool:
    """Have the C allocator keep freed buffers for the next frame (glibc; elsewhere a no-op).

    Each frame allocates and frees the same few dozen arrays of 0.1-1.5 MB. By default glibc
    maps a block that size afresh and unmaps it when freed (or trims it from the heap), so
    every frame touches new pages: about 100-400 page faults a frame, each a zeroed page that
    also evicts the cache. Kept, the same memory serves frame after frame. The process keeps at
    most the frame path's peak use plus ``_TRIM_THRESHOLD_B``. True if the allocator took it.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    took_mmap = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_B) == 1)
    took_trim = bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_B) == 1)
    return took_mmap and took_trim
