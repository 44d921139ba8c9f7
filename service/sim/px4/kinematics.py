"""Multicopter kinematics: a point mass with yaw that tracks a velocity setpoint.

The vehicle follows the commanded velocity through a first-order lag (what PX4's velocity
loop looks like from outside) capped by acceleration, speed and yaw-rate limits. Roll and
pitch are not dynamics here, only the tilt that would produce the acceleration, so the
attitude telemetry moves the way a real vehicle's does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Final

GRAVITY_M_S2: Final = 9.80665

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class KinematicLimits:
    """What the airframe and PX4's position controller allow."""

    max_speed_xy_m_s: float = 10.0
    max_speed_up_m_s: float = 3.0
    max_speed_down_m_s: float = 1.5
    max_accel_xy_m_s2: float = 3.0
    max_accel_z_m_s2: float = 3.0
    max_yaw_rate_rad_s: float = math.radians(60.0)
    #: Time constant of the velocity loop; its lag is why a stop overshoots a little.
    velocity_time_constant_s: float = 0.25


@dataclass(frozen=True)
class KinematicState:
    """Truth of the point mass in the local NED frame at home (z down, ground at z = 0)."""

    position_ned_m: Vec3 = (0.0, 0.0, 0.0)
    velocity_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    acceleration_ned_m_s2: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    roll_rate_rad_s: float = 0.0
    pitch_rate_rad_s: float = 0.0


@dataclass(frozen=True)
class VelocityCommand:
    """What a mode controller asks of the vehicle for one step.

    `yaw_rad` (a heading to turn to) wins over `yaw_rate_rad_s`; with neither, yaw holds.
    `accel_ff_ned_m_s2` is added before the acceleration limit (offboard acceleration input).
    """

    velocity_ned_m_s: Vec3
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    accel_ff_ned_m_s2: Vec3 = (0.0, 0.0, 0.0)


