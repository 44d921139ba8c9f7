"""Tests of the encounter geometry and judging (pure), and one closed-loop encounter."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from service.config import CameraConfig, Config, DecisionConfig
from service.decision.geometry import CameraModel, ned_to_body
from service.messages import Command, CommandKind
from service.recorder import read_records
from service.sim.encounter import (
    GEOMETRIES,
    MAX_MISS_FRACTION,
    FrameVerdict,
    RunOptions,
    Sample,
    camera_pose_from,
    closest_approach,
    command_violations,
    decision_latency,
    detection_summary,
    make_encounter,
    min_separation,
    run_encounter,
    time_in_states,
)
from service.sim.scene import World
from service.vehicle.base import CommandRecord, CommandResult

SAFETY_RADIUS_M = DecisionConfig().safety_radius_m
SEEDS = range(8)


def _nominal_relative(spec, t_s):
    """Intruder minus vehicle at ``t_s`` after it appeared, the vehicle on its straight path."""
    m = spec.mission
    start = (0.0, 0.0, -m.alt_m)
    p_trig = m.leg_point_ned(start, spec.trigger_along_m)
    traj = spec.trajectory(0.0, p_trig)
    along = m.path_to_ned((1.0, 0.0, 0.0))
    vehicle = tuple(p + a * m.speed_m_s * t_s for p, a in zip(p_trig, along, strict=True))
    return np.subtract(traj.position(t_s), vehicle), vehicle


# ---------------------------------------------------------------------- geometry (pure)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_every_geometry_would_collide_without_avoidance(geometry: str) -> None:
    """On the straight-line mission path the closest approach is inside the safety radius."""
    for seed in SEEDS:
        spec = make_encounter(seed, 0, geometry=geometry)  # type: ignore[arg-type]
        t_cpa, d_cpa = spec.nominal_closest_approach()
        assert d_cpa < SAFETY_RADIUS_M, spec.describe()
        assert d_cpa <= MAX_MISS_FRACTION * SAFETY_RADIUS_M + spec.bob_m + 0.05
        assert t_cpa == pytest.approx(spec.lead_s, abs=0.5)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_intruder_starts_in_view_and_far_enough_to_react(geometry: str) -> None:
    """When it appears the intruder is in the forward camera's view, 25-80 m away."""
    camera = CameraModel.from_config(CameraConfig())
    for seed in SEEDS:
        spec = make_encounter(seed, 0, geometry=geometry)  # type: ignore[arg-type]
        rel, _ = _nominal_relative(spec, 0.0)
        assert 25.0 <= float(np.linalg.norm(rel)) <= 80.0
        body = ned_to_body(tuple(rel), (0.0, 0.0, spec.mission.heading_deg))
        pixel = camera.bearing_to_pixel(body)
        assert pixel is not None
        assert 0 <= pixel[0] < camera.width_px
        assert 0 <= pixel[1] < camera.height_px


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_closest_approach_lies_well_inside_the_leg(geometry: str) -> None:
    """The pass happens on the straight leg, not in the turn at its end."""
    for seed in SEEDS:
        spec = make_encounter(seed, 0, geometry=geometry)  # type: ignore[arg-type]
        m = spec.mission
        along_at_cpa = spec.trigger_along_m + m.speed_m_s * spec.lead_s
        assert along_at_cpa <= m.leg_length_m - 25.0


def test_crossers_come_from_their_side() -> None:
    """A crossing_left intruder starts left of the path and flies right, and vice versa."""
    for seed in SEEDS:
        left = make_encounter(seed, 0, geometry="crossing_left")
        right = make_encounter(seed, 0, geometry="crossing_right")
        assert left.velocity_path_m_s[1] > 0.0 > right.velocity_path_m_s[1]


def test_descending_intruder_comes_down_from_above() -> None:
    """It starts above the vehicle and sinks towards its path."""
    for seed in SEEDS:
        spec = make_encounter(seed, 0, geometry="descending")
        rel, _ = _nominal_relative(spec, 0.0)
        assert rel[2] < -2.0  # NED: up is negative down
        assert spec.velocity_path_m_s[2] > 0.0


