"""Process-wide settings: OpenCV's threads, the allocator keeping freed frame buffers, and the
compiler's pages released once the kernels are ready."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import pytest

from service.runtime import (
    _releasable,
    release_compiler_pages,
    set_opencv_threads,
    set_up_frame_path,
)


def test_opencv_threads_follow_the_configuration() -> None:
    """vision.threads sets OpenCV's pool; 0 restores OpenCV's own default."""
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(-1)
        default = cv2.getNumThreads()
        set_opencv_threads(1)
        assert cv2.getNumThreads() == 1
        set_opencv_threads(0)
        assert cv2.getNumThreads() == default
    finally:
        cv2.setNumThreads(before)


def test_the_frame_path_set_up_sets_opencvs_threads() -> None:
    before = cv2.getNumThreads()
    try:
        set_up_frame_path(1, reuse_memory=False)
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(before)


# Four 1 MB arrays made and freed 50 times, as a frame's working arrays are: page faults
# before and after reuse_freed_memory, in a fresh interpreter (the setting is process-wide).
_FAULTS = textwrap.dedent(
    """
    import json, resource
    import numpy as np
    from service.runtime import reuse_freed_memory

    def faults():
        start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(50):
            arrays = [np.ones(1 << 17) for _ in range(4)]
            del arrays
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start

    before = faults()
    took = reuse_freed_memory()
    print(json.dumps({"before": before, "took": took, "after": faults()}))
    """
)


def test_freed_frame_buffers_are_reused_without_page_faults() -> None:
    """Once set, the same buffers serve every round: (almost) no page is touched afresh."""
    done = subprocess.run(
        [sys.executable, "-c", _FAULTS], capture_output=True, text=True, check=True, timeout=60
    )
    out = json.loads(done.stdout)
    if not out["took"]:
        pytest.skip("this C library has no glibc mallopt: the setting is a no-op here")
    pages_per_round = 4 * (1 << 20) // 4096
    # By default every round maps its arrays afresh (glibc 2.36: about 1000 faults a round).
    assert out["before"] > 10 * pages_per_round
    # Kept: only the first round's pages are new.
    assert out["after"] < 2 * pages_per_round


# The compiled kernels prepared in a fresh interpreter (numba's LLVM is process-wide): the
# resident kB of the compiler's library before and after, a kernel's output before the
# release and after it, and a kernel compiled afresh after the release.
_RELEASE = textwrap.dedent(
    """
    import json
    import numba
    import numpy as np
    from service.runtime import _releasable, prepare_kernels, release_compiler_pages
    from service.vision import kernels

    def compiler_kb():
        with open("/proc/self/smaps") as fh:
            return sum(kb for _, _, kb in _releasable(fh.read()))

    def status_kb(key):
        with open("/proc/self/status") as fh:
            return int(fh.read().split(key + ":")[1].split()[0])

    kernels.warm_up()
    image = np.random.default_rng(0).random((40, 48)).astype(np.float32)
    before = kernels.block_tensor(image, 8, 40, 48)
    held_kb, rss_kb = compiler_kb(), status_kb("VmRSS")
    released_mb = prepare_kernels()
    after = kernels.block_tensor(image, 8, 40, 48)
    left_kb, rss_drop_kb = compiler_kb(), rss_kb - status_kb("VmRSS")

    @numba.njit
    def doubled(a):
        return 2.0 * a

    fresh = float(doubled(np.arange(3.0)).sum())
    print(json.dumps({
        "held_kb": held_kb, "left_kb": left_kb, "released_mb": released_mb,
        "rss_drop_kb": rss_drop_kb, "same": bool((before == after).all()),
        "fresh": fresh, "again_mb": release_compiler_pages(),
    }))
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/smaps is Linux's")
def test_the_compilers_pages_are_released_and_the_kernels_still_run() -> None:
    """After the kernels are loaded, the compiler's read-only pages (tens of MB) leave the
    resident set; the kernels give the same output, and numba can still compile (its pages
    fault back in from the file, and can be released again)."""
    done = subprocess.run(
        [sys.executable, "-c", _RELEASE], capture_output=True, text=True, check=True, timeout=120
    )
    out = json.loads(done.stdout)
    assert out["held_kb"] > 20_000  # LLVM's code and data, touched by loading the kernels
    assert out["released_mb"] * 1024 >= 0.9 * out["held_kb"]
    assert out["left_kb"] < 1_000
    assert out["rss_drop_kb"] > 0.8 * out["held_kb"]
    assert out["same"]
    assert out["fresh"] == 6.0
    assert out["again_mb"] > 0.0  # the fresh compile touched them again


def test_only_the_compilers_clean_read_only_mappings_are_releasable() -> None:
    """From smaps: the library's mappings that cannot be written and hold no copied-on-write
    page; not its relocated data (written once, then read-only), not its writable data, not
    other libraries, not a shared mapping."""
    lib = "/venv/site-packages/llvmlite/binding/libllvmlite.so"

    def mapping(span: str, perms: str, path: str, rss: int, anonymous: int) -> str:
        return (
            f"{span} {perms} 00000000 fe:00 123 {path}\nSize: 100 kB\nRss: {rss} kB\n"
            f"Pss: {rss} kB\nAnonymous: {anonymous} kB\nVmFlags: rd\n"
        )

    smaps = "".join(
        [
            mapping("1000-2000", "r--p", lib, 4, 0),
            mapping("2000-5000", "r-xp", lib, 12, 0),
            mapping("5000-6000", "r--p", lib, 4, 4),  # relocated (RELRO)
            mapping("6000-7000", "rw-p", lib, 4, 4),
            mapping("7000-8000", "r-xs", lib, 4, 0),  # shared: not ours to drop
            mapping("8000-9000", "r-xp", lib, 0, 0),  # nothing resident
            mapping("9000-a000", "r-xp", "/usr/lib/libc.so.6", 4, 0),
            mapping("a000-b000", "rw-p", "", 4, 4),  # anonymous memory
        ]
    )
    assert _releasable(smaps) == [(0x1000, 0x2000, 4), (0x2000, 0x5000, 12)]


def test_nothing_is_released_without_proc(tmp_path: Path) -> None:
    assert release_compiler_pages(str(tmp_path / "no-smaps")) == 0.0
