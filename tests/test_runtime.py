"""Process-wide settings: OpenCV's threads, and the allocator keeping freed frame buffers."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import cv2
import pytest

from service.runtime import set_opencv_threads, set_up_frame_path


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