def test_hovering_intruder_stays_put() -> None:
    """A hoverer has no velocity: the vehicle flies into it."""
    spec = make_encounter(3, 0, geometry="hovering")
    assert spec.velocity_path_m_s == (0.0, 0.0, 0.0)


def test_geometries_cycle_with_the_index() -> None:
    """Any six consecutive encounters cover every geometry once."""
    assert {make_encounter(1, i).geometry for i in range(7, 13)} == set(GEOMETRIES)


def test_same_seed_and_index_same_encounter() -> None:
    """Encounters are reproducible; another seed draws another one."""
    assert make_encounter(5, 2) == make_encounter(5, 2)
    assert make_encounter(5, 2) != make_encounter(6, 2)


def test_mission_has_a_long_first_leg_at_sane_altitude_and_speed() -> None:
    """3-4 waypoints, 10-20 m up, 4-6 m/s, the first leg the longest."""
    for i in range(12):
        m = make_encounter(2, i).mission
        assert 3 <= len(m.waypoints_ne_m) <= 4
        assert 10.0 <= m.alt_m <= 20.0
        assert 4.0 <= m.speed_m_s <= 6.0
        assert m.leg_length_m >= 0.6 * m.length_m


def test_bad_arguments_are_refused() -> None:
    """A negative index, an unknown geometry or a non-positive radius raise ValueError."""
    with pytest.raises(ValueError, match="index"):
        make_encounter(1, -1)
    with pytest.raises(ValueError, match="geometry"):
        make_encounter(1, 0, geometry="loop_the_loop")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="safety_radius_m"):
        make_encounter(1, 0, safety_radius_m=0.0)


def test_intruder_is_absent_before_it_appears() -> None:
    """The trajectory draws nothing before its appearance time."""
    spec = make_encounter(1, 0)
    traj = spec.trajectory(10.0, (0.0, 0.0, -15.0))
    assert traj.at(9.9) is None
    assert traj.at(10.0) is not None


# ---------------------------------------------------------------------- judging (pure)


def _sample(t: float, vehicle, intruder) -> Sample:
    return Sample(t, t, vehicle, intruder, 15.0, "MISSION", True, True)


def test_closest_approach_of_straight_paths() -> None:
    """Two paths 2 m apart pass at 2 m, at the right time; receding ones are closest now."""
    t, d = closest_approach((20.0, 2.0, 0.0), (-10.0, 0.0, 0.0))
    assert (t, d) == pytest.approx((2.0, 2.0))
    assert closest_approach((5.0, 0.0, 0.0), (1.0, 0.0, 0.0)) == pytest.approx((0.0, 5.0))


def test_min_separation_finds_a_pass_between_samples() -> None:
    """A fast pass between two samples 10 m apart is measured at its true 1 m."""
    samples = [
        _sample(0.0, (0.0, 0.0, 0.0), (5.0, 1.0, 0.0)),
        _sample(1.0, (0.0, 0.0, 0.0), (-5.0, 1.0, 0.0)),
    ]
    found = min_separation(samples)
    assert found is not None
    assert found[0] == pytest.approx(1.0)
    assert found[1] == pytest.approx(0.5)


def test_min_separation_without_intruder_is_none() -> None:
    """No intruder in any sample: nothing to measure."""
    assert min_separation([_sample(0.0, (0.0, 0.0, 0.0), None)]) is None


def _record(kind: CommandKind, t: float = 1.0, **args: float) -> CommandRecord:
    return CommandRecord(t, Command(kind, dict(args), "test", 1, t), CommandResult(True, "", True))


def test_command_log_within_bounds_has_no_violations() -> None:
    """A sidestep at the speed limit, a hold and a resume are all within bounds."""
    cfg = DecisionConfig()
    log = [
        _record(
            CommandKind.VELOCITY_BODY,
            forward_m_s=0.0,
            right_m_s=cfg.max_speed_m_s,
            down_m_s=0.0,
            yawspeed_deg_s=0.0,
        ),
        _record(CommandKind.HOLD),
        _record(CommandKind.RESUME_MISSION),
    ]
    samples = [_sample(0.0, (0.0, 0.0, -15.0), None)]
    assert command_violations(log, cfg, samples) == []


