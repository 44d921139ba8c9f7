"""Threat assessment: which confirmed track threatens the potential path, how soon, which way out.

Per confirmed track: its bearing against the potential path (the flight direction; the heading when
hovering or flying away from the camera's view; or a given direction while sidestep holds control),
its line-of-sight (LOS) rate in the world frame (so the vehicle's own rotation does not count),
looming (size growth) and time to contact. A growing object at a steady bearing is on a collision
course wherever it is inside the caution cone (a converging crosser arrives at our path when we
do), and so is one whose bearing sweeps, but too slowly for it to get out of the way: the miss it
predicts (LOS rate x time to contact / angular size, in object sizes, range-free) is small; a
growing object whose bearing sweeps fast for its size and closing speed is crossing and will
pass. AVOID and STOP need ``confirm_frames`` consecutive assessments; until then the track counts
as CAUTION. Pure.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

from service.config import ThreatConfig
from service.decision.geometry import (
    DOWN,
    RIGHT,
    CameraModel,
    Pixel,
    Vec3,
    angle_between_deg,
    body_to_ned,
    cross,
    dot,
    flight_direction_ned,
    heading_ned,
    ned_to_body,
    norm,
    scale,
    sub,
    unit,
)
from service.messages import Telemetry, Track, Tracks

_MIN_OFFSET = 1e-6  # below this the object is dead on the path: escape to the right


class ThreatLevel(enum.IntEnum):
    """Ordered: a larger level is worse."""

    NONE = 0
    CAUTION = 1
    AVOID = 2
    STOP = 3


class PathSource(enum.StrEnum):
    VELOCITY = "velocity"  # the focus of expansion
    HEADING = "heading"  # hovering or flying away from the camera's view
    GIVEN = "given"  # passed in by the caller (the path sidestep will resume along)


@dataclass(frozen=True, slots=True)
class TrackThreat:
    """The assessment of one confirmed track in one frame."""

    track_id: int
    center_px: Pixel
    bearing_body: Vec3  # unit, FRD
    path_angle_deg: float  # between the bearing and the potential path
    in_corridor: bool  # path_angle_deg <= corridor_deg
    in_caution: bool  # path_angle_deg <= caution_deg
    los_rate_deg_s: float  # world-frame bearing rate, smoothed
    growth_per_s: float  # looming: d(size)/dt / size
    time_to_contact_s: float | None
    # the predicted miss in object sizes: LOS rate x time to contact / angular size
    miss_sizes: float | None
    looming: bool  # growth_per_s >= min_growth_per_s
    # looming at a steady bearing (los_rate <= max_los_rate_deg_s) or on a predicted miss
    # within max_miss_sizes
    collision_course: bool
    raw_level: ThreatLevel  # this frame alone
    level: ThreatLevel  # after confirmation over confirm_frames
    streak: int  # consecutive assessments with raw_level >= AVOID
    escape_body: Vec3  # unit, FRD: away from the object, across the path
    reasons: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Assessment:
    """The worst threat in one frame, with everything the state machine needs to act on it."""

    frame_id: int
    t_capture: float
    valid: bool  # False: the tracks were invalid; nothing below was judged
    level: ThreatLevel
    ego_valid: bool = True
    track_id: int | None = None  # the threatening (worst) track
    reasons: tuple[str, ...] = ()
    time_to_contact_s: float | None = None
    escape_body: Vec3 | None = None  # unit, FRD
    bearing_body: Vec3 | None = None  # unit, FRD
    path_ned: Vec3 = (1.0, 0.0, 0.0)  # the potential path used, unit NED
    path_source: PathSource = PathSource.HEADING
    path_px: Pixel | None = None  # where the potential path points in the image (None: behind)
    tracks: tuple[TrackThreat, ...] = ()


@dataclass(frozen=True, slots=True)
class TrackMemory:
    """What one track left behind for the next assessment."""

    track_id: int
    frame_id: int
    t_s: float
    los_rate_ned: Vec3  # d(bearing)/dt fitted over los_window_s, rad/s (its norm: the LOS rate)
    streak: int
    samples: tuple[tuple[float, Vec3], ...] = ()  # (t, bearing) inside los_window_s, oldest first


@dataclass(frozen=True, slots=True)
class ThreatMemory:
    """Per-track state carried between assessments (tracks that ended are dropped)."""

    tracks: tuple[TrackMemory, ...] = ()

    def get(self, track_id: int) -> TrackMemory | None:
        return next((m for m in self.tracks if m.track_id == track_id), None)


def assess(
    tracks: Tracks,
    telemetry: Telemetry,
    camera: CameraModel,
    cfg: ThreatConfig,
    memory: ThreatMemory,
    *,
    path_ned: Vec3 | None = None,
) -> tuple[Assessment, ThreatMemory]:
    """Assess every confirmed track against the potential path; return the worst and the memory.

    ``path_ned`` fixes the potential path (unit NED); the decide stage passes
    ``MachineState.path_ned`` while sidestep holds control, so that "clear" means clear along the
    path the vehicle will resume on, not along the sidestep's own motion.
    Invalid tracks give an invalid assessment and leave the memory as it was.
    """
    camera = camera.scaled_to(tracks.frame_shape)
    path, source = _potential_path(telemetry, camera, cfg, path_ned)
    attitude = telemetry.attitude_deg
    path_body = ned_to_body(path, attitude)
    base = Assessment(
        frame_id=tracks.frame_id,
        t_capture=tracks.t_capture,
        valid=tracks.valid,
        level=ThreatLevel.NONE,
        ego_valid=tracks.ego_valid,
        path_ned=path,
        path_source=source,
        path_px=camera.bearing_to_pixel(path_body),
    )
    if not tracks.valid:
        return replace(base, reasons=("tracks invalid",)), memory

    view = _View(tracks, attitude, camera, cfg, path_body)
    threats: list[TrackThreat] = []
    remembered: list[TrackMemory] = []
    for track in tracks.tracks:
        if not track.confirmed:
            continue
        threat, mem = _assess_track(track, memory.get(track.track_id), view)
        threats.append(threat)
        remembered.append(mem)
    new_memory = ThreatMemory(tuple(remembered))
    if not threats:
        return replace(base, reasons=("no confirmed tracks",)), new_memory

    worst = max(threats, key=_severity)
    assessment = replace(
        base,
        level=worst.level,
        track_id=worst.track_id,
        reasons=worst.reasons,
        time_to_contact_s=worst.time_to_contact_s,
        escape_body=worst.escape_body,
        bearing_body=worst.bearing_body,
        tracks=tuple(threats),
    )
    return assessment, new_memory


def escape_direction(bearing_body: Vec3, path_body: Vec3) -> Vec3:
    """Unit direction across the path, away from the object (left of the path -> right, above ->
    down); an object dead on the path sends us right."""
    along = scale(path_body, dot(bearing_body, path_body))
    offset = sub(bearing_body, along)  # where the object sits relative to the path
    if norm(offset) > _MIN_OFFSET:
        return unit(scale(offset, -1.0))
    right_of_path = cross(DOWN, path_body)
    return unit(right_of_path) if norm(right_of_path) > _MIN_OFFSET else RIGHT


def _potential_path(
    telemetry: Telemetry, camera: CameraModel, cfg: ThreatConfig, given: Vec3 | None
) -> tuple[Vec3, PathSource]:
    if given is not None:
        return unit(given), PathSource.GIVEN
    flight = flight_direction_ned(telemetry.velocity_ned_m_s, cfg.min_path_speed_m_s)
    if flight is not None and camera.sees(ned_to_body(flight, telemetry.attitude_deg)):
        return flight, PathSource.VELOCITY
    return heading_ned(telemetry.attitude_deg[2]), PathSource.HEADING


@dataclass(frozen=True, slots=True)
class _View:
    """What every track of one frame is judged against."""

    tracks: Tracks
    attitude_deg: tuple[float, float, float]
    camera: CameraModel
    cfg: ThreatConfig
    path_body: Vec3


def _assess_track(
    track: Track, prev: TrackMemory | None, view: _View
) -> tuple[TrackThreat, TrackMemory]:
    cfg, tracks = view.cfg, view.tracks
    bearing_body = view.camera.pixel_to_bearing(*track.center_px)
    bearing_ned = body_to_ned(bearing_body, view.attitude_deg)
    angle_deg = angle_between_deg(bearing_body, view.path_body)
    in_corridor = angle_deg <= cfg.corridor_deg
    in_caution = angle_deg <= cfg.caution_deg

    t_s = _now_s(prev, tracks)
    samples = _samples(prev, t_s, bearing_ned, cfg.los_window_s)
    los_rate_ned = _los_rate_ned(track, samples, prev, view)
    los_rate_deg_s = math.degrees(norm(los_rate_ned))

    growth_per_s = track.growth_per_frame * tracks.fps
    ttc_s = track.time_to_contact_s
    if ttc_s is None and growth_per_s > 0.0:
        ttc_s = 1.0 / growth_per_s
    looming = growth_per_s > 0.0 and growth_per_s >= cfg.min_growth_per_s
    miss = _miss_sizes(track, los_rate_ned, ttc_s, view.camera)
    steady = los_rate_deg_s <= cfg.max_los_rate_deg_s
    collision = looming and (steady or (miss is not None and miss <= cfg.max_miss_sizes))

    if not in_caution:
        raw = ThreatLevel.NONE
    elif collision and ttc_s is not None and ttc_s <= cfg.stop_ttc_s:
        raw = ThreatLevel.STOP
    elif collision and ttc_s is not None and ttc_s <= cfg.avoid_ttc_s:
        raw = ThreatLevel.AVOID
    elif in_corridor or looming:
        raw = ThreatLevel.CAUTION
    else:
        raw = ThreatLevel.NONE

    streak = (prev.streak if prev is not None else 0) + 1 if raw >= ThreatLevel.AVOID else 0
    level = raw
    if raw >= ThreatLevel.AVOID and streak < cfg.confirm_frames:
        level = ThreatLevel.CAUTION

    where = "on path" if in_corridor else ("near path" if in_caution else "off path")
    reasons = [f"trk {track.track_id} {where} {angle_deg:.0f}deg"]
    if looming:
        reasons.append(f"closing ttc {ttc_s:.1f}s" if ttc_s is not None else "closing")
    if in_caution:
        sweep = "steady bearing" if steady else ("converging" if collision else "crossing")
        reasons.append(f"{sweep} {los_rate_deg_s:.1f}deg/s")
        if miss is not None and looming:
            reasons.append(f"miss {miss:.1f} sizes")
    if level < raw:
        reasons.append(f"confirming {streak}/{cfg.confirm_frames}")

    threat = TrackThreat(
        track_id=track.track_id,
        center_px=track.center_px,
        bearing_body=bearing_body,
        path_angle_deg=angle_deg,
        in_corridor=in_corridor,
        in_caution=in_caution,
        los_rate_deg_s=los_rate_deg_s,
        growth_per_s=growth_per_s,
        time_to_contact_s=ttc_s,
        miss_sizes=miss,
        looming=looming,
        collision_course=collision,
        raw_level=raw,
        level=level,
        streak=streak,
        escape_body=escape_direction(bearing_body, view.path_body),
        reasons=tuple(reasons),
    )
    mem = TrackMemory(
        track_id=track.track_id,
        frame_id=tracks.frame_id,
        t_s=t_s,
        los_rate_ned=los_rate_ned,
        streak=streak,
        samples=samples,
    )
    return threat, mem


def _miss_sizes(
    track: Track, los_rate_ned: Vec3, ttc_s: float | None, camera: CameraModel
) -> float | None:
    """How far (in its own sizes) the object will pass: with relative speed v across and
    along the line of sight at range R, the LOS rate is v_across / R, the time to contact
    R / v_along and the angular size S / R, so LOS rate x TTC / angular size = miss / S,
    whatever R is. None without a time to contact. A track without a measured size (one
    recorded before sizes were) is judged by its box."""
    if ttc_s is None:
        return None
    size_px = (
        track.size_px
        if track.size_px > 0.0
        else math.sqrt(max(track.bbox_px[2] * track.bbox_px[3], 1))
    )
    angular_size = size_px / camera.fx_px
    return norm(los_rate_ned) * ttc_s / angular_size


def _los_rate_ned(
    track: Track, samples: tuple[tuple[float, Vec3], ...], prev: TrackMemory | None, view: _View
) -> Vec3:
    """World-frame bearing rate (rad/s): the least-squares slope of the bearing over the last
    ``los_window_s`` (a centre jitters by a pixel or two from frame to frame: a difference of two
    frames turns that into tens of degrees per second).

    The first sight has no previous bearing: the track's image velocity over one frame stands in
    (it includes the vehicle's own rotation, which the later, world-frame fits do not).
    """
    if len(samples) < 2:
        bearing_ned = samples[-1][1]
        x, y = track.center_px
        vx, vy = track.velocity_px_per_frame
        before_body = view.camera.pixel_to_bearing(x - vx, y - vy)
        before_ned = body_to_ned(before_body, view.attitude_deg)
        return scale(sub(bearing_ned, before_ned), view.tracks.fps)
    n = len(samples)
    mean_t = sum(t for t, _ in samples) / n
    den = sum((t - mean_t) ** 2 for t, _ in samples)
    if den <= 0.0:
        return prev.los_rate_ned if prev is not None else (0.0, 0.0, 0.0)
    slope = [sum((t - mean_t) * b[axis] for t, b in samples) / den for axis in range(3)]
    return (slope[0], slope[1], slope[2])


def _samples(
    prev: TrackMemory | None, now_s: float, bearing_ned: Vec3, window_s: float
) -> tuple[tuple[float, Vec3], ...]:
    """The track's recent bearings with this frame's, oldest first, inside ``window_s``."""
    older = prev.samples if prev is not None else ()
    return tuple((t, b) for t, b in (*older, (now_s, bearing_ned)) if now_s - t <= window_s)


def _now_s(prev: TrackMemory | None, tracks: Tracks) -> float:
    """This frame's time on the track's clock: the capture time, else counted from frame ids."""
    dt_s = _dt_s(prev, tracks)
    if prev is None or dt_s is None:
        return tracks.t_capture
    return prev.t_s + dt_s


def _dt_s(prev: TrackMemory | None, tracks: Tracks) -> float | None:
    """Time since the previous assessment of a track: capture times, else frame ids and fps."""
    if prev is None:
        return None
    dt_s = tracks.t_capture - prev.t_s
    if dt_s > 0.0:
        return dt_s
    frames = tracks.frame_id - prev.frame_id
    return frames / tracks.fps if frames > 0 else None


def _severity(threat: TrackThreat) -> tuple[int, float, float]:
    # Worst level first; then the soonest contact; then the closest to the path.
    ttc = threat.time_to_contact_s if threat.time_to_contact_s is not None else math.inf
    return (int(threat.level), -ttc, -threat.path_angle_deg)
