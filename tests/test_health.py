"""The health server over real HTTP on 127.0.0.1: every endpoint, 503 paths, debug on and off."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import aiohttp
import cv2
import numpy as np
import pytest

from service.channels import CommandChannel, Heartbeat, LatestChannel
from service.config import HealthConfig
from service.health import HealthServer, Metrics, ServiceStatus
from service.messages import Command, CommandKind, Frame, Track

TIMEOUT_S = 10.0
STAGES = ["capture", "flow", "perceive", "decide"]


class FakeClock:
    def __init__(self) -> None:
        self.t = time.monotonic()

    def __call__(self) -> float:
        return self.t


@dataclass
class Service:
    """What app.py would build, reduced to what the health server reads."""

    server: HealthServer
    status: ServiceStatus
    heartbeat: Heartbeat
    metrics: Metrics
    clock: FakeClock
    frames: LatestChannel[int]
    commands: CommandChannel[int]
    session: aiohttp.ClientSession

    async def get(self, path: str) -> tuple[int, aiohttp.ClientResponse, bytes]:
        async with self.session.get(self.server.url + path) as response:
            return response.status, response, await response.read()

    async def json(self, path: str) -> tuple[int, dict[str, object]]:
        async with self.session.get(self.server.url + path) as response:
            return response.status, await response.json()

    def make_healthy(self) -> None:
        for stage in STAGES:
            self.heartbeat.beat(stage)
        now = time.monotonic()
        frame = Frame(7, now, True, np.full((48, 64, 3), 90, np.uint8), "test")
        self.status.on_frame(frame)
        self.status.vehicle_link_up = True
        self.status.on_decision("CRUISE", now, [track()])


def track() -> Track:
    return Track(
        track_id=3,
        bbox_px=(10, 10, 20, 16),
        center_px=(20.0, 18.0),
        # Pure code may hand numpy scalars on: /status must serialise them.
        velocity_px_per_frame=(np.float32(1.5), 0.0),  # type: ignore[arg-type]
        confirmed=True,
        age_frames=5,
        hits=5,
        misses=0,
        growth_per_frame=0.01,
        time_to_contact_s=4.0,
        last_detection=None,
    )


async def start_service(debug_frames: bool, vehicle_required: bool = True) -> Service:
    cfg = HealthConfig(
        host="127.0.0.1", port=0, debug_frames=debug_frames, frame_budget_s=5.0, lag_budget_s=5.0
    )
    clock = FakeClock()
    heartbeat = Heartbeat(STAGES, clock=clock)
    frames: LatestChannel[int] = LatestChannel("flow")
    commands: CommandChannel[int] = CommandChannel("act")
    channels = {"flow": frames, "act": commands}
    metrics = Metrics(heartbeat=heartbeat, channels=channels, states=["CRUISE", "AVOID"])
    status = ServiceStatus(config_digest="abc123", vehicle_required=vehicle_required)
    server = HealthServer(
        cfg,
        status=status,
        heartbeat=heartbeat,
        metrics=metrics,
        channels=channels,
        stream_max_fps=100.0,
    )
    await server.start()
    session = aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=TIMEOUT_S))
    return Service(server, status, heartbeat, metrics, clock, frames, commands, session)


@pytest.fixture
async def service() -> AsyncIterator[Service]:
    async with asyncio.timeout(TIMEOUT_S):
        svc = await start_service(debug_frames=False)
    yield svc
    async with asyncio.timeout(TIMEOUT_S):
        await svc.session.close()
        await svc.server.close()


@pytest.fixture
async def debug_service() -> AsyncIterator[Service]:
    async with asyncio.timeout(TIMEOUT_S):
        svc = await start_service(debug_frames=True)
    yield svc
    async with asyncio.timeout(TIMEOUT_S):
        await svc.session.close()
        await svc.server.close()


async def test_port_zero_binds_a_free_port(service: Service) -> None:
    """Port 0 picks a free port, exposed as server.port."""
    assert service.server.port > 0
    assert service.server.url == f"http://127.0.0.1:{service.server.port}"


async def test_healthz_ok_when_every_stage_beats(service: Service) -> None:
    """/healthz is 200 while every stage has beaten within the budget."""
    service.make_healthy()
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await service.json("/healthz")
    assert (code, body) == (200, {"ok": True, "stale": {}})


async def test_healthz_503_names_the_stalled_stage(service: Service) -> None:
    """/healthz is 503 with the stale stage and why when one stops beating."""
    service.make_healthy()
    service.clock.t += 10.0
    for stage in ("capture", "perceive", "decide"):
        service.heartbeat.beat(stage)
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await service.json("/healthz")
    assert code == 503
    assert body["ok"] is False
    assert list(body["stale"]) == ["flow"]  # type: ignore[call-overload]


async def test_readyz_503_at_start_with_every_reason(service: Service) -> None:
    """Before any frame, link or decision, /readyz says all three."""
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await service.json("/readyz")
    assert code == 503
    assert body["reasons"] == [
        "camera: no frame yet",
        "vehicle: link down",
        "pipeline: no decision yet",
    ]


async def test_readyz_ok_when_frames_link_and_decisions_are_fresh(service: Service) -> None:
    """/readyz is 200 with fresh frames, the link up and a recent decision."""
    service.make_healthy()
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await service.json("/readyz")
    assert (code, body) == (200, {"ready": True, "reasons": []})


async def test_readyz_503_on_stale_camera_and_lag(service: Service) -> None:
    """An old last frame and an old decided frame make /readyz 503, naming both."""
    service.make_healthy()
    service.status.last_frame_s = time.monotonic() - 60.0
    service.status.last_decided_capture_s = time.monotonic() - 60.0
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await service.json("/readyz")
    assert code == 503
    reasons = body["reasons"]
    assert isinstance(reasons, list)
    assert [r.split(":")[0] for r in reasons] == ["camera", "pipeline"]
    assert "lag" in reasons[1]


async def test_readyz_503_when_camera_lost(service: Service) -> None:
    """A camera reported lost is not ready even if its last frame is recent."""
    service.make_healthy()
    service.status.camera_up = False
    service.status.camera_reason = "read failed"
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await service.json("/readyz")
    assert code == 503
    assert body["reasons"] == ["camera: lost (read failed)"]


async def test_readyz_ignores_the_link_without_a_vehicle() -> None:
    """With vehicle url "none" the link is not required."""
    async with asyncio.timeout(TIMEOUT_S):
        svc = await start_service(debug_frames=False, vehicle_required=False)
        try:
            svc.make_healthy()
            svc.status.vehicle_link_up = False
            code, _ = await svc.json("/readyz")
        finally:
            await svc.session.close()
            await svc.server.close()
    assert code == 200


async def test_metrics_from_own_registry(service: Service) -> None:
    """/metrics is Prometheus text of sidestep_* metrics only, fed by stages and channels."""
    service.make_healthy()
    metrics = service.metrics
    metrics.frame_captured()
    metrics.observe_stage_latency("flow", 0.012)
    metrics.add_stage_cpu("flow", 0.25)
    metrics.add_stage_cpu("flow", 0.5)
    with metrics.stage_timer("decide"):
        pass
    metrics.observe_decision_latency(0.05)
    metrics.detections(2)
    metrics.set_confirmed_tracks(1)
    metrics.set_state("CRUISE")
    metrics.set_state("AVOID")
    metrics.command_sent(CommandKind.HOLD)
    metrics.set_link("camera", True)
    for item in range(5):
        service.frames.put(item)  # 4 dropped into the flow stage
    async with asyncio.timeout(TIMEOUT_S):
        code, response, body = await service.get("/metrics")
    text = body.decode()
    assert code == 200
    assert response.headers["Content-Type"].startswith("text/plain")
    expected = [
        "sidestep_frames_captured_total 1.0",
        'sidestep_frames_processed_total{stage="flow"} 1.0',
        'sidestep_frames_dropped_total{stage="flow"} 4.0',
        'sidestep_frames_dropped_total{stage="act"} 0.0',
        'sidestep_stage_latency_seconds_count{stage="flow"} 1.0',
        'sidestep_stage_latency_seconds_count{stage="decide"} 1.0',
        'sidestep_stage_cpu_seconds_total{stage="flow"} 0.75',
        "sidestep_capture_to_decision_seconds_count 1.0",
        "sidestep_detections_total 2.0",
        "sidestep_confirmed_tracks 1.0",
        'sidestep_state{state="CRUISE"} 0.0',
        'sidestep_state{state="AVOID"} 1.0',
        'sidestep_commands_sent_total{kind="hold"} 1.0',
        'sidestep_link_up{link="camera"} 1.0',
        'sidestep_link_up{link="vehicle"} 0.0',
        'sidestep_channel_size{stage="flow"} 1.0',
    ]
    for line in expected:
        assert line in text.splitlines(), line
    names = [ln.split()[2] for ln in text.splitlines() if ln.startswith("# TYPE")]
    assert names
    assert all(name.startswith("sidestep_") for name in names)  # no process_/python_ defaults


async def test_status_json(service: Service) -> None:
    """/status has state, tracks, last command, digest, versions, uptime, stages, channels."""
    service.make_healthy()
    service.status.last_command = Command(CommandKind.HOLD, {"speed": np.float64(1.0)}, "threat")
    service.commands.put(1)
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await service.json("/status")
    assert code == 200
    assert body["state"] == "CRUISE"
    assert body["config_digest"] == "abc123"
    tracks = body["tracks"]
    assert isinstance(tracks, list)
    assert tracks[0]["track_id"] == 3
    assert tracks[0]["velocity_px_per_frame"] == [1.5, 0.0]
    assert body["last_command"] == {
        "kind": "hold",
        "args": {"speed": 1.0},
        "reason": "threat",
        "frame_id": -1,
        "t_decided": 0.0,
    }
    versions = body["versions"]
    assert isinstance(versions, dict)
    assert set(versions) == {"sidestep", "python", "opencv", "numpy", "mavsdk"}
    assert versions["opencv"] == cv2.__version__
    assert isinstance(body["uptime_s"], float)
    stages = body["stages"]
    assert isinstance(stages, dict)
    assert set(stages) == set(STAGES)
    assert stages["flow"]["frames"] == 1
    channels = body["channels"]
    assert isinstance(channels, dict)
    assert channels["act"]["size"] == 1


@pytest.mark.parametrize("path", ["/debug/frame.jpg", "/debug/stream"])
async def test_debug_endpoints_404_when_off(service: Service, path: str) -> None:
    """Without debug_frames the debug endpoints do not exist."""
    service.make_healthy()
    async with asyncio.timeout(TIMEOUT_S):
        code, _, _ = await service.get(path)
    assert code == 404


async def test_debug_frame_503_before_the_first_frame(debug_service: Service) -> None:
    """With debug_frames on but no frame yet, frame.jpg is 503."""
    async with asyncio.timeout(TIMEOUT_S):
        code, body = await debug_service.json("/debug/frame.jpg")
    assert code == 503
    assert body["reasons"] == ["camera: no frame yet"]


async def test_debug_frame_is_the_annotated_frame(debug_service: Service) -> None:
    """frame.jpg is a JPEG of the newest frame with the track's red box drawn."""
    debug_service.make_healthy()
    async with asyncio.timeout(TIMEOUT_S):
        code, response, body = await debug_service.get("/debug/frame.jpg")
    assert code == 200
    assert response.content_type == "image/jpeg"
    image = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    assert image.shape == (48, 64, 3)
    b, g, r = (int(v) for v in image[10, 20])  # top edge of bbox (10, 10, 20, 16)
    assert r > 150
    assert max(g, b) < 100


