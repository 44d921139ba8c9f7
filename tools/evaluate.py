"""Detection performance of the full vision pipeline on ground truth.

    python -m tools.evaluate [--json] [--plot DIR] [--suite synthetic|real] [--sequences N]
                             [--per-sequence]

Synthetic suite (service.sim.suite): frame-level detection probability for objects of >= 4 px
from their 5th visible frame, per-object detection rate (detected in at least half of its
counted frames), false alarms per frame, pipeline ms/frame and FPS on one thread, broken down by
ego-motion. Real suite (../shared/data/svanstrom_visible): the same on real clips, counting a
labelled target only in frames where it moves at least 1 px/frame relative to the background,
as estimated from the frames by OpenCV's DIS flow (not by our detector). A frame past the end
of its clip's labels (V_BIRD_015 decodes 329 frames, its label file covers 307) is not scored
at all: what is reported there is neither a detection nor a false alarm (``unlabelled_frames``).

Reported objects are confirmed tracks detected in the frame. A reported object matches a truth
box when their boxes overlap after growing the truth box by ``MATCH_MARGIN_PX``; any reported
object that matches no truth is a false alarm. The JSON also breaks the figures down by
sequence (``by_sequence``), and every group's ``misses`` says why its counted frames that were
not reported were missed: "unconfirmed" (a detection of the frame covered the object, but no
confirmed track reported it), "undetected" (nothing did) or "no_ego" (nothing did, and the
ego-motion was not fitted); the table shows them as u/d/e. ``--plot DIR`` writes the ROC over
K (eq. 4's threshold) and annotated frames as in the paper's Fig. 3 (a red box and a green
centre per reported object, the truth in thin yellow): every 30th frame, and frames with a
false alarm or a missed object, so that false alarms can be looked at before anything is tuned
away.

The pipeline's time is that of its steps alone over frames rendered (or decoded)
``AHEAD_FRAMES`` at a time before them, not each step after its own frame's rendering, which
pushed the pipeline's own state out of the caches: the pipeline's cost on a stream of frames
(with ``--plot`` the K sweep's perceivers still run between the timed steps). The service,
which waits for each camera frame, pays more a frame after the core's idle time
(``tools.bench_wake``); its own cost is ``tools.bench_service``'s to measure.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import sys
import time
from collections import defaultdict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from service.config import Config, DetectConfig, VisionConfig, load_config
from service.decision.geometry import CameraModel
from service.messages import Tracks
from service.runtime import set_up_frame_path
from service.vision.pipeline import FlowEstimator, Perceiver, Perception

MATCH_MARGIN_PX = 8
MIN_SIZE_PX = 4.0
FROM_VISIBLE_FRAME = 5  # count an object from its 5th visible frame
MIN_RELATIVE_PX_PER_FRAME = 1.0
AHEAD_FRAMES = 30  # frames rendered or decoded before the pipeline's timed steps run over them
DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REAL_DIR = DATA_DIR / "svanstrom_visible"
K_SWEEP = (2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)
SAMPLES_PER_SEQUENCE = 3  # of each kind (frame, false_alarm, miss), with --plot
MAX_SAMPLE_FILES = 40  # of each kind in all
MISS_KINDS = ("unconfirmed", "undetected", "no_ego")  # why a counted truth was not reported

Box = tuple[float, float, float, float]
_T = TypeVar("_T")


@dataclass(frozen=True, slots=True)
class TruthObject:
    """One labelled object in one frame, and whether it counts for detection probability."""

    object_id: str
    bbox: Box
    counted: bool


@dataclass(frozen=True, slots=True)
class EvalFrame:
    image: NDArray[np.uint8]
    # None: the frame has no label at all (a clip decoding to more frames than its label file
    # has rows): whatever is reported there is neither a detection nor a false alarm.
    truths: tuple[TruthObject, ...] | None


@dataclass(frozen=True, slots=True)
class EvalSequence:
    name: str
    group: str  # ego-motion (synthetic) or target class (real)
    fps: float
    frames: Iterable[EvalFrame]
    camera: CameraModel | None = None  # the intrinsics, where known (the synthetic suite)


@dataclass
class Tally:
    """Counts for one group of sequences."""

    frames: int = 0
    counted: int = 0
    detected: int = 0
    false_alarms: int = 0
    unlabelled: int = 0  # frames without a label, not scored
    per_object: dict[str, list[int]] = field(default_factory=lambda: defaultdict(lambda: [0, 0]))
    # Counted truths not reported, by why (MISS_KINDS), where the frame's perception was given.
    misses: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MISS_KINDS, 0))
    # Reported tracks by the cue of their detection this frame, where the perception was given.
    cues: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def add(self, other: Tally) -> None:
        self.frames += other.frames
        self.counted += other.counted
        self.detected += other.detected
        self.false_alarms += other.false_alarms
        self.unlabelled += other.unlabelled
        for key, (n, d) in other.per_object.items():
            self.per_object[key][0] += n
            self.per_object[key][1] += d
        for kind, n in other.misses.items():
            self.misses[kind] += n
        for cue, n in other.cues.items():
            self.cues[cue] += n

    def summary(self) -> dict[str, Any]:
        objects = [d / n for n, d in self.per_object.values() if n > 0]
        return {
            "pd_frame": self.detected / self.counted if self.counted else None,
            "pd_object": sum(r >= 0.5 for r in objects) / len(objects) if objects else None,
            "fa_per_frame": self.false_alarms / self.frames if self.frames else 0.0,
            "frames": self.frames,
            "counted": self.counted,
            "objects": len(objects),
            "false_alarms": self.false_alarms,
            "unlabelled_frames": self.unlabelled,
            "misses": dict(self.misses),
            "reported_by_cue": dict(sorted(self.cues.items())),
        }


def _overlaps(a: Box, b: Box, margin: float) -> bool:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    return (
        ax < bx + bw + margin
        and bx - margin < ax + aw
        and ay < by + bh + margin
        and by - margin < ay + ah
    )


def reported_boxes(tracks: Tracks) -> list[Box]:
    """Boxes of confirmed tracks detected in this frame: what the service would act on."""
    return [
        tuple(float(v) for v in t.last_detection.bbox_px)  # type: ignore[misc]
        for t in tracks.tracks
        if t.confirmed and t.last_detection is not None
    ]


def score_frame(
    reported: Sequence[Box],
    truths: Sequence[TruthObject] | None,
    tally: Tally,
    perception: Perception | None = None,
) -> None:
    """Count one frame into ``tally``; with the frame's ``perception``, each counted truth that
    is not reported also counts by why (``miss_kind``)."""
    if truths is None:
        tally.unlabelled += 1
        return
    tally.frames += 1
    matched_reports: set[int] = set()
    for truth in truths:
        hits = [i for i, r in enumerate(reported) if _overlaps(r, truth.bbox, MATCH_MARGIN_PX)]
        matched_reports.update(hits)
        if truth.counted:
            tally.counted += 1
            entry = tally.per_object[truth.object_id]
            entry[0] += 1
            if hits:
                tally.detected += 1
                entry[1] += 1
            elif perception is not None:
                tally.misses[miss_kind(truth.bbox, perception)] += 1
    tally.false_alarms += len(reported) - len(matched_reports)
    if perception is not None:
        for t in perception.tracks.tracks:
            if t.confirmed and t.last_detection is not None:
                tally.cues[t.last_detection.cue] += 1


def miss_kind(truth: Box, perception: Perception) -> str:
    """Why a truth is not reported in this frame: a detection of the frame covers it but no
    confirmed track reports it ("unconfirmed": a track's first frames, or a track that broke),
    or nothing detected it, with the ego-motion fitted ("undetected") or not ("no_ego")."""
    dets = perception.detections
    if any(_overlaps(_box(d.bbox_px), truth, MATCH_MARGIN_PX) for d in dets.objects):
        return "unconfirmed"
    return "undetected" if dets.ego.valid else "no_ego"


# --- suites -------------------------------------------------------------------------------------


def synthetic_sequences(n: int, n_frames: int, width: int, height: int) -> list[EvalSequence]:
    # Lazily: the real suite and the CLI's error paths need no renderer.
    from service.sim.suite import render_sequence, suite_specs  # noqa: PLC0415

    def frames(spec: Any) -> Iterator[EvalFrame]:
        visible: dict[int, int] = defaultdict(int)
        for f in render_sequence(spec):
            truths = []
            for o in f.objects:
                visible[o.id] += 1
                counted = o.size_px >= MIN_SIZE_PX and visible[o.id] >= FROM_VISIBLE_FRAME
                truths.append(TruthObject(f"{spec.seed}:{o.id}", _box(o.bbox_px), counted))
            yield EvalFrame(f.image, tuple(truths))

    return [
        EvalSequence(
            f"synthetic-{s.seed}-{s.ego_motion}-{s.scene}",
            s.ego_motion,
            s.fps,
            frames(s),
            _suite_camera(s.width, s.height, s.hfov_deg),
        )
        for s in suite_specs(n, n_frames=n_frames, width=width, height=height)
    ]


def _suite_camera(width: int, height: int, hfov_deg: float) -> CameraModel:
    """The renderer's pinhole camera."""
    from service.sim.scene import Intrinsics  # noqa: PLC0415 - lazily, as the suite's renderer

    intr = Intrinsics.from_hfov(width, height, hfov_deg)
    return CameraModel(width, height, intr.fx, intr.fy, intr.cx, intr.cy)


def _box(values: Sequence[float]) -> Box:
    x, y, w, h = (float(v) for v in values)
    return (x, y, w, h)


def _read_boxes(path: Path) -> dict[int, Box]:
    boxes: dict[int, Box] = {}
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            if row["present"].strip() == "1":
                # MATLAB's 1-based pixel coordinates -> 0-based.
                x, y = float(row["x"]) - 1.0, float(row["y"]) - 1.0
                boxes[int(row["frame"])] = (x, y, float(row["w"]), float(row["h"]))
    return boxes


def _label_rows(path: Path) -> int:
    """How many frames the label file covers: frames 0 .. n-1 (a row each, present or not)."""
    with path.open(newline="") as fh:
        return 1 + max((int(row["frame"]) for row in csv.DictReader(fh)), default=-1)


def relative_motion(prev: NDArray[np.uint8], cur: NDArray[np.uint8], box: Box) -> float:
    """Speed (px/frame) of the labelled box's content relative to the background.

    From DIS optical flow (OpenCV, medium preset): the median flow inside the box minus the
    median flow of the rest of the frame. Independent of our detector by construction.
    """
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)  # type: ignore[attr-defined]
    flow = dis.calc(prev, cur, None)
    h, w = cur.shape
    x, y, bw, bh = box
    x0, y0 = max(int(x + 0.2 * bw), 0), max(int(y + 0.2 * bh), 0)
    x1, y1 = min(int(x + 0.8 * bw) + 1, w), min(int(y + 0.8 * bh) + 1, h)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    inside = np.zeros((h, w), bool)
    inside[y0:y1, x0:x1] = True
    outside = np.ones((h, w), bool)
    outside[max(int(y) - 8, 0) : int(y + bh) + 8, max(int(x) - 8, 0) : int(x + bw) + 8] = False
    target = np.median(flow[inside], axis=0)
    background = np.median(flow[outside], axis=0)
    return float(np.hypot(*(target - background)))


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "sidestep" / "evaluate"


