"""The synthetic camera: frames rendered from the vehicle's pose, with intruders, as a source.

It makes a closed loop possible without a camera: the pose comes from telemetry (or the
simulated vehicle), the intruders from an encounter, and the renderer is ``service.sim.scene``
(imported here, not at package import, because building its world textures takes a moment and
the real service never needs them).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from service.config import CameraConfig
from service.messages import Frame

if TYPE_CHECKING:
    from service.sim.scene import Appearance, CameraPose, Intrinsics, Intruder, ObjectTruth, World

_REANCHOR_S = 1.0  # this far behind schedule, restart the schedule instead of bursting


def intrinsics_for(cfg: CameraConfig) -> Intrinsics:
    """The pinhole model ``cfg`` describes: fx/fy/cx/cy when given, else from hfov_deg."""
    from service.sim.scene import Intrinsics  # noqa: PLC0415 - lazy: see the module docstring

    if cfg.fx is not None and cfg.fy is not None and cfg.cx is not None and cfg.cy is not None:
        return Intrinsics(cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.cx, cfg.cy)
    return Intrinsics.from_hfov(cfg.width, cfg.height, cfg.hfov_deg)


class SyntheticSource:
    """Renders ``cfg.width x cfg.height`` frames at ``cfg.fps`` from ``pose()`` and intruders.

    ``pose()`` gives the camera pose now (mounting included); ``intruders(t_s)`` the objects at
    ``t_s`` seconds since the first frame: wall time when paced, ``frame_id / fps`` when not
    (offline runs then replay identically). ``last_truth`` holds the ground truth of the frame
    ``read`` returned last, for evaluation. Same interface as the OpenCV sources.
    """

    def __init__(
        self,
        cfg: CameraConfig,
        *,
        pose: Callable[[], CameraPose],
        intruders: Callable[[float], Sequence[Intruder]],
        seed: int = 0,
        appearance: Appearance | None = None,
        world: World | None = None,
        pace: bool = True,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        from service.sim.scene import Appearance, World  # noqa: PLC0415 - lazy, as above

        self._intr = intrinsics_for(cfg)
        self._fps = cfg.fps
        self._pose = pose
        self._intruders = intruders
        self._world = world if world is not None else World(seed)
        self._appearance = appearance if appearance is not None else Appearance()
        self._rng = np.random.default_rng(seed)
        self._pace = pace
        self._clock = clock
        self._sleep = sleep
        self._t0: float | None = None
        self._next_id = 0
        self._closed = False
        self.last_truth: tuple[ObjectTruth, ...] = ()

    def read(self) -> Frame | None:
        if self._closed:
            return None
        now = self._clock()
        if self._t0 is None:
            self._t0 = now
        if self._pace:
            due = self._t0 + self._next_id / self._fps
            if now - due > _REANCHOR_S:
                self._t0 = now - self._next_id / self._fps
            elif due > now:
                self._sleep(due - now)
            t_capture = self._clock()
            t_s = t_capture - self._t0
        else:
            t_capture = now
            t_s = self._next_id / self._fps
        rendered = self._world.render(
            self._intr, self._pose(), self._intruders(t_s), self._appearance, self._rng
        )
        self.last_truth = rendered.objects
        frame = Frame(self._next_id, t_capture, True, rendered.image, "synthetic")
        self._next_id += 1
        return frame

    def close(self) -> None:
        self._closed = True

    def describe(self) -> str:
        mode = "paced" if self._pace else "unpaced"
        return f"synthetic {self._intr.width}x{self._intr.height} @ {self._fps:g} fps ({mode})"
