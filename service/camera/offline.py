"""Frames for offline work (``sidestep detect``, evaluation): a video file, a folder of images
sorted by name, or ``synthetic:SEED``. Each yields ``(index, t_s, image)`` in order, one frame
at a time (nothing is held), with ``t_s`` in seconds from the first frame.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from service.errors import SourceError

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"})


@dataclass(frozen=True, slots=True)
class OfflineInput:
    """An opened offline input: how many frames it has (None: unknown) and its frames."""

    name: str
    total: int | None
    fps: float
    frames: Iterator[tuple[int, float, NDArray[np.uint8]]]


def open_input(spec: str, *, fps: float = 30.0, n_frames: int = 120) -> OfflineInput:
    """Open ``spec``; raises SourceError naming the input and the reason."""
    if spec.startswith("synthetic:"):
        seed_text = spec.split(":", 1)[1]
        try:
            seed = int(seed_text)
        except ValueError:
            raise SourceError(f"{spec}: the seed must be an integer, got {seed_text!r}") from None
        return _synthetic(seed, n_frames)
    path = Path(spec)
    if path.is_dir():
        return _folder(path, fps)
    if not path.exists():
        raise SourceError(f"{spec}: no such file or folder")
    return _video(path)


def _synthetic(seed: int, n_frames: int) -> OfflineInput:
    # Imported here: the renderer builds large textures, which video and folder inputs skip.
    from service.sim.suite import render_sequence, synthetic_spec  # noqa: PLC0415

    spec = synthetic_spec(seed, n_frames=n_frames)

    def frames() -> Iterator[tuple[int, float, NDArray[np.uint8]]]:
        for f in render_sequence(spec):
            yield f.index, f.t_s, f.image

    return OfflineInput(f"synthetic:{seed}", spec.n_frames, spec.fps, frames())


def _folder(path: Path, fps: float) -> OfflineInput:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise SourceError(
            f"{path}: no images in this folder (looked for {', '.join(sorted(IMAGE_SUFFIXES))})"
        )

    def frames() -> Iterator[tuple[int, float, NDArray[np.uint8]]]:
        for i, file in enumerate(files):
            image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise SourceError(f"{file}: not a readable image")
            yield i, i / fps, np.asarray(image, dtype=np.uint8)

    return OfflineInput(str(path), len(files), fps, frames())


def _video(path: Path) -> OfflineInput:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise SourceError(f"{path}: cannot be opened as a video")
    ok, read = cap.read()
    if not ok or read is None:
        cap.release()
        raise SourceError(f"{path}: the video has no readable frames (empty or corrupt)")
    fps = cap.get(cv2.CAP_PROP_FPS)
    fps = fps if fps and np.isfinite(fps) and fps > 0 else 30.0
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))

    def frames() -> Iterator[tuple[int, float, NDArray[np.uint8]]]:
        try:
            image: NDArray[np.uint8] | None = np.asarray(read, dtype=np.uint8)
            i = 0
            while image is not None:
                yield i, i / fps, image
                i += 1
                ok, nxt = cap.read()
                image = np.asarray(nxt, dtype=np.uint8) if ok and nxt is not None else None
        finally:
            cap.release()

    return OfflineInput(str(path), count if count > 0 else None, fps, frames())