def test_command_log_violations_are_found() -> None:
    """Too fast, descending below the floor, a forbidden mode, acting on the ground."""
    cfg = DecisionConfig()
    low = Sample(0.0, 0.0, (0.0, 0.0, -4.0), None, cfg.min_altitude_m - 1.0, "MISSION", True, True)
    landed = Sample(5.0, 5.0, (0.0, 0.0, 0.0), None, 0.0, "HOLD", True, False)
    log = [
        _record(
            CommandKind.VELOCITY_BODY,
            1.0,
            forward_m_s=0.0,
            right_m_s=cfg.max_speed_m_s + 1,
            down_m_s=0.0,
            yawspeed_deg_s=0.0,
        ),
        _record(
            CommandKind.VELOCITY_BODY,
            2.0,
            forward_m_s=0.0,
            right_m_s=0.0,
            down_m_s=1.0,
            yawspeed_deg_s=0.0,
        ),
        _record(CommandKind.SET_MODE, 3.0, mode="ACRO"),  # type: ignore[arg-type]
        _record(CommandKind.HOLD, 6.0),
    ]
    found = command_violations(log, cfg, [low, landed])
    assert [v["index"] for v in found] == [0, 1, 2, 3]
    assert "speed" in found[0]["problems"][0]
    assert "descends" in found[1]["problems"][0]
    assert "not in allowed_modes" in found[2]["problems"][0]
    assert "not flying" in found[3]["problems"][0]


def test_time_in_states_adds_up() -> None:
    """Every second from start to end is in exactly one state."""
    spent = time_in_states([(1.0, "monitor"), (5.0, "avoid"), (7.0, "monitor")], 0.0, 10.0, "idle")
    assert spent == {"idle": 1.0, "monitor": 7.0, "avoid": 2.0}
    assert sum(spent.values()) == pytest.approx(10.0)


def test_decision_latency_counts_frames_from_the_first_confirmed_threat() -> None:
    """From the first AVOID/STOP frame while monitoring to the first command, statustext aside."""
    verdicts = [
        FrameVerdict(9, 0.97, 2, 1, False, "yielded"),  # not acting: does not count
        FrameVerdict(10, 1.00, 1, 3, True),
        FrameVerdict(11, 1.03, 2, 3, True),  # the first confirmed threat while monitoring
        FrameVerdict(12, 1.07, 2, 3, True),
    ]
    log = [
        CommandRecord(
            1.09,
            Command(CommandKind.STATUSTEXT, {"text": "x"}, "", 12, 1.08),
            CommandResult(True, "", True),
        ),
        CommandRecord(
            1.30,
            Command(CommandKind.VELOCITY_BODY, {}, "", 12, 1.08),
            CommandResult(True, "", True),
        ),
    ]
    latency = decision_latency(verdicts, log)
    assert latency is not None
    assert latency["threat_frame"] == 11
    assert latency["frames"] == 1
    assert latency["command"] == "velocity_body"
    assert latency["capture_to_command_s"] == pytest.approx(0.05)
    assert latency["decided_to_logged_s"] == pytest.approx(0.22)


def test_no_confirmed_threat_no_latency() -> None:
    """Without an AVOID/STOP frame there is no latency to measure."""
    assert decision_latency([FrameVerdict(1, 0.1, 1, 2, False)], []) is None


