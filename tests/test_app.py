"""The daemon end to end on loopback: real HTTP, a real sd_notify socket, real sources, signals."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import signal
import socket
import sys
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import aiohttp
import cv2
import numpy as np
import pytest
from structlog.testing import capture_logs

from service.app import (
    EX_SOFTWARE,
    App,
    CameraEvents,
    ScriptedFlight,
    TelemetryView,
)
from service.camera.sources import FrameSource, ReconnectingSource
from service.camera.synthetic import SyntheticSource
from service.config import CameraConfig, Config, config_from_mapping
from service.errors import SourceError
from service.messages import Command, CommandKind, Frame, Telemetry
from service.sdnotify import Notifier
from service.sim.scene import CameraPose, World
from service.vehicle.fake import RecordingVehicle, default_telemetry

TIMEOUT_S = 15.0
REPO = Path(__file__).resolve().parents[1]
SMALL: dict[str, dict[str, Any]] = {
    "camera": {"width": 160, "height": 120},
    "vehicle": {"url": "none"},
    "health": {"port": 0},
}


def config(**sections: dict[str, Any]) -> Config:
    data = {name: dict(values) for name, values in SMALL.items()}
    for name, values in sections.items():
        data[name] = {**data.get(name, {}), **values}
    return config_from_mapping(data)


@pytest.fixture(scope="module")
def world() -> World:
    return World(2)  # building the textures is the slow part: share it


def synthetic(world: World) -> Callable[[CameraConfig, CameraEvents, TelemetryView], FrameSource]:
    """A camera factory: the synthetic camera hovering at 20 m over a shared world."""

    def factory(cfg: CameraConfig, on_event: CameraEvents, telemetry: TelemetryView) -> FrameSource:
        pose = CameraPose((0.0, 0.0, -20.0), 0.0, -20.0, 0.0)
        return SyntheticSource(cfg, pose=lambda: pose, intruders=lambda t: [], world=world)

    return factory


class Running:
    """An App running as a task, with an HTTP session to its health server."""

    def __init__(self, app: App, task: asyncio.Task[int], session: aiohttp.ClientSession) -> None:
        self.app = app
        self.task = task
        self.session = session

    async def get(self, path: str) -> tuple[int, bytes, str]:
        async with self.session.get(self.app.health.url + path) as response:
            return response.status, await response.read(), response.content_type

    async def json(self, path: str) -> tuple[int, Any]:
        async with self.session.get(self.app.health.url + path) as response:
            return response.status, await response.json()

    async def until_ready(self, ready: bool = True) -> dict[str, Any]:
        """Poll /readyz until it says ``ready`` (the await is bounded by the caller's timeout)."""
        while True:
            code, body = await self.json("/readyz")
            if (code == 200) is ready:
                assert body["ready"] is ready
                return dict(body)
            await asyncio.sleep(0.02)

    async def stop(self) -> int:
        self.app.request_stop("test")
        return await self.task


@asynccontextmanager
async def running(app: App) -> AsyncIterator[Running]:
    async with asyncio.timeout(TIMEOUT_S), aiohttp.ClientSession() as session:
        task = asyncio.ensure_future(app.run())
        try:
            listening = asyncio.ensure_future(app.listening.wait())
            await asyncio.wait([task, listening], return_when=asyncio.FIRST_COMPLETED)
            listening.cancel()
            if task.done():
                task.result()  # raises what stopped it
            yield Running(app, task, session)
        finally:
            app.request_stop("test over")
            await asyncio.wait([task])


# --- HTTP ----------------------------------------------------------------------------------------


async def test_every_endpoint_answers_over_http(world: World) -> None:
    """/healthz, /readyz, /metrics and /status of a running app; /debug is off by default."""
    app = App(config(), camera=synthetic(world), handle_signals=False)
    async with running(app) as svc:
        await svc.until_ready()
        code, health = await svc.json("/healthz")
        assert code == 200
        assert health == {"ok": True, "stale": {}}
        code, metrics, content_type = await svc.get("/metrics")
        assert code == 200
        assert content_type == "text/plain"
        text = metrics.decode()
        for name in (
            "sidestep_frames_captured_total",
            "sidestep_capture_to_decision_seconds",
            'sidestep_frames_processed_total{stage="decide"}',
            'sidestep_frames_dropped_total{stage="flow"}',
            'sidestep_state{state="idle"}',
        ):
            assert name in text
        code, status = await svc.json("/status")
        assert code == 200
        assert status["state"] == "idle"  # no vehicle: the machine never leaves IDLE
        assert status["camera"]["up"] is True
        assert status["vehicle"] == {"required": False, "link_up": False}
        assert set(status["stages"]) == {"capture", "flow", "perceive", "decide"}
        assert set(status["channels"]) == {"flow", "perceive", "decide", "act"}
        assert status["config_digest"] == app.cfg.digest()
        code, _, _ = await svc.get("/debug/frame.jpg")
        assert code == 404
        code, _, _ = await svc.get("/debug/stream")
        assert code == 404
        assert await svc.stop() == 0


async def test_debug_frames_when_enabled(world: World) -> None:
    """With health.debug_frames the annotated newest frame is served as JPEG and MJPEG."""
    app = App(config(health={"debug_frames": True}), camera=synthetic(world), handle_signals=False)
    async with running(app) as svc:
        await svc.until_ready()
        code, body, content_type = await svc.get("/debug/frame.jpg")
        assert code == 200
        assert content_type == "image/jpeg"
        image = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None
        assert image.shape == (120, 160, 3)
        async with svc.session.get(app.health.url + "/debug/stream") as response:
            assert response.status == 200
            assert response.content_type == "multipart/x-mixed-replace"
            assert (await response.content.readuntil(b"\r\n\r\n")).startswith(b"--frame")
        assert await svc.stop() == 0


# --- sd_notify -----------------------------------------------------------------------------------


async def receive_until(
    receiver: socket.socket, check: Callable[[dict[str, str]], bool]
) -> dict[str, str]:
    loop = asyncio.get_running_loop()
    while True:
        data = await loop.sock_recv(receiver, 4096)
        message = dict(line.split("=", 1) for line in data.decode().splitlines())
        if check(message):
            return message


class GatedSource:
    """Wraps a source; while ``gate`` is clear, reads hang (a stuck camera, no error)."""

    def __init__(self, inner: FrameSource) -> None:
        self.inner = inner
        self.gate = threading.Event()
        self.gate.set()

    def read(self) -> Frame | None:
        self.gate.wait(TIMEOUT_S)
        return self.inner.read()

    def close(self) -> None:
        self.gate.set()
        self.inner.close()

    def describe(self) -> str:
        return "gated " + self.inner.describe()


async def test_ready_then_watchdog_only_while_frames_flow(
    world: World, notify_socket: tuple[socket.socket, str]
) -> None:
    """READY=1 once frames flow; WATCHDOG=1 stops when capture stalls; STOPPING=1 at the end."""
    receiver, path = notify_socket
    sources: list[GatedSource] = []

    def camera(cfg: CameraConfig, on_event: CameraEvents, telemetry: TelemetryView) -> FrameSource:
        sources.append(GatedSource(synthetic(world)(cfg, on_event, telemetry)))
        return sources[0]

    app = App(
        config(health={"heartbeat_budget_s": 0.3}),
        camera=camera,
        notifier=Notifier(path),
        watchdog_interval_s=0.05,
        handle_signals=False,
    )
    async with running(app) as svc:
        ready = await receive_until(receiver, lambda m: "READY" in m)
        assert ready["READY"] == "1"
        fed = await receive_until(receiver, lambda m: "WATCHDOG" in m)
        assert "state idle" in fed["STATUS"]
        sources[0].gate.clear()  # the camera hangs
        starved = await receive_until(receiver, lambda m: "WATCHDOG" not in m)
        assert starved["STATUS"].startswith("stalled: ")
        assert "capture" in starved["STATUS"]
        sources[0].gate.set()
        await receive_until(receiver, lambda m: "WATCHDOG" in m)  # flowing again
        assert await svc.stop() == 0
    await receive_until(receiver, lambda m: "STOPPING" in m)


# --- sources -------------------------------------------------------------------------------------


def write_video(path: Path, n: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (160, 120), True)
    assert writer.isOpened()
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (240, 400, 3), dtype=np.uint8), (5, 5), 2)
    for i in range(n):
        writer.write(np.ascontiguousarray(texture[40:160, 2 * i : 2 * i + 160]))  # a slow pan
    writer.release()


