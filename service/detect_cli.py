"""``sidestep detect``: offline detection on a video, an image folder or a synthetic sequence.

One JSON object per input frame (frames without objects included), as documented in the README:
``{"frame": 0, "t": 0.0, "objects": [{"bbox": [x, y, w, h], "center": [cx, cy],
"velocity": [vx, vy], "track_id": 3, "confirmed": true}]}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TextIO

from tqdm import tqdm

from service.camera.offline import open_input
from service.config import load_config
from service.decision.geometry import CameraModel
from service.messages import Tracks
from service.runtime import prepare_kernels, set_up_frame_path
from service.vision.pipeline import Pipeline


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input", help="video file, folder of images (sorted by name), or synthetic:SEED"
    )
    parser.add_argument("--out", required=True, type=Path, help="output JSON lines file")
    parser.add_argument("--config", type=Path, default=None, help="config.toml (default: built-in)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate of an image folder")
    parser.add_argument(
        "--threads", type=int, default=1, help="OpenCV threads (default 1: leave a core free)"
    )


def frame_record(frame: int, t_s: float, tracks: Tracks) -> dict[str, Any]:
    """The JSON object of one frame: the tracks detected in it, tentative ones included."""
    objects = []
    for tr in tracks.tracks:
        det = tr.last_detection
        if det is None:
            continue  # coasting: not seen in this frame
        objects.append(
            {
                "bbox": list(det.bbox_px),
                "center": [round(det.center_px[0], 2), round(det.center_px[1], 2)],
                "velocity": [
                    round(det.velocity_px_per_frame[0], 3),
                    round(det.velocity_px_per_frame[1], 3),
                ],
                "track_id": tr.track_id,
                "confirmed": tr.confirmed,
            }
        )
    return {"frame": frame, "t": round(t_s, 6), "objects": objects}


def write_records(records: Iterable[dict[str, Any]], out: TextIO) -> int:
    n = 0
    for rec in records:
        out.write(json.dumps(rec, separators=(",", ":")) + "\n")
        n += 1
    return n


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    set_up_frame_path(max(1, args.threads), reuse_memory=cfg.vision.reuse_memory)
    if args.fps <= 0:
        raise ValueError(f"--fps: must be positive, got {args.fps}")
    source = open_input(args.input, fps=args.fps)
    prepare_kernels()  # before the first frame, and with the least memory
    # The configured camera's intrinsics (rescaled to the input's frames) let the ego-motion
    # fit use a pure rotation; footage from another camera wants its own [camera] hfov_deg.
    pipeline = Pipeline(cfg.vision, fps=source.fps, camera=CameraModel.from_config(cfg.camera))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".part")
    bar = tqdm(
        total=source.total,
        unit="frame",
        desc=Path(source.name).name,
        disable=not sys.stderr.isatty(),
        file=sys.stderr,
    )
    frames = 0
    with tmp.open("w", encoding="utf-8") as out:
        for index, t_s, image in source.frames:
            result = pipeline.step(image, index, t_s)
            frames += write_records([frame_record(index, t_s, result.tracks)], out)
            bar.update(1)
    bar.close()
    tmp.replace(args.out)  # a complete file or none: an interrupted run leaves only .part
    print(f"{frames} frames -> {args.out}", file=sys.stderr)
    return 0