def target_motion(clip: Path, boxes: dict[int, Box]) -> dict[int, float]:
    """Relative motion of the labelled target in every labelled frame (0 for the first)."""
    cap = cv2.VideoCapture(str(clip))
    out: dict[int, float] = {}
    prev: NDArray[np.uint8] | None = None
    index = 0
    try:
        while True:
            ok, image = cap.read()
            if not ok:
                break
            gray = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), np.uint8)
            box = boxes.get(index)
            if box is not None and prev is not None:
                out[index] = relative_motion(prev, gray, box)
            prev = gray
            index += 1
    finally:
        cap.release()
    return out


def _cached_motion(clip: Path, boxes: dict[int, Box]) -> dict[int, float]:
    """target_motion, cached per clip (DIS medium over every frame takes a while)."""
    stat = clip.stat()
    path = _cache_dir() / f"{clip.stem}-{stat.st_size}-{int(stat.st_mtime)}.json"
    try:
        return {int(k): float(v) for k, v in json.loads(path.read_text()).items()}
    except (OSError, ValueError):
        pass
    motion = target_motion(clip, boxes)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(motion))
    except OSError:
        pass  # a read-only home: recompute next time
    return motion


def real_sequences(data_dir: Path = REAL_DIR) -> list[EvalSequence]:
    clips = sorted(data_dir.glob("*.mp4"))

    def frames(clip: Path, boxes: dict[int, Box], rows: int) -> Iterator[EvalFrame]:
        motion = _cached_motion(clip, boxes)
        cap = cv2.VideoCapture(str(clip))
        index = 0
        try:
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                truths: tuple[TruthObject, ...] | None = () if index < rows else None
                box = boxes.get(index)
                if box is not None:
                    counted = motion.get(index, 0.0) >= MIN_RELATIVE_PX_PER_FRAME
                    truths = (TruthObject(f"{clip.stem}:target", box, counted),)
                yield EvalFrame(np.asarray(image, np.uint8), truths)
                index += 1
        finally:
            cap.release()

    out = []
    for clip in clips:
        label = clip.with_name(clip.stem + "_boxes.csv")
        if label.exists():
            cls = clip.stem.split("_")[1]
            seq = frames(clip, _read_boxes(label), _label_rows(label))
            out.append(EvalSequence(clip.stem, cls, 30.0, seq))
    return out