async def test_a_video_file_runs_to_its_end_and_the_service_stops(tmp_path: Path) -> None:
    """A video file written here is read whole through the pipeline; at its end the app exits 0."""
    video = tmp_path / "flight.avi"
    write_video(video, 24)
    app = App(config(camera={"source": str(video)}), handle_signals=False)
    with capture_logs() as logs:
        async with asyncio.timeout(TIMEOUT_S):
            code = await app.run()
    assert code == 0
    assert app.stop_reason == "camera stream ended"
    beats = app.heartbeat.snapshot()
    assert beats["capture"].frames == 24
    assert 1 <= beats["decide"].frames <= 24
    events = [e["event"] for e in logs]
    assert "camera_stream_ended" in events
    assert events[-1] == "stopped"
    # The compiled kernels are ready before the camera opens: no frame waits for them.
    assert events.index("kernels_ready") < events.index("camera_opened")
    ready = next(e for e in logs if e["event"] == "kernels_ready")
    assert ready["compiler_mb_released"] >= 0.0  # what it frees is tests/test_runtime.py's


class Camera:
    """A camera that can be unplugged: reads fail and reopening fails while ``unplugged``."""

    def __init__(self, world: World, cfg: CameraConfig) -> None:
        self.unplugged = threading.Event()
        self.opens = 0
        self._world = world
        self._cfg = cfg

    def open(self) -> FrameSource:
        if self.unplugged.is_set():
            raise SourceError("no such device")
        self.opens += 1
        inner = synthetic(self._world)(self._cfg, lambda e: None, lambda: None)
        camera = self

        class Plugged:
            def read(self) -> Frame | None:
                if camera.unplugged.is_set():
                    raise SourceError("read failed (device gone)")
                return inner.read()

            def close(self) -> None:
                inner.close()

            def describe(self) -> str:
                return "unpluggable camera"

        return Plugged()


