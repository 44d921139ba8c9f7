"""What a frame costs the flow step after the core was idle, against back to back.

    python -m tools.bench_wake [--json] [--frames N] [--gap-ms G] [--rounds R]

The service is idle between frames (at 30 FPS its stages work a third of the time). On some
machines a core that went idle comes back slower: its caches were used by others (a virtual
machine's vCPU is descheduled, a phone-class core drops its clock or enters a deep idle state),
and the first milliseconds of work pay for it. This times ``FlowEstimator.step`` (one thread,
``time.thread_time``) on the same synthetic frames three ways, alternating, ``--rounds`` times:

- ``back_to_back``: one frame after the other;
- ``sleep``: ``--gap-ms`` of sleep after each frame (the core may go idle, as in the service);
- ``spin``: ``--gap-ms`` of busy waiting after each frame (the core stays busy; same pacing).

``sleep`` well above the other two says the machine, not the code, makes the service's
per-frame cost (compare ``tools.bench_service``'s ``stage_cpu_ms``). ``--json`` prints
``{"frames", "gap_ms", "rounds", "ms": {"back_to_back": [..], "sleep": [..], "spin": [..]},
"median_ms": {...}}``: per round, the median CPU ms a frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import VisionConfig
from service.runtime import prepare_kernels, set_up_frame_path
from service.sim.suite import SequenceSpec, render_sequence
from service.vision.pipeline import FlowEstimator

MODES = ("back_to_back", "sleep", "spin")


def frames(n: int) -> list[NDArray[np.uint8]]:
    """``n`` frames of a synthetic pan over ground, 640x480."""
    spec = SequenceSpec(seed=3, ego_motion="pan", scene="ground", n_frames=n)
    return [f.image for f in render_sequence(spec)]


def _pause(mode: str, gap_s: float) -> None:
    if mode == "sleep":
        time.sleep(gap_s)
    elif mode == "spin":
        end = time.perf_counter() + gap_s
        while time.perf_counter() < end:
            pass


def time_mode(
    images: Sequence[NDArray[np.uint8]], mode: str, gap_s: float, cfg: VisionConfig
) -> float:
    """Median CPU ms a frame of the flow step over ``images`` (the first two not counted: the
    first frame has no pair), pausing after each as ``mode`` says."""
    est = FlowEstimator(cfg)
    cpu: list[float] = []
    for i, image in enumerate(images):
        t0 = time.thread_time()
        est.step(image, i, i / 30.0)
        cpu.append(time.thread_time() - t0)
        _pause(mode, gap_s)
    return float(np.median(cpu[2:])) * 1e3


def bench(
    args: argparse.Namespace, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    set_up_frame_path(1, reuse_memory=True)
    prepare_kernels()
    cfg = VisionConfig()
    images = frames(args.frames)
    ms: dict[str, list[float]] = {m: [] for m in MODES}
    for r in range(args.rounds):
        order = MODES if r % 2 == 0 else MODES[::-1]  # alternate: the machine drifts
        for mode in order:
            ms[mode].append(round(time_mode(images, mode, args.gap_ms / 1e3, cfg), 3))
            if progress is not None:
                progress(f"round {r + 1}/{args.rounds} {mode}: {ms[mode][-1]} ms")
    return {
        "frames": args.frames,
        "gap_ms": args.gap_ms,
        "rounds": args.rounds,
        "ms": ms,
        "median_ms": {m: round(float(np.median(v)), 3) for m, v in ms.items()},
    }


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.bench_wake", description=__doc__.split("\n")[0]
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--frames", type=int, default=60, help="synthetic frames per pass (>= 3)")
    p.add_argument("--gap-ms", type=float, default=25.0, help="pause after each frame (> 0)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (>= 1)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    for name, value, ok, rule in (
        ("--frames", args.frames, args.frames >= 3, ">= 3"),
        ("--gap-ms", args.gap_ms, args.gap_ms > 0, "> 0"),
        ("--rounds", args.rounds, args.rounds >= 1, ">= 1"),
    ):
        if not ok:
            print(f"bench_wake: {name} must be {rule}, got {value:g}", file=sys.stderr)
            return 2
    cv2.setNumThreads(1)
    show = None if args.json else (lambda line: print(line, file=sys.stderr))
    result = bench(args, show)
    if args.json:
        print(json.dumps(result))
    else:
        med = result["median_ms"]
        print(
            f"flow step, CPU ms a frame (median of {args.rounds} rounds of {args.frames} frames, "
            f"{args.gap_ms:g} ms pause): back to back {med['back_to_back']}, after a sleep "
            f"{med['sleep']}, after a busy wait {med['spin']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
