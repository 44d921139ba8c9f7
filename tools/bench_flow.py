"""Speed and accuracy of our block flow against OpenCV's DIS and Farneback flows, one thread.

    python -m tools.bench_flow [--json] [--seeds N] [--pairs N] [--repeats R]
                               [--resolutions 640x480,320x240] [--middlebury DIR]

Frame pairs: the synthetic ground-truth suite (``service.sim.suite.flow_pair``) over every
ego-motion and scene with ``--seeds`` seeds, at each resolution, plus the real Middlebury
Dimetrodon pair (``--middlebury``, default ../shared/data/middlebury_dimetrodon; skipped with a
note on stderr when the folder is absent).

Cost: wall time of one method on one frame pair, from grey uint8 frames to its flow.
- ``block``: our prefilter of ONE frame plus ``block_flow``: the per-frame cost in streaming,
  where the previous frame's prefilter output is cached from the frame before. Defaults of
  PrefilterConfig and FlowConfig; no prior and no global-motion prediction (the first pair of
  a stream, the search on its own).
- ``dis_ultrafast``, ``dis_fast``: OpenCV DIS with those presets; ``farneback``: OpenCV
  Farneback with typical parameters (pyramid 0.5 x 3 levels, window 15, 3 iterations, poly 5/1.2).
Every method runs on every pair once per repeat, methods interleaved in a rotating order so that
load from other processes falls on all alike; ``ms`` is, per pair, the median over repeats
(robust to a busy machine's stalls), averaged over the pairs. Compare methods as ratios within
one run, not across runs.

Accuracy: endpoint error at OUR block centres (px of the input frame), mean over all centres of
all pairs, ignoring centres whose ground truth is unknown (any unknown pixel among the four that
bilinear sampling uses). The dense flows and the ground truth are sampled bilinearly at the
centres. The suite's ground truth is anchored at the current frame, as our vectors are (a block
at x in the current frame was at x - (u, v) in the previous one); the dense methods are run
current -> previous and negated to be anchored there too. Middlebury's ground truth is anchored
at frame10 (frame10 -> frame11), so there everything is: ours as block_flow(prev=frame11,
cur=frame10) negated, the dense methods as calc(frame10, frame11).

``--json`` prints ``{"resolution": {"640x480": {"block": {"ms": .., "epe": ..},
"dis_ultrafast": {..}, "dis_fast": {..}, "farneback": {..}}, "320x240": {..}},
"middlebury": {<the same four method keys>}}``; "middlebury" is present only when the pair was
found (at its own size, 584x388).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.config import FlowConfig, PrefilterConfig
from service.runtime import set_up_frame_path
from service.sim.suite import EGO_MOTIONS, SCENES, flow_pair
from service.vision.blockflow import block_centers, block_flow
from service.vision.prefilter import prefilter, working_shape

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]
METHODS = ("block", "dis_ultrafast", "dis_fast", "farneback")
DEFAULT_MIDDLEBURY = Path(__file__).resolve().parents[2] / "shared/data/middlebury_dimetrodon"
_UNKNOWN_FLO = 1e9  # .flo: |u| or |v| above this is unknown


@dataclass(frozen=True, slots=True)
class Pair:
    """Two grey frames, ground truth and where to sample it, ready for every method.

    ``first``/``second`` are in the order the anchoring needs: the flow is wanted at ``first``'s
    pixels (the suite's current frame; Middlebury's frame10), as first -> second displacement
    (what the dense methods' calc(first, second) gives).
    """

    label: str  # ego-motion, or "middlebury"
    first: U8
    second: U8
    truth: F32  # (rows, cols, 2) at the block centres: first -> second, NaN unknown
    cx: F32  # (rows, cols) block centres in input px
    cy: F32


# A method turns a pair and the cached prefilter of its second frame into its wall time (s) and
# the (rows, cols, 2) first -> second flow in input px at the block centres. Only the flow
# computation is timed, not the sampling at the centres.
Runner = Callable[[Pair, F32], tuple[float, F32]]


def _centres(height: int, width: int, pre: PrefilterConfig, flow: FlowConfig) -> tuple[F32, F32]:
    """Our block centres in input px (the pipeline's working-to-input mapping)."""
    scale = 2**pre.pyramid_level
    hs, ws = working_shape(height, width, pre)
    xs, ys = block_centers(hs, ws, flow.block_px)
    xi = np.minimum((xs + 0.5) * scale - 0.5, width - 1)
    yi = np.minimum((ys + 0.5) * scale - 0.5, height - 1)
    gx, gy = np.meshgrid(xi, yi)
    return gx.astype(np.float32), gy.astype(np.float32)


def sample(field: F32, cx: F32, cy: F32) -> F32:
    """Bilinear samples of an (H, W, 2) field at (cx, cy); NaN where any neighbour is NaN."""
    h, w = field.shape[:2]
    x = np.clip(cx, 0.0, w - 1.0)
    y = np.clip(cy, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.intp), w - 2) if w > 1 else np.zeros_like(x, np.intp)
    y0 = np.minimum(np.floor(y).astype(np.intp), h - 2) if h > 1 else np.zeros_like(y, np.intp)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    top = field[y0, x0] * (1 - fx) + field[y0, x1] * fx
    bottom = field[y1, x0] * (1 - fx) + field[y1, x1] * fx
    return np.asarray(top * (1 - fy) + bottom * fy, np.float32)


def _gray(bgr: U8) -> U8:
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), np.uint8)