async def test_debug_stream_is_mjpeg(debug_service: Service) -> None:
    """/debug/stream is multipart/x-mixed-replace with a JPEG per part, and follows new frames."""
    debug_service.make_healthy()
    url = debug_service.server.url + "/debug/stream"
    async with asyncio.timeout(TIMEOUT_S), debug_service.session.get(url) as response:
        assert response.status == 200
        assert response.headers["Content-Type"] == "multipart/x-mixed-replace; boundary=frame"
        for frame_id in (8, 9):
            head = await response.content.readuntil(b"\r\n\r\n")
            assert head.startswith(b"--frame\r\nContent-Type: image/jpeg\r\n")
            length = int(head.split(b"Content-Length: ")[1].split(b"\r\n")[0])
            jpeg = await response.content.readexactly(length)
            assert jpeg[:2] == b"\xff\xd8"  # JPEG start-of-image
            await response.content.readexactly(2)  # the CRLF closing the part
            image = np.zeros((48, 64, 3), np.uint8)
            debug_service.status.on_frame(Frame(frame_id, time.monotonic(), True, image))


async def test_close_ends_open_streams(debug_service: Service) -> None:
    """Server shutdown does not wait on a viewer that keeps a stream open."""
    debug_service.make_healthy()
    url = debug_service.server.url + "/debug/stream"
    async with asyncio.timeout(TIMEOUT_S), debug_service.session.get(url) as response:
        await response.content.readuntil(b"\r\n\r\n")
        await debug_service.server.close()
        await response.read()  # the server ended the body