# --- running ------------------------------------------------------------------------------------


@dataclass
class SequenceResult:
    name: str
    group: str
    frames: int
    tally: Tally  # the configuration's own perception
    variants: list[Tally]  # the same flow fields perceived with each variant configuration
    flow_s: float
    perceive_s: float
    samples: list[Sample]


@dataclass(frozen=True, slots=True)
class Sample:
    """A frame worth looking at: every 30th, or one with a false alarm or a missed object."""

    kind: str  # "frame", "false_alarm" or "miss"
    index: int
    image: NDArray[np.uint8]
    tracks: Tracks
    truths: tuple[TruthObject, ...] | None


def _kind(reported: Sequence[Box], truths: Sequence[TruthObject] | None) -> str | None:
    if truths is None:
        return None
    if any(not any(_overlaps(r, t.bbox, MATCH_MARGIN_PX) for t in truths) for r in reported):
        return "false_alarm"
    if any(
        t.counted and not any(_overlaps(r, t.bbox, MATCH_MARGIN_PX) for r in reported)
        for t in truths
    ):
        return "miss"
    return None


def run_sequence(
    seq: EvalSequence,
    vision: VisionConfig,
    keep_samples: int = 0,
    variants: Sequence[VisionConfig] = (),
) -> SequenceResult:
    """Run flow and perception over a sequence and score every frame (the frames rendered
    ``AHEAD_FRAMES`` at a time, outside the timed steps: ``rendered_ahead``).

    Each of the ``variants`` (the K sweep) perceives the same flow fields in step with the
    configuration's own perceiver, untimed: no frame's fields outlive it, so the timed steps
    run in the memory the service's would (each frame's arrays freed for the next), not in
    fresh pages for every frame of a kept sequence.

    With ``keep_samples``, up to that many frames of each kind are kept for looking at: every
    30th frame, frames with a false alarm, frames with a missed object (the first of each run
    of them, so the samples spread over the sequence).
    """
    flow_est = FlowEstimator(vision, seq.camera)
    perceiver = Perceiver(vision, seq.fps, seq.camera)
    others = [Perceiver(v, seq.fps, seq.camera) for v in variants]
    tally, tallies = Tally(), [Tally() for _ in variants]
    samples: list[Sample] = []
    kept: dict[str, int] = defaultdict(int)
    last_kind: str | None = None
    flow_s = perceive_s = 0.0
    frames = 0
    for i, frame in enumerate(rendered_ahead(seq.frames, AHEAD_FRAMES)):
        t0 = time.perf_counter()
        fl = flow_est.step(frame.image, i, i / seq.fps)
        t1 = time.perf_counter()
        result = perceiver.step(fl)
        t2 = time.perf_counter()
        flow_s += t1 - t0
        perceive_s += t2 - t1
        frames += 1
        reported = reported_boxes(result.tracks)
        score_frame(reported, frame.truths, tally, result)
        for other, t in zip(others, tallies, strict=True):
            seen = other.step(fl)
            score_frame(reported_boxes(seen.tracks), frame.truths, t, seen)
        if not keep_samples:
            continue
        kind = _kind(reported, frame.truths)
        if kind is None and i % 30 == 29:
            kind = "frame"
        if kind is not None and kind != last_kind and kept[kind] < keep_samples:
            kept[kind] += 1
            samples.append(Sample(kind, i, frame.image, result.tracks, frame.truths))
        last_kind = kind
    return SequenceResult(seq.name, seq.group, frames, tally, tallies, flow_s, perceive_s, samples)


