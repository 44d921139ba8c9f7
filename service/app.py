"""``sidestep run``: the composition root. It builds every channel and stage, owns them in one
``asyncio.TaskGroup``, serves health, talks to systemd, and leaves the vehicle safe on the way out.

    camera ─▶ capture ─[frames]─▶ flow ─[flows]─▶ perceive ─[tracks]─▶ decide ─[commands]─▶ act
                                                                          ▲                    │
                                                                          └──[telemetry]◀─ vehicle

Frame-carrying channels are latest-wins (``LatestChannel``), the command channel never drops
(``CommandChannel``); telemetry comes back from the vehicle through one latest-wins channel.
On SIGTERM/SIGINT intake stops, every stage finishes its item and closes its output, the vehicle
adapter leaves the vehicle safe (HOLD if we were streaming setpoints) and the process exits 0
within ``SHUTDOWN_S``. A stage that dies takes the group down, the same safe leave is attempted,
and the process exits ``EX_SOFTWARE`` (systemd restarts it).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import time
from collections.abc import Callable, Coroutine, Mapping
from pathlib import Path
from typing import Any, Protocol

import structlog

from service import __version__
from service.camera.sources import FrameSource, ReconnectingSource, SourceEvent, open_camera
from service.camera.sources import source_kind as _source_kind
from service.camera.synthetic import SyntheticSource
from service.channels import CommandChannel, Heartbeat, LatestChannel, SupportsStatistics
from service.config import CameraConfig, Config, VehicleConfig, config_from_mapping, load_config
from service.decision.geometry import CameraModel
from service.decision.machine import State
from service.errors import ConfigError, InputError, StageFault
from service.health import HealthServer, Metrics, ServiceStatus
from service.logs import configure_logging
from service.messages import Command, CommandKind, FlowField, Frame, Telemetry, Tracks
from service.recorder import FlightRecorder
from service.runtime import prepare_kernels, set_up_frame_path
from service.sdnotify import Notifier, watchdog_loop
from service.sim.scene import CameraPose, Intruder
from service.stages import act, capture, decide, flow, perceive
from service.vehicle.base import LinkState, Vehicle
from service.vehicle.dryrun import DryRunVehicle
from service.vision.pipeline import FlowEstimator, Perceiver

log = structlog.get_logger(__name__)

EX_SOFTWARE = 70  # sysexits: an internal fault (a stage died)
#: The stages frames flow through; /healthz and the watchdog need every one of them beating.
PIPELINE_STAGES = ("capture", "flow", "perceive", "decide")
SHUTDOWN_S = 5.0  # from SIGTERM to exit, at most (systemd's TimeoutStopSec is 10 s)
DRAIN_S = 1.0  # for the stages to finish the item in hand and close their outputs
VEHICLE_CLOSE_S = 2.5  # for the adapter to stop its setpoints, command HOLD and let go
HEALTH_CLOSE_S = 1.0

TelemetryView = Callable[[], Telemetry | None]
CameraEvents = Callable[[SourceEvent], None]


class CameraFactory(Protocol):
    """Opens the camera ``cfg`` names; called in a worker thread (opening can block)."""

    def __call__(
        self, cfg: CameraConfig, on_event: CameraEvents, telemetry: TelemetryView, /
    ) -> FrameSource: ...


# --- the synthetic camera's flight ---------------------------------------------------------------


class ScriptedFlight:
    """Pose and intruders for the synthetic camera.

    The pose follows the vehicle's telemetry while that is valid; otherwise the camera flies a
    slow forward flight (3 m/s north at 20 m, yaw swinging +-3 deg over 40 s). Every
    ``cfg.synthetic_intruder_every_s`` an intruder (birds and drones in turn) crosses 40 m ahead
    of where the camera was when the crossing began, left to right at 4 m/s, for 8 s, at the
    camera's height: a crosser that looms as the camera closes in, for the pipeline to find.
    Called from the capture thread; it reads the telemetry reference and nothing else shared.
    """

    SPEED_M_S = 3.0
    ALTITUDE_M = 20.0
    YAW_SWING_DEG = 3.0
    YAW_PERIOD_S = 40.0
    FIRST_CROSSING_S = 3.0  # the first intruder shows this long after the first frame
    AHEAD_M = 40.0
    CROSS_SPEED_M_S = 4.0
    CROSS_S = 8.0
    FLAP_HZ = 4.0

    def __init__(
        self,
        cfg: CameraConfig,
        telemetry: TelemetryView,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._cfg = cfg
        self._telemetry = telemetry
        self._clock = clock
        self._t0: float | None = None
        self._last_pose = CameraPose((0.0, 0.0, -self.ALTITUDE_M), 0.0, cfg.mount_pitch_deg, 0.0)
        self._anchor: tuple[int, CameraPose] | None = None

    def pose(self) -> CameraPose:
        now = self._clock()
        if self._t0 is None:
            self._t0 = now
        tel = self._telemetry()
        cfg = self._cfg
        if (
            tel is not None
            and tel.valid
            and all(math.isfinite(v) for v in (*tel.position_ned_m, *tel.attitude_deg))
        ):
            roll, pitch, yaw = tel.attitude_deg
            pose = CameraPose(
                tel.position_ned_m, yaw + cfg.mount_yaw_deg, pitch + cfg.mount_pitch_deg, roll
            )
        else:
            t = now - self._t0
            yaw = self.YAW_SWING_DEG * math.sin(2 * math.pi * t / self.YAW_PERIOD_S)
            position = (self.SPEED_M_S * t, 0.0, -self.ALTITUDE_M)
            pose = CameraPose(position, yaw + cfg.mount_yaw_deg, cfg.mount_pitch_deg, 0.0)
        self._last_pose = pose
        return pose

    def intruders(self, t_s: float) -> list[Intruder]:
        every_s = self._cfg.synthetic_intruder_every_s
        if every_s <= 0.0 or t_s < self.FIRST_CROSSING_S:
            return []
        k, tau = divmod(t_s - self.FIRST_CROSSING_S, every_s)
        if tau > self.CROSS_S:
            return []
        crossing = int(k)
        if self._anchor is None or self._anchor[0] != crossing:
            self._anchor = (crossing, self._last_pose)
        anchor = self._anchor[1]
        yaw = math.radians(anchor.yaw_deg)
        lateral = self.CROSS_SPEED_M_S * (tau - self.CROSS_S / 2)
        north, east, down = anchor.position_ned_m
        position = (
            north + self.AHEAD_M * math.cos(yaw) - lateral * math.sin(yaw),
            east + self.AHEAD_M * math.sin(yaw) + lateral * math.cos(yaw),
            down,
        )
        bird = crossing % 2 == 0
        return [
            Intruder(
                crossing + 1,
                position,
                1.0 if bird else 0.6,
                "bird" if bird else "multicopter",
                "dark",
                2 * math.pi * self.FLAP_HZ * tau,
            )
        ]


def open_default_camera(
    cfg: CameraConfig, on_event: CameraEvents, telemetry: TelemetryView
) -> FrameSource:
    """``synthetic``: the rendered camera on a `ScriptedFlight`; otherwise ``open_camera``.

    ``cfg.pace`` applies to the synthetic camera too (False: render as fast as possible).
    """
    if _source_kind(cfg.source) == "synthetic":
        flight = ScriptedFlight(cfg, telemetry)
        return SyntheticSource(
            cfg,
            pose=flight.pose,
            intruders=flight.intruders,
            seed=cfg.synthetic_seed,
            pace=cfg.pace,
            process=cfg.synthetic_process,
        )
    return open_camera(cfg, on_event=on_event)


def build_vehicle(cfg: VehicleConfig, *, dry_run: bool) -> Vehicle:
    """The vehicle adapter: none, MAVSDK, or MAVSDK read-only behind the dry run."""
    if cfg.url == "none":
        # No autopilot: a dry run without telemetry. The machine never leaves IDLE without
        # telemetry, and would any command come, it is logged and not sent.
        return DryRunVehicle(setpoint_timeout_s=cfg.setpoint_timeout_s)
    # Imported here: only this branch needs mavsdk, and `sidestep run --vehicle none` starts
    # faster without it.
    from service.vehicle.mavsdk_adapter import MavsdkVehicle  # noqa: PLC0415

    if dry_run:
        return DryRunVehicle(
            MavsdkVehicle(cfg, read_only=True), setpoint_timeout_s=cfg.setpoint_timeout_s
        )
    return MavsdkVehicle(cfg)


# --- the service ---------------------------------------------------------------------------------


class App:
    """The running service: ``await App(cfg).run()`` returns the process exit code.

    Everything it is made of can be passed in (tests, tools/bench_service): the camera factory,
    the vehicle, the sd_notify notifier, the Metrics class. ``listening`` is set once the health
    server is bound (``health.url``); ``request_stop`` is what SIGTERM and SIGINT call.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        dry_run: bool = False,
        camera: CameraFactory = open_default_camera,
        vehicle: Vehicle | None = None,
        notifier: Notifier | None = None,
        metrics_class: type[Metrics] = Metrics,
        watchdog_interval_s: float | None = None,
        handle_signals: bool = True,
    ) -> None:
        self.cfg = cfg
        self.dry_run = dry_run
        self._camera_factory = camera
        self.vehicle = (
            vehicle if vehicle is not None else build_vehicle(cfg.vehicle, dry_run=dry_run)
        )
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self._watchdog_interval_s = watchdog_interval_s
        self._handle_signals = handle_signals

        self.frames: LatestChannel[Frame] = LatestChannel("frames")
        self.flows: LatestChannel[FlowField] = LatestChannel("flows")
        self.tracks: LatestChannel[Tracks] = LatestChannel("tracks")
        self.commands: CommandChannel[Command] = CommandChannel("commands")
        self.telemetry: LatestChannel[Telemetry] = LatestChannel("telemetry")
        # Keyed by the stage each channel feeds: its drops are that stage's dropped frames.
        self.channels: Mapping[str, SupportsStatistics] = {
            "flow": self.frames,
            "perceive": self.flows,
            "decide": self.tracks,
            "act": self.commands,
        }
        self.heartbeat = Heartbeat(PIPELINE_STAGES)
        self.status = ServiceStatus(
            config_digest=cfg.digest(), vehicle_required=cfg.vehicle.url != "none"
        )
        self.metrics = metrics_class(
            heartbeat=self.heartbeat,
            channels=self.channels,
            states=[s.value for s in State],
            command_kinds=[k.value for k in CommandKind],
        )
        self.health = HealthServer(
            cfg.health,
            status=self.status,
            heartbeat=self.heartbeat,
            metrics=self.metrics,
            channels=self.channels,
            stages=PIPELINE_STAGES,
        )
        self.recorder = FlightRecorder(cfg.recorder, video_fps=cfg.camera.fps)
        self.listening = asyncio.Event()
        self.stop_reason: str | None = None
        self._stop = asyncio.Event()
        self._source: FrameSource | None = None
        self._capture_started = False  # from then on the capture stage closes the source
        self._latest_telemetry: Telemetry | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # --- control ---------------------------------------------------------------------------------

    def request_stop(self, reason: str) -> None:
        """Begin the shutdown (idempotent): intake stops, the stages drain, the vehicle is left."""
        if self._stop.is_set():
            return
        self.stop_reason = reason
        self._stop.set()
        log.info("stopping", reason=reason)
        self.notifier.stopping(f"stopping: {reason}")
        if isinstance(self._source, ReconnectingSource):
            self._source.close()  # thread-safe: ends a reconnect wait in progress

    async def run(self) -> int:
        """Run until stopped; the exit code (0 after a requested stop, EX_SOFTWARE on a fault).

        A camera that cannot be opened (``SourceError``) or a bad configuration propagates after
        the same clean-up, for the CLI to report as a user's mistake.
        """
        self._loop = asyncio.get_running_loop()
        cfg = self.cfg
        set_up_frame_path(cfg.vision.threads, reuse_memory=cfg.vision.reuse_memory)
        log.info(
            "starting",
            version=__version__,
            config_digest=self.status.config_digest,
            camera=cfg.camera.source,
            vehicle=cfg.vehicle.url,
            dry_run=self.dry_run,
        )
        self._install_signals()
        exit_code = 0
        try:
            # The compiled kernels: a few seconds on the first start after an install (then
            # loaded from numba's cache), paid before the first frame is; then the compiler's
            # pages, which the frame path never touches, are released.
            began = time.monotonic()
            released_mb = await asyncio.to_thread(prepare_kernels)
            log.info(
                "kernels_ready",
                seconds=round(time.monotonic() - began, 2),
                compiler_mb_released=round(released_mb, 1),
            )
            self._source = await asyncio.to_thread(
                self._camera_factory,
                cfg.camera,
                self._camera_event_from_thread,
                self._telemetry_now,
            )
            self.status.camera_source = self._source.describe()
            self.metrics.set_link("camera", True)
            log.info("camera_opened", source=self.status.camera_source)
            await self.health.start()
            self.listening.set()
            log.info("health_listening", url=self.health.url, debug=cfg.health.debug_frames)
            if not self._stop.is_set():
                await self._serve()
        except (InputError, ConfigError):
            raise
        except Exception as exc:
            exit_code = EX_SOFTWARE
            log.error("service_failed", error=_describe(exc))  # noqa: TRY400 - stage_fault has it
        finally:
            await self._shutdown()
        log.info("stopped", exit_code=exit_code, reason=self.stop_reason)
        return exit_code

    # --- the task group --------------------------------------------------------------------------

    async def _serve(self) -> None:
        cfg = self.cfg
        async with asyncio.TaskGroup() as tg:
            services = [
                tg.create_task(self._stage("vehicle", self._vehicle_link()), name="vehicle"),
                tg.create_task(self._telemetry_pump(), name="telemetry"),
                tg.create_task(
                    watchdog_loop(
                        self.notifier,
                        self.heartbeat,
                        PIPELINE_STAGES,
                        cfg.health.heartbeat_budget_s,
                        interval_s=self._watchdog_interval_s,
                        summary=self._summary,
                        excuse=self._excuse,
                    ),
                    name="watchdog",
                ),
                tg.create_task(self._announce_running(), name="announce"),
            ]
            pipeline = [
                tg.create_task(self._stage("capture", self._capture()), name="capture"),
                tg.create_task(
                    self._stage(
                        "flow",
                        flow.run(
                            self.frames,
                            self.flows,
                            FlowEstimator(cfg.vision, CameraModel.from_config(cfg.camera)),
                            gap_s=cfg.camera.frame_timeout_s,
                            heartbeat=self.heartbeat,
                            metrics=self.metrics,
                        ),
                    ),
                    name="flow",
                ),
                tg.create_task(
                    self._stage(
                        "perceive",
                        perceive.run(
                            self.flows,
                            self.tracks,
                            Perceiver(cfg.vision, self._fps()),
                            heartbeat=self.heartbeat,
                            metrics=self.metrics,
                            recorder=self.recorder,
                        ),
                    ),
                    name="perceive",
                ),
                tg.create_task(
                    self._stage(
                        "decide",
                        decide.run(
                            self.tracks,
                            self.telemetry,
                            self.commands,
                            threat_cfg=cfg.threat,
                            decision_cfg=cfg.decision,
                            camera=CameraModel.from_config(cfg.camera),
                            camera_ok=self._camera_ok,
                            heartbeat=self.heartbeat,
                            status=self.status,
                            metrics=self.metrics,
                            recorder=self.recorder,
                        ),
                    ),
                    name="decide",
                ),
                tg.create_task(
                    self._stage(
                        "act",
                        act.run(
                            self.commands,
                            self.vehicle,
                            status=self.status,
                            metrics=self.metrics,
                            recorder=self.recorder,
                            dry_run=self.dry_run,
                        ),
                    ),
                    name="act",
                ),
            ]
            tg.create_task(self._supervise(pipeline, services), name="supervisor")

    async def _stage(self, name: str, body: Coroutine[Any, Any, None]) -> None:
        """Run one task of the group; a failure is logged once, named, and ends the service."""
        try:
            await body
        except Exception as exc:
            log.exception("stage_fault", stage=name, error=_describe(exc))
            self.request_stop(f"stage {name} failed")
            raise StageFault(f"stage {name} failed: {_describe(exc)}") from exc

    async def _supervise(
        self, pipeline: list[asyncio.Task[None]], services: list[asyncio.Task[None]]
    ) -> None:
        """On stop: let the stages drain (bounded), then end the service tasks."""
        await self._stop.wait()
        _, pending = await asyncio.wait(pipeline, timeout=DRAIN_S)
        for task in pending:
            log.warning("stage_not_drained", stage=task.get_name(), budget_s=DRAIN_S)
            task.cancel()
        for task in services:
            task.cancel()

    async def _capture(self) -> None:
        assert self._source is not None
        self._capture_started = True
        await capture.run(
            self._source,
            self.frames,
            stop=self._stop,
            heartbeat=self.heartbeat,
            status=self.status,
            metrics=self.metrics,
            recorder=self.recorder,
        )
        # A finite source (a video file) has ended: nothing more will come, so stop cleanly.
        self.request_stop("camera stream ended")

    async def _vehicle_link(self) -> None:
        """Connect (the adapter bounds the wait), then follow the link until it closes."""
        await self.vehicle.connect()
        async for event in self.vehicle.link_events():
            up = event.state is LinkState.UP
            self.status.vehicle_link_up = up
            self.metrics.set_link("vehicle", up)
            log_event = log.info if up else log.warning
            log_event("vehicle_link", state=event.state.value, detail=event.detail)
            self.recorder.record(
                "link",
                {"link": "vehicle", "state": event.state.value, "detail": event.detail},
                t=event.t_s,
            )

    async def _telemetry_pump(self) -> None:
        """The vehicle's newest telemetry into the telemetry channel, when it changed."""
        period_s = 1.0 / self.cfg.vehicle.telemetry_rate_hz
        last: Telemetry | None = None
        while True:
            tel = self.vehicle.telemetry()
            self._latest_telemetry = tel  # the synthetic camera's pose reads this reference
            if last is None or (tel.t_receive, tel.valid, tel.link_up) != (
                last.t_receive,
                last.valid,
                last.link_up,
            ):
                self.telemetry.put(tel)
                self.recorder.record("telemetry", tel)
                last = tel
            await asyncio.sleep(period_s)

    async def _announce_running(self) -> None:
        """Log once that frames go through every stage (what READY=1 tells systemd)."""
        # Polled, as the watchdog polls it: heartbeats are plain counters, not events.
        while self.heartbeat.stale(self.cfg.health.heartbeat_budget_s, PIPELINE_STAGES):  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        log.info("running", camera=self.status.camera_source, state=self.status.state)

    async def _shutdown(self) -> None:
        """Leave the vehicle safe and release everything, each step bounded."""
        if not self._stop.is_set():
            self.request_stop("fault")
        was_streaming = self.vehicle.streaming
        try:
            async with asyncio.timeout(VEHICLE_CLOSE_S):
                await self.vehicle.close()  # the adapter's safe leave: HOLD if it streamed
            log.info("vehicle_closed", was_streaming=was_streaming)
        except TimeoutError:
            log.exception(
                "vehicle_close_timeout", budget_s=VEHICLE_CLOSE_S, was_streaming=was_streaming
            )
        except Exception as exc:
            log.exception("vehicle_close_failed", error=_describe(exc))
        try:
            async with asyncio.timeout(HEALTH_CLOSE_S):
                await self.health.close()
        except TimeoutError:
            log.warning("health_close_timeout", budget_s=HEALTH_CLOSE_S)
        if self._source is not None and not self._capture_started:
            await asyncio.to_thread(self._source.close)  # stopped before the pipeline began
        self.recorder.close()
        self.notifier.close()
        self._remove_signals()

    # --- callbacks and views ---------------------------------------------------------------------

    def _install_signals(self) -> None:
        if not self._handle_signals or self._loop is None:
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._loop.add_signal_handler(sig, self.request_stop, sig.name)

    def _remove_signals(self) -> None:
        if not self._handle_signals or self._loop is None:
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._loop.remove_signal_handler(sig)

    def _camera_event_from_thread(self, event: SourceEvent) -> None:
        """Called in the capture thread by ReconnectingSource: hand the event to the loop."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._on_camera_event, event)

    def _on_camera_event(self, event: SourceEvent) -> None:
        lost = event.kind == "lost"
        if lost:
            self.status.camera_up = False
            self.status.camera_reason = event.reason
            log.warning("camera_lost", source=event.source, reason=event.reason)
        else:
            # camera_up turns true with the next frame (ServiceStatus.on_frame).
            log.info(
                "camera_back",
                source=event.source,
                attempts=event.attempts,
                down_s=round(event.down_s, 3),
            )
        self.metrics.set_link("camera", not lost)
        self.recorder.record("camera", event, t=event.t_s)

    def _telemetry_now(self) -> Telemetry | None:
        return self._latest_telemetry

    def _camera_ok(self, now: float) -> bool:
        """A frame arrived within camera.frame_timeout_s (the decision core's camera input)."""
        last = self.status.last_frame_s
        return (
            self.status.camera_up
            and last is not None
            and now - last <= self.cfg.camera.frame_timeout_s
        )

    def _excuse(self) -> str | None:
        """While the camera is lost and being reconnected, the watchdog is fed anyway."""
        if not self.status.camera_up and self.status.camera_reason:
            return f"camera lost ({self.status.camera_reason})"
        return None

    def _summary(self) -> str:
        s = self.status
        vehicle = "none" if not s.vehicle_required else ("up" if s.vehicle_link_up else "down")
        return f"state {s.state}; camera {'up' if s.camera_up else 'down'}; vehicle {vehicle}" + (
            "; dry run" if self.dry_run else ""
        )

    def _fps(self) -> float:
        fps = getattr(self._source, "fps", None)
        return float(fps) if isinstance(fps, int | float) and fps > 0 else self.cfg.camera.fps


def _describe(exc: BaseException) -> str:
    if isinstance(exc, BaseExceptionGroup):
        return "; ".join(_describe(e) for e in exc.exceptions)
    return f"{type(exc).__name__}: {exc}"


# --- the command line ----------------------------------------------------------------------------


def with_overrides(cfg: Config, *, camera: str | None = None, vehicle: str | None = None) -> Config:
    """``cfg`` with the command line's --camera / --vehicle, validated like the file.

    The vehicle url is checked here too (ConfigError, exit 78), before anything starts.
    """
    data = cfg.model_dump()
    if camera is not None:
        data["camera"] = {**data["camera"], "source": camera}
    if vehicle is not None:
        data["vehicle"] = {**data["vehicle"], "url": vehicle}
    out = config_from_mapping(data, source="command line")
    if out.vehicle.url != "none":
        from service.vehicle.mavsdk_adapter import validate_url  # noqa: PLC0415 - see build_vehicle

        validate_url(out.vehicle.url)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="configuration file (TOML); without it the built-in defaults (see config.toml)",
    )
    parser.add_argument(
        "--camera",
        metavar="SOURCE",
        help="override camera.source: synthetic, a V4L2 index or /dev/videoN, a file, a URL",
    )
    parser.add_argument(
        "--vehicle", metavar="URL", help="override vehicle.url: a MAVSDK url, or 'none'"
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="compute and log every command (would_send) and send none",
    )


def main(args: argparse.Namespace) -> int:
    cfg = with_overrides(load_config(args.config), camera=args.camera, vehicle=args.vehicle)
    configure_logging(cfg.logging)
    app = App(cfg, dry_run=args.dry_run)
    return asyncio.run(app.run())
