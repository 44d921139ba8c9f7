"""The decide stage: tracks and telemetry through threat.assess and machine.step to commands."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Callable, Coroutine, MutableMapping
from typing import Any

from stagekit import TIMEOUT_S, Deps

from service.channels import CommandChannel, LatestChannel
from service.config import CameraConfig, DecisionConfig, ThreatConfig
from service.decision.geometry import CameraModel
from service.messages import Command, CommandKind, Telemetry, Track, Tracks
from service.stages import decide
from service.vehicle.fake import default_telemetry

FPS = 30.0
CAMERA = CameraModel.from_config(CameraConfig())  # 640 x 480


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def looming(frame_id: int, t: float, ttc_s: float = 4.0) -> Tracks:
    """One confirmed object dead ahead at a steady bearing, contact in ``ttc_s``."""
    track = Track(
        track_id=7,
        bbox_px=(315, 235, 10, 10),
        center_px=(CAMERA.cx_px, CAMERA.cy_px),
        velocity_px_per_frame=(0.0, 0.0),
        confirmed=True,
        age_frames=10 + frame_id,
        hits=10 + frame_id,
        misses=0,
        growth_per_frame=1.0 / (ttc_s * FPS),
        time_to_contact_s=ttc_s,
        last_detection=None,
    )
    return Tracks(frame_id, t, True, (track,), (480, 640), fps=FPS)


def flying(t: float) -> Telemetry:
    return dataclasses.replace(default_telemetry(t), velocity_ned_m_s=(5.0, 0.0, 0.0))


def _decide(
    deps: Deps,
    clock: Clock,
    tracks: LatestChannel[Tracks],
    telemetry: LatestChannel[Telemetry],
    commands: CommandChannel[Command],
) -> Coroutine[Any, Any, None]:
    """The decide stage with default threat and decision settings and a camera that is ok."""
    return decide.run(
        tracks,
        telemetry,
        commands,
        threat_cfg=ThreatConfig(),
        decision_cfg=DecisionConfig(),
        camera=CAMERA,
        camera_ok=lambda now: True,
        heartbeat=deps.heartbeat,
        status=deps.status,
        metrics=deps.metrics,
        recorder=deps.recorder,
        clock=clock,
    )


async def _looming_flight(
    deps: Deps, clock: Clock, frames: int, before_frame: Callable[[int], None] = lambda i: None
) -> list[Command]:
    """The decide stage over ``frames`` frames of a flying vehicle and a looming threat, each
    decided before the next; ``before_frame(i)`` runs before frame i is put. The commands."""
    tracks: LatestChannel[Tracks] = LatestChannel("tracks")
    telemetry: LatestChannel[Telemetry] = LatestChannel("telemetry")
    commands: CommandChannel[Command] = CommandChannel("commands")
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        tg.create_task(_decide(deps, clock, tracks, telemetry, commands))
        for i in range(frames):
            clock.t += 1.0 / FPS
            telemetry.put(flying(clock.t))
            before_frame(i)
            tracks.put(looming(i, clock.t))
            while deps.heartbeat.snapshot()["decide"].frames <= i:  # noqa: ASYNC110 - a poll
                await asyncio.sleep(0.001)
        tracks.close()
    return [command async for command in commands]  # closed by the stage as its input closed


async def test_a_looming_threat_sends_avoid_commands_and_logs_transitions(
    deps: Deps, logs: list[MutableMapping[str, Any]]
) -> None:
    """Confirmed threat -> MONITOR -> AVOID: a velocity setpoint and a STATUSTEXT are queued."""
    clock = Clock()
    sent = await _looming_flight(deps, clock, 8)
    kinds = [c.kind for c in sent]
    assert kinds[:2] == [CommandKind.VELOCITY_BODY, CommandKind.STATUSTEXT]
    assert all(k is CommandKind.VELOCITY_BODY for k in kinds[2:])  # one setpoint per frame
    assert sent[0].args["right_m_s"] ** 2 + sent[0].args["forward_m_s"] ** 2 > 0
    transitions = [e for e in logs if e["event"] == "state_transition"]
    assert [(e["old"], e["new"]) for e in transitions] == [
        ("idle", "monitor"),
        ("monitor", "avoid"),
    ]
    assert transitions[-1]["cause"] == "threat_avoid"
    assert transitions[-1]["state"] == "avoid"  # bound with contextvars for the task's lines
    assert deps.status.state == "avoid"
    assert deps.status.last_decided_capture_s == clock.t
    assert not [e for e in logs if e["event"] == "state_transition" and e["log_level"] != "info"]


async def test_without_telemetry_nothing_is_commanded(deps: Deps) -> None:
    """No vehicle (no telemetry): the threat is assessed, the machine stays idle, no command."""
    clock = Clock()
    tracks: LatestChannel[Tracks] = LatestChannel("tracks")
    telemetry: LatestChannel[Telemetry] = LatestChannel("telemetry")
    commands: CommandChannel[Command] = CommandChannel("commands")
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        tg.create_task(_decide(deps, clock, tracks, telemetry, commands))
        for i in range(6):
            clock.t += 1.0 / FPS
            tracks.put(looming(i, clock.t))
            while deps.heartbeat.snapshot()["decide"].frames <= i:  # noqa: ASYNC110 - a poll
                await asyncio.sleep(0.001)
        tracks.close()
    assert commands.statistics().put == 0
    assert commands.statistics().closed
    assert deps.status.state == "idle"
    assert len(deps.status.tracks) == 1


async def test_a_failed_sidestep_reported_by_the_act_stage_becomes_a_hold(
    deps: Deps, logs: list[MutableMapping[str, Any]]
) -> None:
    """The act stage notes a setpoint the adapter gave up on; the next step holds (cause
    avoid_failed) and the threat that stays is held for, not sidestepped again."""

    def fail_the_sidestep(i: int) -> None:
        if i == 5:  # the sidestep runs (entered at frame 2): its setpoint failed
            deps.status.on_command_failed(Command(CommandKind.VELOCITY_BODY, {}, "x", 4))

    sent = await _looming_flight(deps, Clock(), 10, fail_the_sidestep)
    transitions = [
        (e["old"], e["new"], e["cause"]) for e in logs if e["event"] == "state_transition"
    ]
    assert transitions[-1] == ("avoid", "hold", "avoid_failed")
    after = sent[[c.kind for c in sent].index(CommandKind.HOLD) :]
    assert CommandKind.VELOCITY_BODY not in [c.kind for c in after]
    assert deps.status.state == "hold"
