"""Draw what the service sees on a frame, as in the paper's Fig. 3 (debug stream, tools).

A red rectangle per object, a green circle at its centre, the track id beside it, and the
decision state in the corner. Takes anything with ``bbox_px`` and ``center_px`` (a ``Track``
or a ``Detection``): the drawing must not care which stage the boxes came from.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

RED = (0, 0, 255)  # BGR
GREEN = (0, 255, 0)
WHITE = (255, 255, 255)
YELLOW = (0, 255, 255)


class Boxed(Protocol):
    """What ``annotate`` needs of an object: a ``Track`` or a ``Detection`` both qualify."""

    @property
    def bbox_px(self) -> tuple[int, int, int, int]: ...

    @property
    def center_px(self) -> tuple[float, float]: ...


def annotate(
    image: NDArray[np.uint8], objects: Iterable[Boxed], state: str | None = None
) -> NDArray[np.uint8]:
    """A BGR copy of ``image`` (BGR or grey) with ``objects`` and ``state`` drawn on it.

    Confirmed tracks get a thick box, tentative ones a thin box; detections (no ``track_id``)
    are labelled with their speed instead of an id.
    """
    if image.ndim == 2:
        out = np.asarray(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    elif image.ndim == 3 and image.shape[2] == 3:
        out = image.copy()
    else:
        raise ValueError(f"annotate: expected an (H, W) or (H, W, 3) image, got {image.shape}")
    height = out.shape[0]
    scale = max(height / 720.0, 0.35)  # text stays legible from 240p to 1080p
    thick = max(1, round(2 * scale))
    for obj in objects:
        x, y, w, h = (int(v) for v in obj.bbox_px)
        confirmed = bool(getattr(obj, "confirmed", True))
        cv2.rectangle(out, (x, y), (x + w, y + h), RED, thick if confirmed else 1)
        cx, cy = (round(v) for v in obj.center_px)
        cv2.circle(out, (cx, cy), max(2, round(4 * scale)), GREEN, -1)
        label = _label(obj)
        if label:
            cv2.putText(
                out,
                label,
                (x, max(y - 4, 10)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * scale,
                YELLOW,
                1,
                cv2.LINE_AA,
            )
    if state:
        cv2.putText(
            out,
            state,
            (8, max(round(24 * scale), 12)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.8 * scale,
            WHITE,
            thick,
            cv2.LINE_AA,
        )
    return out


def _label(obj: Boxed) -> str:
    track_id = getattr(obj, "track_id", None)
    if track_id is not None:
        ttc = getattr(obj, "time_to_contact_s", None)
        return f"#{track_id}" + (f" ttc {ttc:.1f}s" if isinstance(ttc, float) else "")
    velocity = getattr(obj, "velocity_px_per_frame", None)
    if velocity is not None:
        return f"{float(np.hypot(*velocity)):.1f} px/f"
    return ""
