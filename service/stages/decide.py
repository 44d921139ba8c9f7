"""The decide stage: newest tracks and telemetry -> threat assessment -> state machine -> commands.

``threat.assess`` and ``machine.step`` are pure; this shell feeds them the newest of each input
and a steady tick (so that staleness and timers fire when no frames arrive), puts the commands on
the never-dropping command channel, and logs each state transition with ``old``, ``new`` and
``cause``. ``state`` and ``frame_id`` are bound with structlog contextvars for this task's lines.
Both steps run on the loop: they are plain arithmetic over a few tracks (about 0.6 ms with 20
confirmed tracks, far less with the usual few), about what the two thread hops of ``to_thread``
would cost, and the loop stays responsive either way.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from collections.abc import Callable

import structlog

from service.channels import ChannelClosed, ChannelEmpty, CommandChannel, Heartbeat, LatestChannel
from service.config import DecisionConfig, ThreatConfig
from service.decision.geometry import CameraModel
from service.decision.machine import Inputs, MachineState, failure_event, step
from service.decision.threat import Assessment, ThreatMemory, assess
from service.health import Metrics, ServiceStatus
from service.messages import Command, Telemetry, Tracks
from service.recorder import FlightRecorder
from service.vehicle.base import no_telemetry

log = structlog.get_logger(__name__)

STAGE = "decide"
TICK_S = 0.1  # without frames, step at least this often: a fifth of perception_timeout_s


def _newest(channel: LatestChannel[Telemetry], last: Telemetry | None) -> Telemetry | None:
    try:
        return channel.get_nowait()
    except (ChannelEmpty, ChannelClosed):
        return last


def _for_geometry(telemetry: Telemetry | None) -> Telemetry:
    """Telemetry that ``assess`` can compute with.

    Without valid telemetry the camera's own axis stands in for the path (level, heading 0): the
    assessment is then informative only (logs, /status, recordings), because the machine sees
    LINK_LOST and never acts on it.
    """
    if (
        telemetry is not None
        and telemetry.valid
        and all(math.isfinite(a) for a in telemetry.attitude_deg)
    ):
        return telemetry
    base = telemetry if telemetry is not None else no_telemetry()
    return dataclasses.replace(base, attitude_deg=(0.0, 0.0, 0.0), velocity_ned_m_s=(0.0, 0.0, 0.0))


async def run(
    tracks_in: LatestChannel[Tracks],
    telemetry_in: LatestChannel[Telemetry],
    commands_out: CommandChannel[Command],
    *,
    threat_cfg: ThreatConfig,
    decision_cfg: DecisionConfig,
    camera: CameraModel,
    camera_ok: Callable[[float], bool],
    heartbeat: Heartbeat,
    status: ServiceStatus,
    metrics: Metrics,
    recorder: FlightRecorder,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Decide on every tracks message (and on a tick) until ``tracks_in`` closes; then close."""
    state = MachineState()
    memory = ThreatMemory()
    assessment: Assessment | None = None
    telemetry: Telemetry | None = None
    structlog.contextvars.bind_contextvars(state=state.state.value)
    metrics.set_state(state.state.value)
    status.state = state.state.value
    try:
        while True:
            tracks: Tracks | None = None
            try:
                async with asyncio.timeout(TICK_S):
                    tracks = await tracks_in.get()
            except TimeoutError:
                pass
            except ChannelClosed:
                return
            telemetry = _newest(telemetry_in, telemetry)
            if tracks is not None:
                structlog.contextvars.bind_contextvars(frame_id=tracks.frame_id)
                path = state.path_ned if state.in_control else None
                assessment, memory = assess(
                    tracks, _for_geometry(telemetry), camera, threat_cfg, memory, path_ned=path
                )
            now = clock()
            failed = status.take_failed_commands()
            events = frozenset(e for c in failed if (e := failure_event(c.kind)) is not None)
            inputs = Inputs(assessment, telemetry, camera_ok(now), events)
            state, commands = step(state, inputs, now, decision_cfg)
            if state.transition is not None:
                tr = state.transition
                structlog.contextvars.bind_contextvars(state=tr.new.value)
                log.info(
                    "state_transition",
                    old=tr.old.value,
                    new=tr.new.value,
                    cause=tr.cause,
                    detail=tr.detail,
                )
                metrics.set_state(tr.new.value)
                recorder.record(
                    "state",
                    {
                        "old": tr.old.value,
                        "new": tr.new.value,
                        "cause": tr.cause,
                        "detail": tr.detail,
                    },
                    t=tr.t_s,
                )
            for command in commands:
                commands_out.put(command)
            if tracks is None:
                status.state = state.state.value
                continue
            status.on_decision(state.state.value, tracks.t_capture, tracks.tracks)
            metrics.observe_decision_latency(clock() - tracks.t_capture)
            heartbeat.beat(STAGE)
    finally:
        commands_out.close()