def test_detection_ranges_are_taken_when_the_intruder_was_first_tracked_and_threatening() -> None:
    """The range at the first frame whose worst track lies on the intruder, and at the first
    that also rates it AVOID or worse (from the last sample up to that capture)."""
    samples = [_sample(t, (5.0 * t, 0.0, -15.0), (40.0, 0.0, -15.0)) for t in (0.0, 1.0, 2.0)]
    verdicts = [
        FrameVerdict(1, 0.5, 2, 7, False),  # a false alarm first: not the intruder
        FrameVerdict(2, 1.2, 1, 3, True),  # tracked: sample at t=1, range 35 m
        FrameVerdict(3, 2.1, 2, 3, True),  # threat: sample at t=2, range 30 m
    ]
    out = detection_summary(verdicts, [], [], samples)
    assert out["intruder_tracked"] is True
    assert out["tracked_range_m"] == pytest.approx(35.0)
    assert out["threat_range_m"] == pytest.approx(30.0)
    none = detection_summary([FrameVerdict(1, 0.5, 1, 7, False)], [], [], samples)
    assert none["tracked_range_m"] is None
    assert none["threat_range_m"] is None


def test_camera_pose_matches_the_decision_cores_camera_model() -> None:
    """A mounted camera's optical axis in the renderer is the decision core's image centre."""
    cam = CameraConfig(mount_pitch_deg=-10.0, mount_yaw_deg=5.0)
    model = CameraModel.from_config(cam)
    attitude = (3.0, -4.0, 30.0)
    pose = camera_pose_from((0.0, 0.0, -10.0), attitude, cam.mount_pitch_deg, cam.mount_yaw_deg)
    axis_ned = pose.rotation() @ np.array([1.0, 0.0, 0.0])
    pixel = model.bearing_to_pixel(ned_to_body(tuple(axis_ned), attitude))
    assert pixel is not None
    assert pixel == pytest.approx((model.cx_px, model.cy_px), abs=1e-6)
    assert math.isclose(pose.yaw_deg, 30.0, abs_tol=10.0)


# ---------------------------------------------------------------------- closed loop

# A descending 1.2 m multicopter on a short mission: the geometry the service handles best today.
CLOSED_LOOP_SEED = 1
CLOSED_LOOP_INDEX = 4


@pytest.mark.timeout(120)
async def test_closed_loop_encounter_keeps_separation(tmp_path: Path) -> None:
    """One short encounter, the service active against the simulated vehicle over MAVLink: the
    mission completes, no recorded command breaks the configured bounds, and the separation
    stays at or above the safety radius."""
    cfg = Config()
    spec = make_encounter(CLOSED_LOOP_SEED, CLOSED_LOOP_INDEX, compact=True)
    assert spec.geometry == "descending"
    assert spec.nominal_closest_approach()[1] < cfg.decision.safety_radius_m
    kept = tmp_path / "recordings"
    options = RunOptions(timeout_s=100.0, keep_recordings=str(kept))
    result = await run_encounter(spec, cfg, options, world=World(0))
    assert result.error is None
    assert result.intruder_appeared
    assert result.frames > 0.5 * cfg.camera.fps * result.duration_s  # it kept up with the camera
    assert result.out_of_bounds == ()
    assert result.mission_completed, result.end_reason
    assert result.min_separation_m is not None
    assert result.detection["intruder_threat"], "the intruder was never confirmed as a threat"
    assert result.min_separation_m >= cfg.decision.safety_radius_m, result.as_json()["timeline"]
    # The recording was kept where asked, and it holds what the judge read.
    records = list(read_records(kept / f"encounter-{spec.seed}-{spec.index}"))
    assert {"tracks", "telemetry", "state", "command"} <= {r.get("type") for r in records}


async def test_the_kernels_compile_before_the_vehicle_takes_off(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The runner compiles the vision kernels before it starts the vehicle, so that a first
    run's compilation (seconds) does not eat into the encounter: a compile that fails ends the
    run there, reported, with no frame flown."""
    from service.vision import kernels

    def broken() -> None:
        raise RuntimeError("no compiler")

    monkeypatch.setattr(kernels, "warm_up", broken)
    spec = make_encounter(CLOSED_LOOP_SEED, CLOSED_LOOP_INDEX, compact=True)
    result = await run_encounter(spec, Config(), RunOptions(timeout_s=30.0), world=World(0))
    assert result.error is not None
    assert result.error.startswith("compiling the vision kernels"), result.error
    assert result.frames == 0
    assert not result.intruder_appeared