def make_runners(pre: PrefilterConfig, flow: FlowConfig) -> dict[str, Runner]:
    """The four methods; each samples its own output at the pair's block centres."""

    def block(pair: Pair, second_pre: F32) -> tuple[float, F32]:
        t0 = time.perf_counter()
        cur = prefilter(pair.first, pre, None).image
        bf = block_flow(second_pre, cur, flow)
        elapsed = time.perf_counter() - t0
        # Ours says where first's blocks were in second, as first - second: negated.
        scale = float(2**pre.pyramid_level)
        return elapsed, np.stack([bf.u, bf.v], axis=-1) * np.float32(-scale)

    def dense(make: Callable[[], Any]) -> Runner:
        engine = make()

        def run(pair: Pair, _second_pre: F32) -> tuple[float, F32]:
            t0 = time.perf_counter()
            f = engine(pair.first, pair.second)
            elapsed = time.perf_counter() - t0
            return elapsed, sample(np.asarray(f, np.float32), pair.cx, pair.cy)

        return run

    def dis(preset: int) -> Callable[[], Any]:
        def make() -> Any:
            d = cv2.DISOpticalFlow_create(preset)  # type: ignore[attr-defined]  # not in the stubs
            return lambda a, b: d.calc(a, b, None)

        return make

    def farneback() -> Any:
        return lambda a, b: cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 15, 3, 5, 1.2, 0)

    return {
        "block": block,
        "dis_ultrafast": dense(dis(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)),
        "dis_fast": dense(dis(cv2.DISOPTICAL_FLOW_PRESET_FAST)),
        "farneback": dense(farneback),
    }


def suite_pairs(
    width: int,
    height: int,
    seeds: int,
    limit: int | None,
    *,
    pre: PrefilterConfig,
    flow: FlowConfig,
) -> list[Pair]:
    """The synthetic suite at one resolution: every ego-motion x scene per seed."""
    cx, cy = _centres(height, width, pre, flow)
    pairs: list[Pair] = []
    for seed in range(seeds):
        for ego in EGO_MOTIONS:
            for scene in SCENES:
                if limit is not None and len(pairs) >= limit:
                    return pairs
                prev, cur, truth = flow_pair(seed, width, height, ego, scene)
                # The truth says cur - prev anchored at cur: negated, it is first -> second.
                gt = -sample(truth, cx, cy)
                pairs.append(Pair(ego, _gray(cur), _gray(prev), gt, cx, cy))
    return pairs


def middlebury_pair(folder: Path, pre: PrefilterConfig, flow: FlowConfig) -> Pair | None:
    """Dimetrodon frame10/frame11 with its ground truth, or None when the folder is absent."""
    paths = [folder / name for name in ("frame10.png", "frame11.png", "flow10.flo")]
    if not all(p.is_file() for p in paths):
        return None
    frames = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths[:2]]
    truth = np.asarray(cv2.readOpticalFlow(str(paths[2])), np.float32)
    if frames[0] is None or frames[1] is None or truth.ndim != 3:
        raise ValueError(f"bench_flow: could not read the Middlebury pair in {folder}")
    f10, f11 = (np.asarray(f, np.uint8) for f in frames)
    truth = np.where((np.abs(truth) > _UNKNOWN_FLO).any(axis=-1, keepdims=True), np.nan, truth)
    h, w = f10.shape
    cx, cy = _centres(h, w, pre, flow)
    return Pair("middlebury", f10, f11, sample(truth.astype(np.float32), cx, cy), cx, cy)


@dataclass(frozen=True, slots=True)
class Result:
    ms: float
    epe: float
    epe_by_label: dict[str, float]


