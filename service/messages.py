"""Frozen dataclasses that cross channels, from the camera to the vehicle and back.

Every message carries ``frame_id`` (the camera frame it derives from; -1 where none), the capture
time ``t_capture`` in monotonic seconds, and ``valid``: invalid or stale input propagates as such
and the decision stage turns it into events. Pixel quantities are in pixels of the input frame;
vehicle quantities are NED (north, east, down: negative down is up), as PX4 and MAVSDK use them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera frame, time-stamped (monotonic) at grab."""

    frame_id: int
    t_capture: float
    valid: bool
    image: NDArray[np.uint8]  # (H, W, 3) BGR or (H, W) grey
    source: str = ""


@dataclass(frozen=True, slots=True)
class FlowField:
    """Block optical flow of one frame against the previous one.

    Block (r, c) covers rows ``r*block_px .. (r+1)*block_px`` (the last row/column of blocks is
    clipped at the frame border) and its vector says how the content moved from the previous
    frame to this one: the block's pixels were at ``(x - u, y - v)`` in the previous frame.
    """

    frame_id: int
    t_capture: float
    valid: bool
    u_px: FloatArray  # (rows, cols) px/frame, input-frame pixels
    v_px: FloatArray  # (rows, cols)
    weight: FloatArray  # (rows, cols) in [0, 1]: texture x distinctness of the SAD minimum
    centers_x_px: FloatArray  # (cols,) block centres, input-frame pixels
    centers_y_px: FloatArray  # (rows,)
    block_px: int  # block side in input-frame pixels
    frame_shape: tuple[int, int]  # (H, W) of the input frame
    sad: FloatArray | None = None  # (rows, cols) mean absolute difference at the minimum


@dataclass(frozen=True, slots=True)
class EgoMotion:
    """The camera's own motion as a parametric field fitted to the weighted block flow.

    ``matrix`` maps a point of the current frame to where it was in the previous frame
    (homogeneous, 3x3; an affine fit has last row [0, 0, 1]). ``valid`` is False when the
    frame has too little trustworthy flow (open sky): no motion is invented then.
    """

    model: str  # "translation" | "similarity" | "affine" | "rotation" | "homography" | "none"
    matrix: NDArray[np.float64]
    valid: bool
    support: float  # fraction of the total block weight that the fit kept as inliers
    rms_residual_px: float


@dataclass(frozen=True, slots=True)
class Detection:
    """One object: blocks whose residual speed exceeded the threshold, 8-connected (cue "motion"),
    a spot on a plain background that loomed or drifted against it (cue "appearance"), or a
    confirmed track still present in the motion-compensated difference (cue "change")."""

    bbox_px: tuple[int, int, int, int]  # x, y, w, h in input-frame pixels
    center_px: tuple[float, float]
    velocity_px_per_frame: tuple[float, float]  # mean residual velocity (relative to background)
    direction_deg: float  # atan2(vy, vx), image axes (x right, y down)
    area_blocks: int
    score: float  # mean residual speed over threshold (>= 1 for kept blocks)
    # The object's size in input pixels (square root of its area): from its own pixels where
    # they stand out from the background around it, else from its blocks; 0 before that is known.
    size_px: float = 0.0
    # Its largest extent in input pixels, from its own pixels (as size_px); 0 where they were
    # not told from the background. Looming is measured on it: a bird's span holds as its
    # wings beat, while its area halves.
    span_px: float = 0.0
    # What found it: "motion" (residual flow, the paper's cue), "appearance" (a spot on a
    # plain background that loomed or drifted against it: service/vision/appearance.py) or
    # "change" (a confirmed track's presence in the motion-compensated difference where the
    # motion cue missed it this frame: its box holds the old and new place, so no size).
    cue: str = "motion"


@dataclass(frozen=True, slots=True)
class Detections:
    """Everything the detector found in one frame."""

    frame_id: int
    t_capture: float
    valid: bool
    objects: tuple[Detection, ...]
    threshold_px_per_frame: float
    ego: EgoMotion
    frame_shape: tuple[int, int]


@dataclass(frozen=True, slots=True)
class Track:
    """An object followed over frames; only confirmed tracks are acted on."""

    track_id: int
    bbox_px: tuple[int, int, int, int]
    center_px: tuple[float, float]
    velocity_px_per_frame: tuple[float, float]  # image-plane velocity of the centre
    confirmed: bool
    age_frames: int
    hits: int
    misses: int
    growth_per_frame: float  # d(size)/dt / size, 1/frame; > 0 when looming
    time_to_contact_s: float | None  # size / (d size / dt), where growth is measurable
    last_detection: Detection | None
    size_px: float = 0.0  # the object's size over its recent hits (median), px; 0: unknown


@dataclass(frozen=True, slots=True)
class Tracks:
    """The tracker's output for one frame."""

    frame_id: int
    t_capture: float
    valid: bool
    tracks: tuple[Track, ...]
    frame_shape: tuple[int, int]
    ego_valid: bool = True
    fps: float = 30.0


@dataclass(frozen=True, slots=True)
class Telemetry:
    """The vehicle's state as the adapter last saw it.

    ``t_receive`` is monotonic seconds at the adapter; ``valid`` is False while the link is down.
    """

    t_receive: float
    valid: bool
    link_up: bool
    armed: bool
    in_air: bool
    flight_mode: str  # MAVSDK FlightMode name, e.g. "MISSION", "HOLD", "OFFBOARD", "POSCTL"
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    attitude_deg: tuple[float, float, float]  # roll, pitch, yaw
    altitude_rel_m: float
    mission_current: int = -1
    mission_total: int = 0
    home_lat_lon_alt: tuple[float, float, float] | None = None
    position_lat_lon_alt: tuple[float, float, float] | None = None
    health_ok: bool = True


class CommandKind(enum.StrEnum):
    """What the decision core asks the vehicle adapter to do."""

    VELOCITY_BODY = "velocity_body"  # args: forward_m_s, right_m_s, down_m_s, yawspeed_deg_s
    VELOCITY_NED = "velocity_ned"  # args: north_m_s, east_m_s, down_m_s, yaw_deg
    STOP_SETPOINTS = "stop_setpoints"  # stop our setpoint stream (no stale setpoint left running)
    HOLD = "hold"  # action.hold: hover in place
    GOTO = "goto"  # args: lat_deg, lon_deg, alt_amsl_m, yaw_deg (reroute to an offset point)
    RESUME_MISSION = "resume_mission"  # mission.start_mission, continuing at the interrupted item
    SET_MODE = "set_mode"  # args: mode (hand back to the mode we took control from)
    RETURN_TO_LAUNCH = "return_to_launch"  # configurable failsafe
    STATUSTEXT = "statustext"  # args: text, severity: tell the ground station what we did


@dataclass(frozen=True, slots=True)
class Command:
    """One command; data only, the adapter turns it into MAVSDK calls (or logs it in dry run)."""

    kind: CommandKind
    args: dict[str, Any] = field(default_factory=dict)
    reason: str = ""
    frame_id: int = -1
    t_decided: float = 0.0
