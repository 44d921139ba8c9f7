"""Process-wide settings the frame path runs best with: OpenCV's threads and the allocator;
and, once the compiled kernels are ready, the compiler's memory handed back.

Set once at a process's start (the service, ``sidestep detect``, the benchmarks), before the
frame path's threads exist.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

import cv2

from service.vision import kernels

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Every allocation below this comes from the heap, none from a fresh mapping: glibc's largest
# allowed threshold on a 64-bit system. A 640x480 frame's working arrays are 0.3-1.5 MB.
_MMAP_THRESHOLD_B = 32 << 20
# Free memory at the top of a heap kept for reuse, not returned to the system, up to this.
_TRIM_THRESHOLD_B = 64 << 20
_MADV_DONTNEED = 4  # sys/mman.h (Linux)
_COMPILER_LIBRARY = "libllvmlite"  # LLVM, as numba's llvmlite ships it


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


def prepare_kernels() -> float:
    """Compile or load the kernels (``kernels.warm_up``) with the least memory; the MB of the
    compiler's pages released (``release_compiler_pages``).

    Importing numba initialises LLVM (about 40 MB of its library touched once, never again);
    the first kernel loaded sets up its code generator and linker (about 50 MB more), each later
    one a little. Released before and after, the process's peak is ~25 MB lower than released
    after alone, and its resident set ~70 MB lower than released never."""
    released = release_compiler_pages()
    kernels.warm_up()
    return released + release_compiler_pages()


def release_compiler_pages(smaps: str = "/proc/self/smaps") -> float:
    """Drop from this process's resident set the pages of LLVM's code and read-only data (the
    compiler numba runs, in llvmlite's library), once the kernels are compiled or loaded
    (``kernels.warm_up``); the MB released (0 where there is no /proc or nothing to release).

    Compiling or loading the kernels runs a good part of LLVM: about 70 MB of its library's
    pages stay mapped in the process, which a running frame path never touches again (the
    kernels are machine code by then). Only mappings of the library that cannot be written and
    hold no page copied on write (smaps' ``Anonymous: 0``) are released, with MADV_DONTNEED: the
    pages stay in the page cache, and if LLVM ever runs again (a kernel compiled for new
    argument types) they fault back in from the file as they were. The relocated data is left
    alone (released, it would revert to the file's content).
    """
    try:
        with open(smaps, encoding="utf-8") as fh:
            text = fh.read()
    except OSError:
        return 0.0
    ranges = _releasable(text)
    if not ranges:
        return 0.0
    libc = ctypes.CDLL(None, use_errno=True)
    madvise = libc.madvise
    madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    madvise.restype = ctypes.c_int
    released_kb = 0
    for start, end, rss_kb in ranges:
        if madvise(start, end - start, _MADV_DONTNEED) == 0:
            released_kb += rss_kb
    return released_kb / 1024.0


def _releasable(smaps_text: str) -> list[tuple[int, int, int]]:
    """(start, end, resident kB) of the compiler library's mappings in ``smaps_text`` that are
    private, not writable and without a page copied on write."""
    found: list[tuple[int, int, int]] = []
    current: dict[str, int] | None = None

    def close() -> None:
        if current is not None and current.get("Anonymous", 1) == 0 and current["rss"] > 0:
            found.append((current["start"], current["end"], current["rss"]))

    for line in smaps_text.splitlines():
        parts = line.split()
        if len(parts) >= 5 and "-" in parts[0] and ":" in parts[3]:  # a mapping's header
            close()
            current = None
            path = parts[5] if len(parts) > 5 else ""
            perms = parts[1]
            name = os.path.basename(path)
            if name.startswith(_COMPILER_LIBRARY) and "w" not in perms and perms.endswith("p"):
                lo, hi = (int(v, 16) for v in parts[0].split("-"))
                current = {"start": lo, "end": hi, "rss": 0}
        elif current is not None and parts and parts[0] in ("Rss:", "Anonymous:"):
            current["rss" if parts[0] == "Rss:" else "Anonymous"] = int(parts[1])
    close()
    return found