async def test_a_lost_camera_is_reconnected_and_readyz_follows(world: World) -> None:
    """Camera lost: /readyz 503 naming it; back (reopened with backoff): /readyz 200 again."""
    cameras: list[Camera] = []

    def factory(cfg: CameraConfig, on_event: CameraEvents, telemetry: TelemetryView) -> FrameSource:
        cameras.append(Camera(world, cfg))
        return ReconnectingSource(cameras[0].open, initial_s=0.02, max_s=0.05, on_event=on_event)

    app = App(config(), camera=factory, handle_signals=False)
    with capture_logs() as logs:
        async with running(app) as svc:
            await svc.until_ready()
            cameras[0].unplugged.set()
            lost = await svc.until_ready(False)
            assert any(r.startswith("camera: lost (") for r in lost["reasons"])
            _, status = await svc.json("/status")
            assert status["camera"]["up"] is False
            cameras[0].unplugged.clear()
            await svc.until_ready()
            assert cameras[0].opens >= 2
            assert await svc.stop() == 0
    events = [e["event"] for e in logs]
    assert events.index("camera_lost") < events.index("camera_back")


# --- vehicle and faults --------------------------------------------------------------------------


class LiveVehicle(RecordingVehicle):
    """The recording fake with telemetry that stays fresh (t_receive is now)."""

    def telemetry(self) -> Telemetry:
        self.set_telemetry()
        return super().telemetry()