def rendered_ahead(frames: Iterable[_T], n: int) -> Iterator[_T]:
    """``frames`` in order, taken from their source ``n`` at a time: the rendering (or the
    decoding) of each batch runs before the timed steps over it, not between them."""
    if n < 1:
        raise ValueError(f"rendered_ahead: n must be at least 1, got {n}")
    source = iter(frames)
    while batch := list(itertools.islice(source, n)):
        yield from batch


def with_k(vision: VisionConfig, k: float) -> VisionConfig:
    detect = DetectConfig(**{**vision.detect.model_dump(), "k_sigma": k})
    return vision.model_copy(update={"detect": detect})


def evaluate(
    sequences: Sequence[EvalSequence],
    cfg: Config,
    *,
    sweep: Sequence[float] = (),
    keep_samples: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    groups: dict[str, Tally] = defaultdict(Tally)
    total = Tally()
    roc: dict[float, Tally] = defaultdict(Tally)
    frames = 0
    flow_s = perceive_s = 0.0
    samples: list[tuple[str, Sample]] = []
    by_sequence: dict[str, dict[str, Any]] = {}
    for seq in tqdm(sequences, desc="sequences", disable=not progress, file=sys.stderr):
        res = run_sequence(
            seq, cfg.vision, keep_samples, variants=[with_k(cfg.vision, k) for k in sweep]
        )
        groups[res.group].add(res.tally)
        total.add(res.tally)
        for k, tally in zip(sweep, res.variants, strict=True):
            roc[k].add(tally)
        frames += res.frames
        flow_s += res.flow_s
        perceive_s += res.perceive_s
        samples += [(res.name, smp) for smp in res.samples]
        by_sequence[res.name] = {"group": res.group, **res.tally.summary()}
    ms = 1000.0 * (flow_s + perceive_s) / max(frames, 1)
    out = total.summary()
    out.update(
        {
            "ms_per_frame": ms,
            "fps": 1000.0 / ms if ms > 0 else None,
            "flow_ms_per_frame": 1000.0 * flow_s / max(frames, 1),
            "perceive_ms_per_frame": 1000.0 * perceive_s / max(frames, 1),
            "sequences": len(sequences),
            "by_motion": {g: t.summary() for g, t in sorted(groups.items())},
            "by_sequence": by_sequence,
        }
    )
    if sweep:
        out["roc"] = [{"k_sigma": k, **roc[k].summary()} for k in sweep]
    out["_samples"] = samples
    return out


# --- output -------------------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def print_table(
    name: str, res: dict[str, Any], group_label: str, *, per_sequence: bool = False
) -> None:
    print(f"\n{name}: {res['sequences']} sequences, {res['frames']} frames")
    print(
        f"  pipeline {res['ms_per_frame']:.2f} ms/frame ({res['fps']:.0f} FPS, one thread; "
        f"flow {res['flow_ms_per_frame']:.2f}, perception {res['perceive_ms_per_frame']:.2f})"
    )
    cols = ("pd_frame", "pd_object", "fa_per_frame", "counted", "objects", "false_alarms", "frames")
    head = "".join(f"{c:>14}" for c in cols) + f"{'misses u/d/e':>16}"
    print(f"  {group_label:<12}" + head)
    rows = [*res["by_motion"].items(), ("ALL", res)]
    for g, r in rows:
        print(f"  {g:<12}" + _row(r, cols))
    if per_sequence:
        print(f"\n  {'sequence':<34}" + head)
        for seq, r in res["by_sequence"].items():
            print(f"  {seq:<34}" + _row(r, cols))
    print(
        "  misses: counted frames not reported, as u (a detection covered it, no confirmed "
        "track reported it) / d (undetected) / e (undetected, no ego-motion fitted)"
    )