def wrap_pi(angle_rad: float) -> float:
    """`angle_rad` folded into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def clamp_velocity(velocity_ned_m_s: Vec3, limits: KinematicLimits) -> Vec3:
    """`velocity_ned_m_s` within the horizontal speed and climb/sink limits."""
    vn, ve, vd = velocity_ned_m_s
    speed_xy = math.hypot(vn, ve)
    if speed_xy > limits.max_speed_xy_m_s > 0.0:
        scale = limits.max_speed_xy_m_s / speed_xy
        vn, ve = vn * scale, ve * scale
    vd = min(max(vd, -limits.max_speed_up_m_s), limits.max_speed_down_m_s)
    return (vn, ve, vd)


def _limit_acceleration(accel: Vec3, limits: KinematicLimits) -> Vec3:
    an, ae, ad = accel
    norm_xy = math.hypot(an, ae)
    if norm_xy > limits.max_accel_xy_m_s2:
        scale = limits.max_accel_xy_m_s2 / norm_xy
        an, ae = an * scale, ae * scale
    ad = min(max(ad, -limits.max_accel_z_m_s2), limits.max_accel_z_m_s2)
    return (an, ae, ad)


def tilt_from_acceleration(accel_ned_m_s2: Vec3, yaw_rad: float) -> tuple[float, float]:
    """Roll and pitch (rad) whose thrust vector gives `accel_ned_m_s2` against gravity.

    Forward acceleration needs the nose down (negative pitch), rightward a right roll.
    """
    an, ae, ad = accel_ned_m_s2
    cos_y, sin_y = math.cos(yaw_rad), math.sin(yaw_rad)
    a_forward = cos_y * an + sin_y * ae
    a_right = -sin_y * an + cos_y * ae
    lift = max(GRAVITY_M_S2 - ad, 0.1)
    pitch = -math.atan2(a_forward, lift)
    roll = math.atan2(a_right, math.hypot(a_forward, lift))
    return roll, pitch


def step(
    state: KinematicState,
    command: VelocityCommand,
    limits: KinematicLimits,
    dt_s: float,
    *,
    on_ground: bool = False,
) -> KinematicState:
    """Advance the point mass by `dt_s` towards `command`.

    `on_ground` pins the vehicle to the ground plane (landed, or disarmed at rest) so ground
    contact never integrates into a sink below z = 0.
    """
    if dt_s <= 0.0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    target = clamp_velocity(command.velocity_ned_m_s, limits)
    v0 = state.velocity_ned_m_s
    tau = max(limits.velocity_time_constant_s, dt_s)
    wanted = tuple(
        (t - v) / tau + ff for t, v, ff in zip(target, v0, command.accel_ff_ned_m_s2, strict=True)
    )
    accel = _limit_acceleration((wanted[0], wanted[1], wanted[2]), limits)
    v1 = (v0[0] + accel[0] * dt_s, v0[1] + accel[1] * dt_s, v0[2] + accel[2] * dt_s)
    p0 = state.position_ned_m
    p1 = (
        p0[0] + 0.5 * (v0[0] + v1[0]) * dt_s,
        p0[1] + 0.5 * (v0[1] + v1[1]) * dt_s,
        p0[2] + 0.5 * (v0[2] + v1[2]) * dt_s,
    )
    if on_ground or p1[2] >= 0.0:
        # The ground stops a descent; friction stops a landed vehicle sliding.
        if on_ground:
            v1, accel = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
            p1 = (p0[0], p0[1], 0.0)
        else:
            v1 = (v1[0], v1[1], min(v1[2], 0.0))
            p1 = (p1[0], p1[1], 0.0)

    yaw_rate = _yaw_rate(state.yaw_rad, command, limits, dt_s)
    if on_ground:
        yaw_rate = 0.0
    yaw = wrap_pi(state.yaw_rad + yaw_rate * dt_s)
    roll, pitch = (0.0, 0.0) if on_ground else tilt_from_acceleration(accel, yaw)
    return replace(
        state,
        position_ned_m=p1,
        velocity_ned_m_s=v1,
        acceleration_ned_m_s2=accel,
        yaw_rad=yaw,
        yaw_rate_rad_s=yaw_rate,
        roll_rad=roll,
        pitch_rad=pitch,
        roll_rate_rad_s=(roll - state.roll_rad) / dt_s,
        pitch_rate_rad_s=(pitch - state.pitch_rad) / dt_s,
    )


def _yaw_rate(
    yaw_rad: float, command: VelocityCommand, limits: KinematicLimits, dt_s: float
) -> float:
    max_rate = limits.max_yaw_rate_rad_s
    if command.yaw_rad is not None and math.isfinite(command.yaw_rad):
        error = wrap_pi(command.yaw_rad - yaw_rad)
        # Proportional near the target so the heading settles instead of chattering.
        rate = error / max(dt_s, 0.25)
    elif command.yaw_rate_rad_s is not None and math.isfinite(command.yaw_rate_rad_s):
        rate = command.yaw_rate_rad_s
    else:
        rate = 0.0
    return min(max(rate, -max_rate), max_rate)


def quaternion_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, ...]:
    """(w, x, y, z) of the ZYX Euler angles, as ATTITUDE_QUATERNION carries them."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quaternion(q: tuple[float, ...]) -> tuple[float, float, float]:
    """Inverse of `quaternion_from_euler` (SET_ATTITUDE_TARGET arrives as a quaternion)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def approach_velocity(
    position_ned_m: Vec3,
    target_ned_m: Vec3,
    limits: KinematicLimits,
    *,
    max_speed_xy_m_s: float | None = None,
    max_speed_up_m_s: float | None = None,
    max_speed_down_m_s: float | None = None,
    end_speed_xy_m_s: float = 0.0,
    gain_per_s: float = 1.0,
) -> Vec3:
    """Velocity towards `target_ned_m` that can still brake to `end_speed_xy_m_s` there.

    Speed is the least of the cruise limit, what the braking acceleration allows over the
    remaining distance, and a proportional term that settles the last metre smoothly
    (PX4's MPC_XY_P ~ 1/s). Horizontal and vertical are shaped separately, as PX4 does.
    """
    cruise_xy = limits.max_speed_xy_m_s if max_speed_xy_m_s is None else max_speed_xy_m_s
    cruise_up = limits.max_speed_up_m_s if max_speed_up_m_s is None else max_speed_up_m_s
    cruise_down = limits.max_speed_down_m_s if max_speed_down_m_s is None else max_speed_down_m_s
    en = target_ned_m[0] - position_ned_m[0]
    ee = target_ned_m[1] - position_ned_m[1]
    ed = target_ned_m[2] - position_ned_m[2]
    dist_xy = math.hypot(en, ee)
    vn = ve = 0.0
    if dist_xy > 1e-6:
        # Brake at 80 % of the limit: the velocity lag eats the rest of the margin.
        brake = 0.8 * limits.max_accel_xy_m_s2
        speed = min(
            cruise_xy,
            math.sqrt(end_speed_xy_m_s**2 + 2.0 * brake * dist_xy),
            gain_per_s * dist_xy + end_speed_xy_m_s,
        )
        vn, ve = en / dist_xy * speed, ee / dist_xy * speed
    brake_z = 0.8 * limits.max_accel_z_m_s2
    speed_z = min(math.sqrt(2.0 * brake_z * abs(ed)), gain_per_s * abs(ed))
    vd = min(speed_z, cruise_down) if ed > 0 else -min(speed_z, cruise_up)
    return (vn, ve, vd)


def braking_point(state: KinematicState, limits: KinematicLimits) -> Vec3:
    """Where the vehicle would stop braking at the horizontal limit from its velocity now.

    PX4's Hold (`calculate_breaking_stop`) loiters here rather than at the position of the
    switch, so a fast vehicle does not turn back sharply.
    """
    vn, ve, vd = state.velocity_ned_m_s
    a = max(limits.max_accel_xy_m_s2, 0.1)
    speed = math.hypot(vn, ve)
    n, e, d = state.position_ned_m
    dist = speed * speed / (2.0 * a)
    if speed > 1e-6:
        n, e = n + vn / speed * dist, e + ve / speed * dist
    d_stop = d + vd * abs(vd) / (2.0 * max(limits.max_accel_z_m_s2, 0.1))
    return (n, e, min(d_stop, 0.0))
