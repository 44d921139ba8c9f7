"""The one table of decision events: what each does to the state machine, and how much it counts.

The machine (``machine.py``) reads only ``EventSpec.effect`` and ``EventSpec.priority``: a new
detector adds an ``Event`` and its row here (or raises an existing event through
``machine.Inputs.events``) and never edits the machine. Each step, the highest-priority active
event whose effect the current state responds to decides the transition.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType


class Effect(enum.StrEnum):
    """What an event asks of the machine; listed from the most to the least severe."""

    IDLE = "idle"  # not flying: never command anything
    YIELD = "yield"  # someone else took the vehicle: stop our setpoints once, then stay silent
    RETURN = "return"  # hand the vehicle to return-to-launch (operator failsafe)
    BLIND = "blind"  # cannot see or cannot reach: hold if in control, never start acting
    BLOCK_ACT = "block_act"  # not ours to act on (e.g. a mode outside allowed_modes)
    HOLD_FOR_OPERATOR = "hold_for_operator"  # hover and never resume on our own
    HOLD = "hold"  # stop and hover until the path has been clear for clear_s
    AVOID = "avoid"  # change the trajectory away from the threat (config: avoid/hold/reroute)
    BLOCK_RESUME = "block_resume"  # something near the path: do not resume, restart the clear timer
    RELEASED = "released"  # our hand-back is confirmed: monitor again
    RESUME = "resume"  # the path has been clear long enough: hand control back
    NONE = "none"  # informational


EFFECT_ORDER: tuple[Effect, ...] = tuple(Effect)  # most severe first


class Event(enum.StrEnum):
    """Everything the decision core reacts to; values are the ``cause`` in transition logs."""

    NOT_FLYING = "not_flying"
    PILOT_OVERRIDE = "pilot_override"
    OPERATOR_TIMEOUT = "operator_timeout"
    LINK_LOST = "link_lost"
    CAMERA_LOST = "camera_lost"
    PERCEPTION_LOST = "perception_lost"
    EGO_MOTION_LOST = "ego_motion_lost"
    MODE_NOT_ALLOWED = "mode_not_allowed"
    HOLD_FAILED = "hold_failed"
    RETRIGGER_LIMIT = "retrigger_limit"
    RESUME_FAILED = "resume_failed"
    AVOID_FAILED = "avoid_failed"
    THREAT_STOP = "threat_stop"
    AVOID_TIMEOUT = "avoid_timeout"
    THREAT_AVOID = "threat_avoid"
    PATH_BLOCKED = "path_blocked"
    THREAT_CAUTION = "threat_caution"
    RESUME_CONFIRMED = "resume_confirmed"
    CLEAR_CONFIRMED = "clear_confirmed"
    PATH_CLEAR = "path_clear"
    LINK_BACK = "link_back"
    CAMERA_BACK = "camera_back"
    PERCEPTION_BACK = "perception_back"
    EGO_MOTION_BACK = "ego_motion_back"


@dataclass(frozen=True, slots=True)
class EventSpec:
    """One row of the table.

    ``text`` is a short phrase for STATUSTEXT and logs. ``edge_of`` makes the event fire on the
    step where that other event stops being active (a *_BACK after its *_LOST).
    """

    effect: Effect
    priority: int  # higher wins; unique, and ordered like EFFECT_ORDER
    text: str
    edge_of: Event | None = None


EVENTS: Mapping[Event, EventSpec] = MappingProxyType(
    {
        Event.NOT_FLYING: EventSpec(Effect.IDLE, 100, "disarmed or landed"),
        Event.PILOT_OVERRIDE: EventSpec(Effect.YIELD, 90, "mode changed by operator"),
        Event.OPERATOR_TIMEOUT: EventSpec(Effect.RETURN, 85, "operator hold timeout"),
        Event.LINK_LOST: EventSpec(Effect.BLIND, 80, "telemetry lost"),
        Event.CAMERA_LOST: EventSpec(Effect.BLIND, 79, "camera lost"),
        Event.PERCEPTION_LOST: EventSpec(Effect.BLIND, 78, "perception stale"),
        Event.EGO_MOTION_LOST: EventSpec(Effect.BLIND, 77, "ego-motion invalid"),
        Event.MODE_NOT_ALLOWED: EventSpec(Effect.BLOCK_ACT, 70, "mode not allowed"),
        Event.HOLD_FAILED: EventSpec(Effect.HOLD_FOR_OPERATOR, 63, "hold command failed"),
        Event.RETRIGGER_LIMIT: EventSpec(Effect.HOLD_FOR_OPERATOR, 62, "retrigger limit"),
        Event.RESUME_FAILED: EventSpec(Effect.HOLD_FOR_OPERATOR, 61, "resume not confirmed"),
        Event.AVOID_FAILED: EventSpec(Effect.HOLD, 53, "sidestep command failed"),
        Event.AVOID_TIMEOUT: EventSpec(Effect.HOLD, 51, "avoid timeout"),
        # Imminent: the configured avoidance at once (action "avoid": the sidestep; a hold
        # does not take the vehicle off a collision course) or, for "hold" and "reroute", a hold.
        Event.THREAT_STOP: EventSpec(Effect.AVOID, 41, "threat imminent"),
        Event.THREAT_AVOID: EventSpec(Effect.AVOID, 40, "threat on path"),
        Event.PATH_BLOCKED: EventSpec(Effect.AVOID, 39, "path blocked"),
        Event.THREAT_CAUTION: EventSpec(Effect.BLOCK_RESUME, 30, "object near path"),
        Event.RESUME_CONFIRMED: EventSpec(Effect.RELEASED, 25, "resume confirmed"),
        Event.CLEAR_CONFIRMED: EventSpec(Effect.RESUME, 20, "path clear"),
        Event.PATH_CLEAR: EventSpec(Effect.NONE, 10, "path clear"),
        Event.LINK_BACK: EventSpec(Effect.NONE, 4, "telemetry back", Event.LINK_LOST),
        Event.CAMERA_BACK: EventSpec(Effect.NONE, 3, "camera back", Event.CAMERA_LOST),
        Event.PERCEPTION_BACK: EventSpec(Effect.NONE, 2, "perception back", Event.PERCEPTION_LOST),
        Event.EGO_MOTION_BACK: EventSpec(Effect.NONE, 1, "ego-motion back", Event.EGO_MOTION_LOST),
    }
)

EDGE_EVENTS: tuple[Event, ...] = tuple(e for e, spec in EVENTS.items() if spec.edge_of is not None)


def by_priority(events: Iterable[Event]) -> tuple[Event, ...]:
    """``events`` from the highest priority to the lowest."""
    return tuple(sorted(events, key=lambda e: EVENTS[e].priority, reverse=True))