def run_pairs(
    pairs: Sequence[Pair], runners: dict[str, Runner], repeats: int, pre: PrefilterConfig
) -> dict[str, Result]:
    """Time (interleaved; per pair the median over repeats, then the mean over pairs) and
    score every method."""
    cached = [prefilter(p.second, pre, None).image for p in pairs]
    names = list(runners)
    for name in names:  # warm up: allocations, memoised grids, OpenCV's first-call costs
        runners[name](pairs[0], cached[0])
    times = {name: np.zeros((len(pairs), repeats)) for name in names}
    errors: dict[str, list[F32]] = {name: [] for name in names}
    for r in range(repeats):
        for i, (pair, second_pre) in enumerate(zip(pairs, cached, strict=True)):
            k = (r + i) % len(names)
            for name in names[k:] + names[:k]:
                elapsed, out = runners[name](pair, second_pre)
                times[name][i, r] = elapsed
                if r == 0:
                    errors[name].append(np.hypot(*np.moveaxis(out - pair.truth, -1, 0)))
    results = {}
    for name in names:
        labels: dict[str, list[F32]] = {}
        for pair, err in zip(pairs, errors[name], strict=True):
            labels.setdefault(pair.label, []).append(err)
        results[name] = Result(
            ms=1e3 * float(np.median(times[name], axis=1).mean()),
            epe=_mean_known(errors[name]),
            epe_by_label={k: _mean_known(v) for k, v in labels.items()},
        )
    return results


def _mean_known(errs: Sequence[F32]) -> float:
    flat = np.concatenate([e.ravel() for e in errs])
    known = flat[np.isfinite(flat)]
    return float(known.mean()) if known.size else float("nan")


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be WIDTHxHEIGHT, got {text!r}") from None
    if w < 32 or h < 32:
        raise argparse.ArgumentTypeError(f"resolution {text} is too small (32x32 at least)")
    return w, h


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.bench_flow", description=__doc__.split("\n")[0]
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--seeds", type=int, default=3, help="seeds per ego-motion x scene (3)")
    p.add_argument(
        "--pairs", type=int, default=None, help="at most this many suite pairs per resolution"
    )
    p.add_argument("--repeats", type=int, default=7, help="timed passes over all pairs (7)")
    p.add_argument(
        "--resolutions",
        type=lambda s: [_resolution(t) for t in s.split(",")],
        default=[(640, 480), (320, 240)],
        help="comma-separated WIDTHxHEIGHT list (640x480,320x240)",
    )
    p.add_argument(
        "--middlebury",
        type=Path,
        default=DEFAULT_MIDDLEBURY,
        help="folder with frame10.png, frame11.png, flow10.flo",
    )
    return p


def _table(title: str, results: dict[str, Result]) -> str:
    labels = list(next(iter(results.values())).epe_by_label)
    show = labels if len(labels) > 1 else []
    head = f"{'method':<14}{'ms':>8}{'x DIS-UF':>10}{'EPE px':>9}" + "".join(
        f"{lab[:9]:>10}" for lab in show
    )
    ref = results["dis_ultrafast"].ms
    lines = [title, head, "-" * len(head)]
    for name, res in results.items():
        lines.append(
            f"{name:<14}{res.ms:>8.2f}{res.ms / ref:>10.2f}{res.epe:>9.3f}"
            + "".join(f"{res.epe_by_label[lab]:>10.3f}" for lab in show)
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.seeds < 1 or args.repeats < 1 or (args.pairs is not None and args.pairs < 1):
        print("bench_flow: --seeds, --pairs and --repeats must be >= 1", file=sys.stderr)
        return 2
    # As the service runs; OpenCV's own buffers are kept for reuse too.
    set_up_frame_path(1, reuse_memory=True)
    pre, flow = PrefilterConfig(), FlowConfig()
    runners = make_runners(pre, flow)
    out: dict[str, Any] = {"resolution": {}}
    tables = []
    for w, h in args.resolutions:
        pairs = suite_pairs(w, h, args.seeds, args.pairs, pre=pre, flow=flow)
        res = run_pairs(pairs, runners, args.repeats, pre)
        out["resolution"][f"{w}x{h}"] = {k: {"ms": r.ms, "epe": r.epe} for k, r in res.items()}
        tables.append(_table(f"suite {w}x{h}, {len(pairs)} pairs, EPE by ego-motion:", res))
    mb = middlebury_pair(args.middlebury, pre, flow)
    if mb is None:
        print(f"bench_flow: no Middlebury pair in {args.middlebury}: skipped", file=sys.stderr)
    else:
        res = run_pairs([mb], runners, args.repeats, pre)
        out["middlebury"] = {k: {"ms": r.ms, "epe": r.epe} for k, r in res.items()}
        h, w = mb.first.shape
        tables.append(_table(f"middlebury Dimetrodon {w}x{h} (anchored at frame10):", res))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"one thread, median of {args.repeats} repeats; EPE at block centres, input px")
        print("\n\n".join(tables))
    return 0


if __name__ == "__main__":
    sys.exit(main())
