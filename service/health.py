"""The read-only HTTP endpoint: /healthz, /readyz, /metrics, /status and the debug frames.

It runs in the service's event loop and only reads: stages write a ``ServiceStatus`` (plain
attributes), call ``Metrics`` methods and beat the ``Heartbeat``; the server turns those into
answers. Nothing here can change what the vehicle does.
"""

from __future__ import annotations

import asyncio
import importlib.metadata
import json
import platform
import time
from collections.abc import Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass, field
from types import TracebackType
from typing import Any, Literal

import cv2
import numpy as np
import prometheus_client
from aiohttp import web
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector, CollectorRegistry

from service.annotate import annotate
from service.channels import Heartbeat, SupportsStatistics
from service.config import HealthConfig
from service.messages import Command, Frame, Track
from service.recorder import to_jsonable

# Stage latencies run from a millisecond (decide) to a few hundred (flow on a slow core).
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32, 0.64, 1.28, 2.56)
JPEG_QUALITY = 80


@dataclass
class ServiceStatus:
    """What the stages last reported; owned by app.py, written by stages, read by the server.

    Plain attributes on purpose: a stage updates one with an assignment, in the event loop,
    and the server reads them when a request comes. Times are monotonic seconds.
    """

    config_digest: str = ""
    vehicle_required: bool = True  # False when the vehicle url is "none"
    started_s: float = field(default_factory=time.monotonic)
    state: str = "starting"  # the decision state machine's state name
    tracks: tuple[Track, ...] = ()
    last_command: Command | None = None
    camera_source: str = ""
    camera_up: bool = False
    camera_reason: str = ""  # why the camera is down, when it is
    vehicle_link_up: bool = False
    last_frame_s: float | None = None  # t_capture of the newest frame
    latest_frame: Frame | None = None  # newest frame, annotated only when someone asks
    last_decided_capture_s: float | None = None  # t_capture of the newest frame decided on
    # Commands the vehicle adapter gave up on, oldest first, until the decide stage takes them
    failed_commands: list[Command] = field(default_factory=list)

    def on_frame(self, frame: Frame) -> None:
        """The capture stage has a new frame (the camera is evidently up)."""
        self.latest_frame = frame
        self.last_frame_s = frame.t_capture
        self.camera_up = True
        self.camera_reason = ""

    def on_command_failed(self, command: Command) -> None:
        """The act stage: the adapter gave up on ``command`` (the decision logic must know)."""
        self.failed_commands.append(command)

    def take_failed_commands(self) -> tuple[Command, ...]:
        """The decide stage: the failed commands since it last asked."""
        taken, self.failed_commands = tuple(self.failed_commands), []
        return taken

    def on_decision(self, state: str, t_capture: float, tracks: Sequence[Track] = ()) -> None:
        """The decision stage has decided on the frame captured at ``t_capture``."""
        self.state = state
        self.last_decided_capture_s = t_capture
        self.tracks = tuple(tracks)


def versions() -> dict[str, str | None]:
    """Versions of what decides the service's behaviour, for /status and bug reports."""

    def dist(name: str) -> str | None:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    return {
        "sidestep": dist("sidestep"),
        "python": platform.python_version(),
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "mavsdk": dist("mavsdk"),
    }


class _PipelineCollector(Collector):
    """Reads heartbeats and channel statistics at scrape time, so stages count nothing twice."""

    def __init__(
        self, heartbeat: Heartbeat | None, channels: Mapping[str, SupportsStatistics]
    ) -> None:
        self._heartbeat = heartbeat
        self._channels = channels

    def collect(self) -> Iterable[Metric]:
        processed = CounterMetricFamily(
            "sidestep_frames_processed", "Items each stage has finished.", labels=["stage"]
        )
        age = GaugeMetricFamily(
            "sidestep_stage_heartbeat_age_seconds",
            "Seconds since each stage last finished an item (-1: never).",
            labels=["stage"],
        )
        if self._heartbeat is not None:
            for stage, beat in self._heartbeat.snapshot().items():
                processed.add_metric([stage], beat.frames)
                age.add_metric([stage], -1.0 if beat.age_s is None else beat.age_s)
        dropped = CounterMetricFamily(
            "sidestep_frames_dropped",
            "Items replaced unread in the channel into each stage (latest-wins).",
            labels=["stage"],
        )
        size = GaugeMetricFamily(
            "sidestep_channel_size",
            "Items waiting in the channel into each stage.",
            labels=["stage"],
        )
        for stage, channel in self._channels.items():
            stats = channel.statistics()
            dropped.add_metric([stage], stats.dropped)
            size.add_metric([stage], stats.size)
        return [processed, age, dropped, size]