async def test_telemetry_reaches_the_decision_core_and_the_recorder(
    world: World, tmp_path: Path
) -> None:
    """A flying vehicle's telemetry moves the machine IDLE -> MONITOR; all of it is recorded."""
    vehicle = LiveVehicle()
    app = App(
        config(
            vehicle={"url": "udpin://127.0.0.1:1"},
            recorder={"enabled": True, "directory": str(tmp_path)},
        ),
        camera=synthetic(world),
        vehicle=vehicle,
        handle_signals=False,
    )
    with capture_logs() as logs:
        async with running(app) as svc:
            while (await svc.json("/status"))[1]["state"] == "idle":  # noqa: ASYNC110 - HTTP poll
                await asyncio.sleep(0.02)
            _, status = await svc.json("/status")
            assert status["vehicle"] == {"required": True, "link_up": True}
            assert await svc.stop() == 0
    first = next(e for e in logs if e["event"] == "state_transition")
    assert (first["old"], first["new"]) == ("idle", "monitor")
    assert vehicle.connected
    assert vehicle.closed
    files = sorted(tmp_path.glob("*.jsonl"))  # noqa: ASYNC240 - the service has stopped
    lines = [json.loads(line) for f in files for line in f.read_text().splitlines()]
    kinds = {line["type"] for line in lines}
    assert {"telemetry", "link", "detections", "tracks", "state"} <= kinds
    state = next(line for line in lines if line["type"] == "state")
    assert (state["old"], state["new"]) == ("idle", "monitor")


class ExplodingSource:
    """Delivers a few frames, then fails with something that is no camera error: a bug."""

    def __init__(self, inner: FrameSource, after: int) -> None:
        self.inner = inner
        self.after = after

    def read(self) -> Frame | None:
        if self.after == 0:
            raise RuntimeError("sensor driver exploded")
        self.after -= 1
        return self.inner.read()

    def close(self) -> None:
        self.inner.close()

    def describe(self) -> str:
        return "exploding"


async def test_a_stage_fault_leaves_the_vehicle_safe_and_exits_non_zero(world: World) -> None:
    """A crashing stage ends the service with EX_SOFTWARE after the adapter's safe leave."""
    vehicle = RecordingVehicle()
    setpoint = {"forward_m_s": 0.0, "right_m_s": 2.0, "down_m_s": 0.0, "yawspeed_deg_s": 0.0}
    await vehicle.execute(Command(CommandKind.VELOCITY_BODY, setpoint))
    assert vehicle.streaming  # as if we were mid-sidestep

    def camera(cfg: CameraConfig, on_event: CameraEvents, telemetry: TelemetryView) -> FrameSource:
        return ExplodingSource(synthetic(world)(cfg, on_event, telemetry), after=5)

    app = App(
        config(vehicle={"url": "udpin://127.0.0.1:1"}),
        camera=camera,
        vehicle=vehicle,
        handle_signals=False,
    )
    with capture_logs() as logs:
        async with asyncio.timeout(TIMEOUT_S):
            code = await app.run()
    assert code == EX_SOFTWARE
    fault = next(e for e in logs if e["event"] == "stage_fault")
    assert fault["stage"] == "capture"
    assert "sensor driver exploded" in str(fault["error"])
    assert vehicle.closed
    assert vehicle.commands[-1].kind is CommandKind.HOLD  # the fake's safe leave on close
    assert vehicle.commands[-1].reason == "closing"


# --- the process ---------------------------------------------------------------------------------


async def read_event(stream: asyncio.StreamReader, name: str) -> dict[str, Any]:
    """JSON log lines from ``stream`` until the event ``name``."""
    while True:
        line = await stream.readline()
        if not line:
            raise AssertionError(f"the service exited before logging {name!r}")
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if record.get("event") == name:
            return dict(record)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
async def test_a_signal_stops_the_process_cleanly_within_5_s(sig: signal.Signals) -> None:
    """`sidestep run` (synthetic camera, no vehicle) exits 0 within 5 s of SIGTERM or SIGINT."""
    env = {
        **os.environ,
        "SIDESTEP_HEALTH__PORT": "0",
        "SIDESTEP_LOGGING__FORMAT": "json",
        "SIDESTEP_CAMERA__WIDTH": "160",
        "SIDESTEP_CAMERA__HEIGHT": "120",
    }
    env.pop("NOTIFY_SOCKET", None)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "service",
        "run",
        "--config",
        str(REPO / "config.toml"),
        "--camera",
        "synthetic",
        "--vehicle",
        "none",
        cwd=REPO,
        env=env,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.DEVNULL,
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(60.0):  # start-up: imports and the world's textures
            listening = await read_event(proc.stdout, "health_listening")
            await read_event(proc.stdout, "running")
            async with (
                aiohttp.ClientSession() as session,
                session.get(listening["url"] + "/healthz") as response,
            ):
                assert response.status == 200
        # the synthetic camera's render process (and multiprocessing's resource tracker)
        children = _children(proc.pid)
        proc.send_signal(sig)
        async with asyncio.timeout(5.0):  # the shutdown bound, the one timed assertion
            stopped = await read_event(proc.stdout, "stopped")
            code = await proc.wait()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert code == 0
    assert stopped["exit_code"] == 0
    assert stopped["reason"] == sig.name
    assert children
    for _ in range(250):  # nothing left behind: they end on the closed pipes, within 5 s
        if not any(_running(pid) for pid in children):
            break
        await asyncio.sleep(0.02)
    assert not any(_running(pid) for pid in children)


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