def _row(r: dict[str, Any], cols: Sequence[str]) -> str:
    misses = "/".join(str(r["misses"][k]) for k in MISS_KINDS)
    return "".join(f"{_fmt(r[c]):>14}" for c in cols) + f"{misses:>16}"


def write_plots(res: dict[str, Any], out_dir: Path, title: str) -> list[Path]:
    # Lazily: plotting is optional and matplotlib slow to import.
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    from service.annotate import annotate  # noqa: PLC0415

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if "roc" in res:
        fig, ax = plt.subplots(figsize=(6, 4.5), dpi=120)
        fa = [max(r["fa_per_frame"], 1e-5) for r in res["roc"]]
        pd = [r["pd_frame"] or 0.0 for r in res["roc"]]
        ax.semilogx(fa, pd, "o-")
        for r, x, y in zip(res["roc"], fa, pd, strict=True):
            ax.annotate(f"K={r['k_sigma']:g}", (x, y), textcoords="offset points", xytext=(4, -10))
        ax.set_xlabel("false alarms per frame")
        ax.set_ylabel("frame-level detection probability")
        ax.set_title(f"{title}: sweep of K in T_V = |mu| + K sigma")
        ax.grid(True, which="both", alpha=0.3)
        path = out_dir / f"roc_{title}.png"
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    counts: dict[str, int] = defaultdict(int)
    for name, smp in res["_samples"]:
        if counts[smp.kind] >= MAX_SAMPLE_FILES:
            continue
        counts[smp.kind] += 1
        # Reported objects (confirmed and detected in the frame) as in the paper's Fig. 3: a red
        # box and a green centre; the truth thin and yellow; tentative tracks thin and red.
        shown = [t for t in smp.tracks.tracks if t.last_detection is not None]
        view = annotate(smp.image, shown, state=f"{name} #{smp.index} {smp.kind}")
        for t in smp.truths or ():
            x, y, w, h = (round(v) for v in t.bbox)
            cv2.rectangle(view, (x, y), (x + w, y + h), (0, 255, 255), 1)
        path = out_dir / f"{title}_{smp.kind}_{counts[smp.kind]:02d}_{name}_{smp.index:04d}.png"
        cv2.imwrite(str(path), view)
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.evaluate", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--suite", choices=("synthetic", "real"), default="synthetic")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--plot", type=Path, default=None, help="write ROC and sample PNGs here")
    parser.add_argument("--config", type=Path, default=None)
    parser.add_argument("--sequences", type=int, default=24, help="synthetic sequences (>= 24)")
    parser.add_argument("--frames", type=int, default=120, help="frames per synthetic sequence")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--data", type=Path, default=REAL_DIR, help="folder of the real clips")
    parser.add_argument(
        "--per-sequence",
        action="store_true",
        help="also print one row per sequence (the JSON always has by_sequence)",
    )
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 78
    # One thread, and the allocator as the service runs: the pipeline's speed is the service's.
    set_up_frame_path(1, reuse_memory=cfg.vision.reuse_memory)
    if args.suite == "real":
        if not args.data.is_dir():
            print(
                f"{args.data}: no real clips here (see ../shared/data/README.md)", file=sys.stderr
            )
            return 66
        sequences = real_sequences(args.data)
    else:
        sequences = synthetic_sequences(args.sequences, args.frames, args.width, args.height)
    res = evaluate(
        sequences,
        cfg,
        sweep=K_SWEEP if args.plot else (),
        keep_samples=SAMPLES_PER_SEQUENCE if args.plot else 0,
        progress=sys.stderr.isatty(),
    )
    if args.plot:
        for p in write_plots(res, args.plot, args.suite):
            print(f"wrote {p}", file=sys.stderr)
    res.pop("_samples")
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print_table(
            f"{args.suite} suite",
            res,
            "ego-motion" if args.suite == "synthetic" else "class",
            per_sequence=args.per_sequence,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