class Metrics:
    """Prometheus metrics on a registry of their own; stages call the methods, /metrics reads.

    ``channels`` maps the name of the stage a channel feeds to the channel: its drops are that
    stage's dropped frames.
    """

    def __init__(
        self,
        *,
        heartbeat: Heartbeat | None = None,
        channels: Mapping[str, SupportsStatistics] | None = None,
        states: Iterable[str] = (),
        command_kinds: Iterable[str] = (),
    ) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self._captured = prometheus_client.Counter(
            "sidestep_frames_captured", "Frames read from the camera.", registry=r
        )
        self._stage_latency = prometheus_client.Histogram(
            "sidestep_stage_latency_seconds",
            "Time a stage spent on one item.",
            ["stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self._stage_cpu = prometheus_client.Counter(
            "sidestep_stage_cpu_seconds",
            "CPU time of a stage's work in its worker thread (its share of the process's).",
            ["stage"],
            registry=r,
        )
        self._decision_latency = prometheus_client.Histogram(
            "sidestep_capture_to_decision_seconds",
            "From a frame's capture to the decision made on it.",
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self._detections = prometheus_client.Counter(
            "sidestep_detections", "Objects detected, over all frames.", registry=r
        )
        self._confirmed = prometheus_client.Gauge(
            "sidestep_confirmed_tracks", "Confirmed tracks in the newest frame.", registry=r
        )
        self._state = prometheus_client.Gauge(
            "sidestep_state", "1 for the decision state the service is in.", ["state"], registry=r
        )
        self._commands = prometheus_client.Counter(
            "sidestep_commands_sent", "Commands sent to the vehicle.", ["kind"], registry=r
        )
        self._link = prometheus_client.Gauge(
            "sidestep_link_up", "1 while the link is up.", ["link"], registry=r
        )
        for link in ("camera", "vehicle"):
            self._link.labels(link).set(0)
        for state in states:
            self._state.labels(state).set(0)
        for kind in command_kinds:
            self._commands.labels(kind)
        self._current_state: str | None = None
        r.register(_PipelineCollector(heartbeat, channels or {}))

    def frame_captured(self, count: int = 1) -> None:
        self._captured.inc(count)

    def observe_stage_latency(self, stage: str, seconds: float) -> None:
        self._stage_latency.labels(stage).observe(seconds)

    def add_stage_cpu(self, stage: str, seconds: float) -> None:
        """CPU time (the worker thread's own) a stage spent on one item."""
        self._stage_cpu.labels(stage).inc(seconds)

    def stage_timer(self, stage: str) -> AbstractContextManager[Any]:
        """``with metrics.stage_timer("flow"): ...`` observes the block's duration."""
        return self._stage_latency.labels(stage).time()

    def observe_decision_latency(self, seconds: float) -> None:
        """Capture-to-decision of one frame (now - frame.t_capture, at decision)."""
        self._decision_latency.observe(seconds)

    def detections(self, count: int) -> None:
        self._detections.inc(count)

    def set_confirmed_tracks(self, count: int) -> None:
        self._confirmed.set(count)

    def set_state(self, state: str) -> None:
        """The current state reads 1, the previous one 0 (its series stays, for graphs)."""
        if state == self._current_state:
            return
        if self._current_state is not None:
            self._state.labels(self._current_state).set(0)
        self._state.labels(state).set(1)
        self._current_state = state

    def command_sent(self, kind: str) -> None:
        self._commands.labels(str(kind)).inc()

    def set_link(self, link: Literal["camera", "vehicle"], up: bool) -> None:
        self._link.labels(link).set(1 if up else 0)

    def render(self) -> bytes:
        """The Prometheus text exposition of this registry."""
        return prometheus_client.generate_latest(self.registry)


def command_json(command: Command | None) -> dict[str, Any] | None:
    if command is None:
        return None
    return {
        "kind": str(command.kind),
        "args": to_jsonable(command.args),
        "reason": command.reason,
        "frame_id": command.frame_id,
        "t_decided": command.t_decided,
    }


class HealthServer:
    """aiohttp server of the health, metrics and status endpoints, in the service's loop.

    ``async with HealthServer(...) as server`` binds ``cfg.host:cfg.port`` (port 0 picks a free
    one: ``server.port``); or run ``serve()`` as a task of the service's TaskGroup.
    ``stages`` are those /healthz requires fresh (default: every stage the heartbeat knows).
    """

    def __init__(
        self,
        cfg: HealthConfig,
        *,
        status: ServiceStatus,
        heartbeat: Heartbeat,
        metrics: Metrics,
        channels: Mapping[str, SupportsStatistics] | None = None,
        stages: Sequence[str] | None = None,
        stream_max_fps: float = 10.0,
    ) -> None:
        self._cfg = cfg
        self._status = status
        self._heartbeat = heartbeat
        self._metrics = metrics
        self._channels = dict(channels or {})
        self._stages = stages
        self._stream_period_s = 1.0 / stream_max_fps
        self._versions = versions()
        self._runner: web.AppRunner | None = None
        self._port: int | None = None
        self._closing = asyncio.Event()
        self._jpeg_cache: tuple[Frame, str, bytes] | None = None
        self.app = web.Application()
        self.app.router.add_get("/healthz", self._healthz)
        self.app.router.add_get("/readyz", self._readyz)
        self.app.router.add_get("/metrics", self._metrics_page)
        self.app.router.add_get("/status", self._status_page)
        if cfg.debug_frames:  # unregistered routes answer 404, as asked
            self.app.router.add_get("/debug/frame.jpg", self._frame_jpg)
            self.app.router.add_get("/debug/stream", self._stream)

    # --- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        # No access log: a scraper every few seconds would flood the journal.
        runner = web.AppRunner(self.app, access_log=None, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, self._cfg.host, self._cfg.port)
        await site.start()
        self._runner = runner
        address = runner.addresses[0]
        self._port = int(address[1])

    async def close(self) -> None:
        self._closing.set()  # open MJPEG streams end instead of holding shutdown up
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    async def serve(self) -> None:
        """Start, then serve until cancelled (a TaskGroup task); always closes."""
        await self.start()
        try:
            await asyncio.Event().wait()
        finally:
            await self.close()

    async def __aenter__(self) -> HealthServer:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("HealthServer is not started")
        return self._port

    @property
    def url(self) -> str:
        return f"http://{self._cfg.host}:{self.port}"

    # --- the checks (pure reads, usable without HTTP) --------------------------------------------

    def liveness_problems(self) -> dict[str, str]:
        """Stages whose heartbeat is older than heartbeat_budget_s; empty when healthy.

        That the loop is alive is shown by this being answered at all.
        """
        return self._heartbeat.stale(self._cfg.heartbeat_budget_s, self._stages)

    def readiness_problems(self, now: float | None = None) -> list[str]:
        """Why the service cannot avoid anything right now; empty when ready."""
        now = time.monotonic() if now is None else now
        status = self._status
        cfg = self._cfg
        problems: list[str] = []
        if status.last_frame_s is None:
            problems.append("camera: no frame yet")
        elif now - status.last_frame_s > cfg.frame_budget_s:
            age = now - status.last_frame_s
            problems.append(f"camera: last frame {age:.2f} s ago (budget {cfg.frame_budget_s:g} s)")
        if not status.camera_up and status.last_frame_s is not None:
            problems.append(f"camera: lost ({status.camera_reason or 'no reason given'})")
        if status.vehicle_required and not status.vehicle_link_up:
            problems.append("vehicle: link down")
        if status.last_decided_capture_s is None:
            problems.append("pipeline: no decision yet")
        else:
            # Age of the frame the newest decision rests on: processing lag and stalls at once.
            lag = now - status.last_decided_capture_s
            if lag > cfg.lag_budget_s:
                problems.append(f"pipeline: lag {lag:.3f} s (budget {cfg.lag_budget_s:g} s)")
        return problems

    def status_json(self, now: float | None = None) -> dict[str, Any]:
        now = time.monotonic() if now is None else now
        status = self._status
        frame_age = None if status.last_frame_s is None else now - status.last_frame_s
        lag = None
        if status.last_decided_capture_s is not None:
            lag = now - status.last_decided_capture_s
        return {
            "state": status.state,
            "tracks": to_jsonable(
                [
                    {
                        "track_id": t.track_id,
                        "bbox_px": t.bbox_px,
                        "center_px": t.center_px,
                        "velocity_px_per_frame": t.velocity_px_per_frame,
                        "confirmed": t.confirmed,
                        "age_frames": t.age_frames,
                        "growth_per_frame": t.growth_per_frame,
                        "time_to_contact_s": t.time_to_contact_s,
                    }
                    for t in status.tracks
                ]
            ),
            "last_command": command_json(status.last_command),
            "config_digest": status.config_digest,
            "versions": self._versions,
            "uptime_s": now - status.started_s,
            "camera": {
                "source": status.camera_source,
                "up": status.camera_up,
                "reason": status.camera_reason,
                "last_frame_age_s": frame_age,
            },
            "vehicle": {"required": status.vehicle_required, "link_up": status.vehicle_link_up},
            "pipeline_lag_s": lag,
            "stages": {name: asdict(beat) for name, beat in self._heartbeat.snapshot(now).items()},
            "channels": {name: asdict(ch.statistics()) for name, ch in self._channels.items()},
        }

    # --- handlers -------------------------------------------------------------------------------

    async def _healthz(self, _request: web.Request) -> web.Response:
        problems = self.liveness_problems()
        body = {"ok": not problems, "stale": problems}
        return web.json_response(body, status=503 if problems else 200)

    async def _readyz(self, _request: web.Request) -> web.Response:
        problems = self.readiness_problems()
        body = {"ready": not problems, "reasons": problems}
        return web.json_response(body, status=503 if problems else 200)

    async def _metrics_page(self, _request: web.Request) -> web.Response:
        response = web.Response(body=self._metrics.render())
        response.headers["Content-Type"] = prometheus_client.CONTENT_TYPE_LATEST
        return response

    async def _status_page(self, _request: web.Request) -> web.Response:
        return web.json_response(self.status_json(), dumps=lambda o: json.dumps(o, indent=1))

    async def _jpeg(self) -> bytes | None:
        """The newest frame with tracks and state drawn, JPEG-encoded off the loop (cached)."""
        frame, state = self._status.latest_frame, self._status.state
        if frame is None:
            return None
        cached = self._jpeg_cache
        if cached is not None and cached[0] is frame and cached[1] == state:
            return cached[2]
        tracks = self._status.tracks  # may be a frame or two older than the image: debug only
        jpeg = await asyncio.to_thread(_encode_jpeg, frame.image, tracks, state)
        self._jpeg_cache = (frame, state, jpeg)
        return jpeg

    async def _frame_jpg(self, _request: web.Request) -> web.Response:
        jpeg = await self._jpeg()
        if jpeg is None:
            return web.json_response({"reasons": ["camera: no frame yet"]}, status=503)
        return web.Response(body=jpeg, content_type="image/jpeg", headers=_NO_STORE)

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        response = web.StreamResponse(
            headers={"Content-Type": "multipart/x-mixed-replace; boundary=frame", **_NO_STORE}
        )
        await response.prepare(request)
        sent: Frame | None = None
        try:
            while not self._closing.is_set():
                frame = self._status.latest_frame
                if frame is not None and frame is not sent:
                    jpeg = await self._jpeg()
                    if jpeg is not None:
                        head = f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}"
                        await response.write(head.encode() + b"\r\n\r\n" + jpeg + b"\r\n")
                        sent = frame
                # Capped rate: a viewer must not cost the pipeline more than a few encodes/s.
                await asyncio.sleep(self._stream_period_s)
        except ConnectionError:
            pass  # the viewer went away
        return response


_NO_STORE = {"Cache-Control": "no-store"}


def _encode_jpeg(
    image: np.ndarray[Any, np.dtype[np.uint8]], tracks: Sequence[Track], state: str
) -> bytes:
    ok, buf = cv2.imencode(
        ".jpg", annotate(image, tracks, state), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    )
    if not ok:
        raise RuntimeError("cv2.imencode failed on the debug frame")
    return bytes(buf.tobytes())
