"""Threat assessment: path corridor, line-of-sight rate, looming, confirmation, escape direction."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from service.config import CameraConfig, ThreatConfig
from service.decision.geometry import CameraModel
from service.decision.threat import (
    Assessment,
    PathSource,
    ThreatLevel,
    ThreatMemory,
    assess,
    escape_direction,
)
from service.messages import Telemetry, Track, Tracks

FPS = 30.0
CAM = CameraModel.from_config(CameraConfig())  # 640 x 480, hfov 70 deg
CX, CY = CAM.cx_px, CAM.cy_px
CFG = ThreatConfig()


def _track(
    center: tuple[float, float] = (CX, CY),
    ttc_s: float | None = 4.0,
    velocity: tuple[float, float] = (0.0, 0.0),
    track_id: int = 1,
    confirmed: bool = True,
) -> Track:
    growth = 0.0 if ttc_s is None else 1.0 / (ttc_s * FPS)
    x, y = center
    return Track(
        track_id=track_id,
        bbox_px=(int(x) - 5, int(y) - 5, 10, 10),
        center_px=center,
        velocity_px_per_frame=velocity,
        confirmed=confirmed,
        age_frames=10,
        hits=10,
        misses=0,
        growth_per_frame=growth,
        time_to_contact_s=ttc_s,
        last_detection=None,
    )


def _tracks(*tracks: Track, frame_id: int = 0, valid: bool = True) -> Tracks:
    return Tracks(frame_id, frame_id / FPS, valid, tracks, (480, 640), fps=FPS)


def _telemetry(
    velocity: tuple[float, float, float] = (5.0, 0.0, 0.0),
    attitude: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Telemetry:
    return Telemetry(
        t_receive=0.0,
        valid=True,
        link_up=True,
        armed=True,
        in_air=True,
        flight_mode="MISSION",
        position_ned_m=(0.0, 0.0, -20.0),
        velocity_ned_m_s=velocity,
        attitude_deg=attitude,
        altitude_rel_m=20.0,
    )


def _run(frames: list[Tracks], telemetry: Telemetry | None = None) -> list[Assessment]:
    memory = ThreatMemory()
    out = []
    for tracks in frames:
        a, memory = assess(tracks, telemetry or _telemetry(), CAM, CFG, memory)
        out.append(a)
    return out


def test_head_on_object_goes_avoid_then_stop() -> None:
    """A looming object on the path at a steady bearing: AVOID, then STOP as ttc shrinks."""
    ttcs = [5.0 - 0.1 * k for k in range(30)]  # 5.0 s down to 2.1 s
    levels = [
        a.level for a in _run([_tracks(_track(ttc_s=t), frame_id=k) for k, t in enumerate(ttcs)])
    ]
    first_avoid = levels.index(ThreatLevel.AVOID)
    first_stop = levels.index(ThreatLevel.STOP)
    assert first_avoid == CFG.confirm_frames - 1
    assert ttcs[first_stop] <= CFG.stop_ttc_s < ttcs[first_stop - 1]
    assert all(lv == ThreatLevel.AVOID for lv in levels[first_avoid:first_stop])
    assert all(lv == ThreatLevel.STOP for lv in levels[first_stop:])


def test_head_on_object_is_on_collision_course() -> None:
    """Steady bearing while growing is a collision course inside the corridor."""
    a = _run([_tracks(_track(), frame_id=k) for k in range(3)])[-1]
    t = a.tracks[0]
    assert t.in_corridor
    assert t.looming
    assert t.los_rate_deg_s == pytest.approx(0.0, abs=1e-9)
    assert t.collision_course


def test_far_off_axis_object_is_none() -> None:
    """A looming object well outside the caution cone is no threat."""
    a = _run([_tracks(_track(center=(5.0, CY), ttc_s=2.0), frame_id=k) for k in range(5)])[-1]
    assert a.tracks[0].path_angle_deg > CFG.caution_deg
    assert a.level is ThreatLevel.NONE


def test_crossing_object_is_not_collision_course() -> None:
    """An object sweeping across the image fast is crossing, not closing on us: at most CAUTION."""
    frames = [
        _tracks(
            _track(center=(CX - 40.0 + 8.0 * k, CY), ttc_s=3.0, velocity=(8.0, 0.0)), frame_id=k
        )
        for k in range(10)
    ]
    out = _run(frames)
    assert all(not a.tracks[0].collision_course for a in out)
    assert all(a.tracks[0].los_rate_deg_s > CFG.max_los_rate_deg_s for a in out)
    assert max(a.level for a in out) is ThreatLevel.CAUTION


def test_avoid_needs_confirm_frames() -> None:
    """AVOID only after confirm_frames consecutive AVOID-worthy assessments; CAUTION before."""
    cfg = ThreatConfig(confirm_frames=4)
    memory = ThreatMemory()
    levels = []
    for k in range(5):
        a, memory = assess(_tracks(_track(), frame_id=k), _telemetry(), CAM, cfg, memory)
        levels.append(a.level)
    assert levels == [ThreatLevel.CAUTION] * 3 + [ThreatLevel.AVOID] * 2
    assert any("confirming" in r for r in _run([_tracks(_track())])[0].reasons)


def test_confirmation_restarts_after_a_break() -> None:
    """One frame without the threat resets the count of consecutive frames."""
    frames = [_tracks(_track(), frame_id=0), _tracks(_track(), frame_id=1)]
    frames.append(_tracks(_track(ttc_s=None), frame_id=2))  # not looming for a frame
    frames += [_tracks(_track(), frame_id=k) for k in (3, 4, 5)]
    levels = [a.level for a in _run(frames)]
    assert levels[:5] == [ThreatLevel.CAUTION] * 5
    assert levels[5] is ThreatLevel.AVOID


def test_unconfirmed_tracks_are_ignored() -> None:
    """A track the tracker has not confirmed is never assessed."""
    a = _run([_tracks(_track(confirmed=False), frame_id=k) for k in range(5)])[-1]
    assert a.level is ThreatLevel.NONE
    assert a.tracks == ()


def test_invalid_tracks_give_an_invalid_assessment_and_keep_memory() -> None:
    """Invalid input is not judged; the memory of the tracks is left as it was."""
    memory = assess(_tracks(_track()), _telemetry(), CAM, CFG, ThreatMemory())[1]
    a, after = assess(_tracks(_track(), frame_id=1, valid=False), _telemetry(), CAM, CFG, memory)
    assert not a.valid
    assert a.level is ThreatLevel.NONE
    assert after == memory


def test_memory_drops_ended_tracks() -> None:
    """A track missing from the frame leaves the memory."""
    memory = assess(
        _tracks(_track(track_id=1), _track(track_id=2)), _telemetry(), CAM, CFG, ThreatMemory()
    )[1]
    memory = assess(_tracks(_track(track_id=2), frame_id=1), _telemetry(), CAM, CFG, memory)[1]
    assert memory.get(1) is None
    assert memory.get(2) is not None


def test_escape_is_right_for_an_object_left_of_the_path() -> None:
    """An object left of the path sends the escape to the right."""
    e = _run([_tracks(_track(center=(CX - 30.0, CY)))])[0].escape_body
    assert e is not None
    assert e[1] > 0.9


def test_escape_is_down_for_an_object_above_the_path() -> None:
    """An object above the path sends the escape down."""
    e = _run([_tracks(_track(center=(CX, CY - 30.0)))])[0].escape_body
    assert e is not None
    assert e[2] > 0.9


def test_escape_is_right_for_an_object_dead_ahead() -> None:
    """With no offset to get away from, the escape is to the right of the path."""
    assert escape_direction((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0))


def test_escape_is_across_the_path() -> None:
    """The escape has no component along the path."""
    e = escape_direction((0.9, -0.3, -0.2), (1.0, 0.0, 0.0))
    assert e[0] == pytest.approx(0.0, abs=1e-12)


def test_hovering_judges_against_the_heading() -> None:
    """Without a flight direction, the potential path is the heading."""
    a = _run([_tracks(_track())], _telemetry(velocity=(0.0, 0.0, 0.0)))[0]
    assert a.path_source is PathSource.HEADING
    assert a.tracks[0].in_corridor


def test_flying_sideways_moves_the_path_off_the_image_centre() -> None:
    """Flying east with the nose north, an object ahead of the nose is off the path."""
    a = _run([_tracks(_track())], _telemetry(velocity=(0.0, 5.0, 0.0)))[0]
    assert a.path_source is PathSource.HEADING  # east is outside the forward camera's view
    a = _run([_tracks(_track())], _telemetry(velocity=(5.0, 3.0, 0.0)))[0]
    assert a.path_source is PathSource.VELOCITY
    assert a.tracks[0].path_angle_deg == pytest.approx(30.96, abs=0.01)
    assert not a.tracks[0].in_caution


def test_given_path_overrides_the_velocity() -> None:
    """A path passed in (the one sidestep will resume along) replaces the flight direction."""
    tracks = _tracks(_track())
    tel = _telemetry(velocity=(0.0, 3.0, 0.0))  # sidestepping right
    a, _ = assess(tracks, tel, CAM, CFG, ThreatMemory(), path_ned=(1.0, 0.0, 0.0))
    assert a.path_source is PathSource.GIVEN
    assert a.tracks[0].in_corridor


def test_los_rate_ignores_the_vehicle_yawing() -> None:
    """An object fixed in the world while the vehicle yaws has a near-zero line-of-sight rate."""
    memory = ThreatMemory()
    fx = CAM.fx_px
    for k in range(10):
        yaw_deg = 0.5 * k  # the nose turns right: the object drifts left in the image
        x = CX - fx * math.tan(math.radians(yaw_deg))
        tel = _telemetry(velocity=(0.0, 0.0, 0.0), attitude=(0.0, 0.0, yaw_deg))
        a, memory = assess(_tracks(_track(center=(x, CY)), frame_id=k), tel, CAM, CFG, memory)
    assert a.tracks[0].los_rate_deg_s < 0.5  # the image sweep alone is 15 deg/s


def test_los_rate_falls_back_to_frame_ids_and_fps() -> None:
    """With equal capture times the bearing change is timed by frame ids and Tracks.fps."""
    memory = ThreatMemory()
    fx = CAM.fx_px
    rates = []
    for k in range(3):
        tracks = Tracks(
            k, 0.0, True, (_track(center=(CX + k, CY), velocity=(1.0, 0.0)),), (480, 640), fps=FPS
        )
        a, memory = assess(tracks, _telemetry(), CAM, CFG, memory)
        rates.append(a.tracks[0].los_rate_deg_s)
    expected = math.degrees(math.atan(1.0 / fx)) * FPS
    assert rates[-1] == pytest.approx(expected, rel=0.01)


def test_ttc_comes_from_growth_when_the_tracker_gives_none() -> None:
    """time_to_contact_s = 1 / growth rate when the track carries only growth."""
    t = replace(_track(ttc_s=3.0), time_to_contact_s=None)
    a = _run([_tracks(t)])[0]
    assert a.time_to_contact_s == pytest.approx(3.0)


def test_worst_track_is_reported() -> None:
    """The overall assessment names the most threatening track."""
    near = _track(track_id=7, ttc_s=2.0)
    far = _track(track_id=8, center=(CX + 60.0, CY), ttc_s=None)
    a = _run([_tracks(near, far, frame_id=k) for k in range(3)])[-1]
    assert a.level is ThreatLevel.STOP
    assert a.track_id == 7
    assert a.time_to_contact_s == pytest.approx(2.0)


def test_object_in_corridor_not_closing_is_caution() -> None:
    """Something on the path that does not loom is watched (CAUTION), not avoided."""
    a = _run([_tracks(_track(ttc_s=None), frame_id=k) for k in range(5)])[-1]
    assert a.level is ThreatLevel.CAUTION


def test_frame_size_is_taken_from_the_tracks() -> None:
    """Tracks of a half-size frame are judged with the camera scaled to it."""
    t = _track(center=((CX + 0.5) / 2.0 - 0.5, (CY + 0.5) / 2.0 - 0.5))
    tracks = Tracks(0, 0.0, True, (t,), (240, 320), fps=FPS)
    a, _ = assess(tracks, _telemetry(), CAM, CFG, ThreatMemory())
    assert a.tracks[0].path_angle_deg == pytest.approx(0.0, abs=1e-6)


def test_los_rate_is_fitted_through_centre_jitter() -> None:
    """A world-fixed object whose centre jitters by a few pixels from frame to frame (a
    block-quantised centre) has a line-of-sight rate near zero, not tens of degrees per second."""
    memory = ThreatMemory()
    rates = []
    for k in range(30):
        x = CX + (3.0 if k % 2 else -3.0)
        a, memory = assess(
            _tracks(_track(center=(x, CY)), frame_id=k), _telemetry(), CAM, CFG, memory
        )
        rates.append(a.tracks[0].los_rate_deg_s)
    frame_to_frame = math.degrees(math.atan(6.0 / CAM.fx_px)) * FPS
    assert frame_to_frame > 10.0
    assert max(rates[int(CFG.los_window_s * FPS) :]) < 0.1 * frame_to_frame
    assert a.tracks[0].collision_course


def test_los_rate_follows_a_steady_sweep() -> None:
    """A bearing that sweeps steadily gives its rate, whatever the window."""
    memory = ThreatMemory()
    rate_deg_s = 6.0
    for k in range(30):
        angle = math.radians(rate_deg_s * k / FPS)
        x = CX + CAM.fx_px * math.tan(angle)
        a, memory = assess(
            _tracks(_track(center=(x, CY)), frame_id=k), _telemetry(), CAM, CFG, memory
        )
    assert a.tracks[0].los_rate_deg_s == pytest.approx(rate_deg_s, rel=0.05)
    assert not a.tracks[0].collision_course


def _sweeping(size_px: float, ttc_s: float, rate_deg_s: float = 6.0) -> Assessment:
    """A looming track of ``size_px`` whose bearing sweeps steadily at ``rate_deg_s``."""
    memory = ThreatMemory()
    for k in range(30):
        x = CX + CAM.fx_px * math.tan(math.radians(rate_deg_s * k / FPS))
        track = replace(_track(center=(x, CY), ttc_s=ttc_s), size_px=size_px)
        a, memory = assess(_tracks(track, frame_id=k), _telemetry(), CAM, CFG, memory)
    return a


def test_a_close_object_sweeping_slowly_for_its_size_is_on_collision_course() -> None:
    """LOS rate x time to contact / angular size is the miss in object sizes: a large (close)
    object whose bearing sweeps 6 deg/s with 1.5 s to contact passes within two of its sizes."""
    t = _sweeping(size_px=40.0, ttc_s=1.5).tracks[0]
    expected = math.radians(6.0) * 1.5 / (40.0 / CAM.fx_px)
    assert t.los_rate_deg_s > CFG.max_los_rate_deg_s
    assert t.miss_sizes == pytest.approx(expected, rel=0.05)
    assert t.miss_sizes < CFG.max_miss_sizes
    assert t.collision_course
    assert t.level is ThreatLevel.STOP
    assert any("miss" in r for r in t.reasons)


def test_a_small_object_sweeping_at_the_same_rate_passes_wide() -> None:
    """The same sweep and time to contact on an object an eighth the size (eight times as far)
    predicts a miss of many sizes: crossing, not a collision course."""
    t = _sweeping(size_px=5.0, ttc_s=1.5).tracks[0]
    assert t.miss_sizes is not None
    assert t.miss_sizes > CFG.max_miss_sizes
    assert not t.collision_course
    assert t.level is ThreatLevel.CAUTION


def test_the_miss_criterion_can_be_turned_off() -> None:
    """max_miss_sizes = 0 leaves only the steady-bearing rule."""
    memory = ThreatMemory()
    cfg = CFG.model_copy(update={"max_miss_sizes": 0.0})
    for k in range(30):
        x = CX + CAM.fx_px * math.tan(math.radians(6.0 * k / FPS))
        track = replace(_track(center=(x, CY), ttc_s=1.5), size_px=40.0)
        a, memory = assess(_tracks(track, frame_id=k), _telemetry(), CAM, cfg, memory)
    assert not a.tracks[0].collision_course


def test_without_a_size_the_miss_uses_the_box() -> None:
    """A track with no measured size (size_px 0) is judged by its box."""
    t = _sweeping(size_px=0.0, ttc_s=1.5).tracks[0]
    assert t.miss_sizes == pytest.approx(math.radians(6.0) * 1.5 / (10.0 / CAM.fx_px), rel=0.05)
