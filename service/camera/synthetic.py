"""The synthetic camera: frames rendered from the vehicle's pose, with intruders, as a source.

It makes a closed loop possible without a camera: the pose comes from telemetry (or the
simulated vehicle), the intruders from an encounter, and the renderer is ``service.sim.scene``
(imported here, not at package import, because building its world textures takes a moment and
the real service never needs them).

With ``process=True`` the rendering runs in a child process (`RenderProcess`), as a real camera's
work runs in its sensor and driver: the service's interpreter, its GIL and its OpenCV threads
are then the service's alone, and what the service costs is measured without the camera's cost.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.util
import os
import signal
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from service.camera.sources import Pacer
from service.config import CameraConfig
from service.errors import SourceError
from service.messages import Frame

if TYPE_CHECKING:
    from service.sim.scene import (
        Appearance,
        CameraPose,
        Intrinsics,
        Intruder,
        ObjectTruth,
        RenderedFrame,
        World,
    )

_RENDER_TIMEOUT_S = 30.0  # a frame (or the child's start-up) taking longer: the renderer is stuck
_CLOSE_TIMEOUT_S = 5.0  # for the child to end after the pipe closes
_CLK_TCK = float(os.sysconf("SC_CLK_TCK"))  # /proc/<pid>/stat's time unit


def intrinsics_for(cfg: CameraConfig) -> Intrinsics:
    """The pinhole model ``cfg`` describes: fx/fy/cx/cy when given, else from hfov_deg."""
    from service.sim.scene import Intrinsics  # noqa: PLC0415 - lazy: see the module docstring

    if cfg.fx is not None and cfg.fy is not None and cfg.cx is not None and cfg.cy is not None:
        return Intrinsics(cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.cx, cfg.cy)
    return Intrinsics.from_hfov(cfg.width, cfg.height, cfg.hfov_deg)


class RenderProcess:
    """``World.render`` in a child process (spawned: no state shared with the service).

    The world is sent once, at start, or (``world`` None) built in the child from ``seed``, so
    that its textures take no memory in the service; each ``render`` sends the pose and the
    intruders and waits for the frame. The child draws the sensor noise from its own Generator
    seeded with ``seed``, so a process renders exactly what ``world.render(...,
    np.random.default_rng(seed))`` does in sequence. It ignores SIGINT and SIGTERM (a Ctrl-C
    reaches the whole process group, systemd's stop the whole cgroup: the service decides when
    its camera stops) and ends when the pipe closes, whatever ended the service. A render that
    fails or times out ends the child: the renderer is then broken, and every later ``render``
    raises (a late reply would otherwise answer the next request).
    """

    def __init__(
        self, world: World | None, seed: int, *, timeout_s: float = _RENDER_TIMEOUT_S
    ) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.timeout_s = timeout_s
        self._process = ctx.Process(
            target=_render_loop,
            args=(child, world, seed),
            name="sidestep-synthetic-camera",
            daemon=True,
        )
        self._process.start()
        child.close()
        # At the interpreter's exit, before multiprocessing terminates (SIGTERM: ignored) and
        # joins its daemonic children: an unclosed renderer must see its pipe close, or the
        # join would wait for ever.
        multiprocessing.util.Finalize(self, self._conn.close, exitpriority=10)
        self._broken: str | None = None
        self._cpu_s = 0.0

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def render(
        self,
        intr: Intrinsics,
        pose: CameraPose,
        intruders: Sequence[Intruder],
        appearance: Appearance,
    ) -> RenderedFrame:
        """The frame; SourceError when the child has ended, failed, or did not answer in time."""
        if self._broken is not None:
            raise SourceError(f"synthetic camera: {self._broken}")
        try:
            self._conn.send((intr, pose, tuple(intruders), appearance))
            if not self._conn.poll(self.timeout_s):
                self._process.kill()  # stuck: its reply must never come
                self._break(f"the renderer gave no frame within {self.timeout_s:g} s")
            status, payload = self._conn.recv()
        except (EOFError, OSError) as exc:
            self._process.join(_CLOSE_TIMEOUT_S)
            self._break(f"the renderer process ended (exit code {self._process.exitcode})", exc)
        if status != "ok":
            self._break(f"rendering failed: {payload}")
        frame: RenderedFrame = payload
        return frame

    def _break(self, why: str, cause: BaseException | None = None) -> NoReturn:
        self._broken = why
        self.close()
        raise SourceError(f"synthetic camera: {why}") from cause

    def cpu_s(self) -> float:
        """The child's CPU time so far (user + system), seconds; once it has gone, the last
        reading (so differences never go negative)."""
        if self._process.is_alive():
            try:
                with open(f"/proc/{self._process.pid}/stat", encoding="ascii") as stat:
                    fields = stat.read().rsplit(")", 1)[1].split()
                self._cpu_s = (int(fields[11]) + int(fields[12])) / _CLK_TCK  # utime, stime
            except (OSError, IndexError, ValueError):
                pass
        return self._cpu_s

    def close(self) -> None:
        """End the child (idempotent): the pipe closes, it returns; a stuck one is killed (it
        ignores SIGTERM)."""
        self._conn.close()
        self._process.join(_CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(_CLOSE_TIMEOUT_S)


def _render_loop(conn: Connection, world: World | None, seed: int) -> None:
    """The child: render each request until the pipe closes."""
    import cv2  # noqa: PLC0415 - the child's own imports

    from service.sim.scene import World  # noqa: PLC0415

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    cv2.setNumThreads(1)  # one core for the camera, the other for the service
    world = world if world is not None else World(seed)
    rng = np.random.default_rng(seed)
    while True:
        try:
            request: Any = conn.recv()
        except (EOFError, OSError):
            return
        intr, pose, intruders, appearance = request
        try:
            reply: tuple[str, Any] = ("ok", world.render(intr, pose, intruders, appearance, rng))
        except Exception as exc:  # reported to the parent, which raises it
            reply = ("error", f"{type(exc).__name__}: {exc}")
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return


_Render = Callable[
    ["Intrinsics", "CameraPose", Sequence["Intruder"], "Appearance"], "RenderedFrame"
]


def _in_process(world: World, seed: int) -> _Render:
    """``world.render`` here, its sensor noise from a Generator seeded with ``seed`` (as the
    render process draws it)."""
    rng = np.random.default_rng(seed)

    def render(
        intr: Intrinsics, pose: CameraPose, intruders: Sequence[Intruder], appearance: Appearance
    ) -> RenderedFrame:
        return world.render(intr, pose, intruders, appearance, rng)

    return render


class SyntheticSource:
    """Renders ``cfg.width x cfg.height`` frames at ``cfg.fps`` from ``pose()`` and intruders.

    ``pose()`` gives the camera pose now (mounting included); ``intruders(t_s)`` the objects at
    ``t_s`` seconds since the first frame: wall time when paced, ``frame_id / fps`` when not
    (offline runs then replay identically). ``last_truth`` holds the ground truth of the frame
    ``read`` returned last, for evaluation. ``process``: render in a `RenderProcess` (the same
    frames). Same interface as the OpenCV sources.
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
        process: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        from service.sim.scene import Appearance, World  # noqa: PLC0415 - lazy, as above

        self._intr = intrinsics_for(cfg)
        self._fps = cfg.fps
        self._pose = pose
        self._intruders = intruders
        self._appearance = appearance if appearance is not None else Appearance()
        # Rendering apart, a world not given is built there (its textures stay out of here).
        self.renderer = RenderProcess(world, seed) if process else None
        self._render = (
            self.renderer.render
            if self.renderer is not None
            else _in_process(world if world is not None else World(seed), seed)
        )
        self._pace = pace
        self._clock = clock
        self._pacer = Pacer(cfg.fps, clock, sleep)
        self._next_id = 0
        self._closed = False
        self.last_truth: tuple[ObjectTruth, ...] = ()

    def read(self) -> Frame | None:
        if self._closed:
            return None
        if self._pace:
            self._pacer.wait(self._next_id)
            t_capture = self._clock()
            t_s = t_capture - (self._pacer.t0 or 0.0)
        else:
            t_capture = self._clock()
            t_s = self._next_id / self._fps
        rendered = self._render(self._intr, self._pose(), self._intruders(t_s), self._appearance)
        self.last_truth = rendered.objects
        frame = Frame(self._next_id, t_capture, True, rendered.image, "synthetic")
        self._next_id += 1
        return frame

    def close(self) -> None:
        self._closed = True
        if self.renderer is not None:
            self.renderer.close()

    def describe(self) -> str:
        mode = "paced" if self._pace else "unpaced"
        where = ", rendered in a child process" if self.renderer is not None else ""
        return (
            f"synthetic {self._intr.width}x{self._intr.height} @ {self._fps:g} fps ({mode}{where})"
        )