async def test_the_service_runs_opencv_with_the_configured_threads(world: World) -> None:
    """App.run applies vision.threads to the process before its stages start."""
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        app = App(config(vision={"threads": 2}), camera=synthetic(world), handle_signals=False)
        async with running(app) as svc:
            await svc.until_ready()
            assert cv2.getNumThreads() == 2
            assert await svc.stop() == 0
    finally:
        cv2.setNumThreads(before)


async def test_run_with_a_bad_vehicle_url_exits_78(capsys: pytest.CaptureFixture[str]) -> None:
    """`sidestep run --vehicle` with an unusable url is a configuration error (exit 78)."""
    from service.__main__ import main

    code = await asyncio.to_thread(main, ["run", "--vehicle", "carrier-pigeon://loft"])
    assert code == 78
    err = capsys.readouterr().err
    assert "vehicle.url" in err
    assert "carrier-pigeon://loft" in err


# --- the synthetic camera's script ---------------------------------------------------------------


def test_scripted_flight_flies_forward_and_sends_an_intruder_across() -> None:
    """Without telemetry the camera flies north; a crossing intruder shows only in its window."""
    cfg = CameraConfig(synthetic_intruder_every_s=20.0)
    clock = [100.0]
    flight = ScriptedFlight(cfg, lambda: None, clock=lambda: clock[0])
    start = flight.pose()
    clock[0] += 10.0
    later = flight.pose()
    assert later.position_ned_m[0] - start.position_ned_m[0] == pytest.approx(30.0)  # 3 m/s
    assert later.position_ned_m[2] == -ScriptedFlight.ALTITUDE_M
    assert flight.intruders(1.0) == []  # before the first crossing
    first = flight.intruders(ScriptedFlight.FIRST_CROSSING_S + 1.0)
    assert [i.kind for i in first] == ["bird"]
    ahead_m = first[0].position_ned_m[0] - later.position_ned_m[0]
    assert ahead_m == pytest.approx(ScriptedFlight.AHEAD_M, abs=3.0)  # yaw swings a little
    gone = ScriptedFlight.FIRST_CROSSING_S + ScriptedFlight.CROSS_S + 1.0
    assert flight.intruders(gone) == []
    second = flight.intruders(ScriptedFlight.FIRST_CROSSING_S + 20.0 + 1.0)
    assert [(i.id, i.kind) for i in second] == [(2, "multicopter")]
    assert (
        ScriptedFlight(CameraConfig(synthetic_intruder_every_s=0.0), lambda: None).intruders(
            ScriptedFlight.FIRST_CROSSING_S + 1.0
        )
        == []
    )


def test_scripted_flight_poses_the_camera_from_valid_telemetry() -> None:
    """With valid telemetry the camera sits where the vehicle is, mount angles added."""
    cfg = CameraConfig(mount_pitch_deg=-10.0)
    telemetry = dataclasses.replace(
        default_telemetry(), position_ned_m=(5.0, 6.0, -30.0), attitude_deg=(1.0, 2.0, 90.0)
    )
    pose = ScriptedFlight(cfg, lambda: telemetry).pose()
    assert pose.position_ned_m == (5.0, 6.0, -30.0)
    assert (pose.roll_deg, pose.pitch_deg, pose.yaw_deg) == (1.0, -8.0, 90.0)
    invalid = dataclasses.replace(telemetry, valid=False)
    assert ScriptedFlight(cfg, lambda: invalid).pose().position_ned_m[1] == 0.0  # scripted
