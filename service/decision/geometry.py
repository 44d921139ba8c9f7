"""The camera model: pixels <-> unit bearings in the body frame; the flight direction in the image.

Frames: body FRD (x forward, y right, z down); the camera looks along body +x turned by its mount
(yaw right-positive, then pitch up-positive); image x right, y down, pixel centres at integer
coordinates as in the vision core (the frame spans -0.5 .. W - 0.5). Vehicle vectors are NED and
reach the body through the attitude (roll, pitch, yaw in degrees, Z-Y-X as PX4 uses it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.config import CameraConfig

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]
Pixel = tuple[float, float]

RIGHT: Vec3 = (0.0, 1.0, 0.0)
DOWN: Vec3 = (0.0, 0.0, 1.0)

_EPS = 1e-9


# --- small vector algebra (plain floats: one vector at a time, no arrays needed) ----------------


def add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(a: Vec3, k: float) -> Vec3:
    return (a[0] * k, a[1] * k, a[2] * k)


def dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def norm(a: Vec3) -> float:
    return math.sqrt(dot(a, a))


def unit(a: Vec3) -> Vec3:
    """``a`` scaled to length 1; a zero vector has no direction and raises ValueError."""
    n = norm(a)
    if n < _EPS:
        raise ValueError(f"a zero vector has no direction: {a}")
    return scale(a, 1.0 / n)


def angle_between_deg(a: Vec3, b: Vec3) -> float:
    """Angle between two non-zero vectors in degrees, accurate near 0 and 180 (atan2 form)."""
    return math.degrees(math.atan2(norm(cross(a, b)), dot(a, b)))


def _matvec(m: Mat3, v: Vec3) -> Vec3:
    return (dot(m[0], v), dot(m[1], v), dot(m[2], v))


def _transpose(m: Mat3) -> Mat3:
    return (
        (m[0][0], m[1][0], m[2][0]),
        (m[0][1], m[1][1], m[2][1]),
        (m[0][2], m[1][2], m[2][2]),
    )


def _matmul(a: Mat3, b: Mat3) -> Mat3:
    bt = _transpose(b)
    return (
        (dot(a[0], bt[0]), dot(a[0], bt[1]), dot(a[0], bt[2])),
        (dot(a[1], bt[0]), dot(a[1], bt[1]), dot(a[1], bt[2])),
        (dot(a[2], bt[0]), dot(a[2], bt[1]), dot(a[2], bt[2])),
    )


def _rot_x(deg: float) -> Mat3:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return ((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c))


def _rot_y(deg: float) -> Mat3:
    # Positive about FRD y turns +x towards -z: nose up.
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c))


def _rot_z(deg: float) -> Mat3:
    # Positive about FRD z turns +x towards +y: to the right.
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


# --- vehicle attitude -------------------------------------------------------------------------


def body_to_ned_matrix(attitude_deg: tuple[float, float, float]) -> Mat3:
    """Rotation taking body FRD vectors to NED for (roll, pitch, yaw) in degrees (Z-Y-X)."""
    roll, pitch, yaw = attitude_deg
    return _matmul(_rot_z(yaw), _matmul(_rot_y(pitch), _rot_x(roll)))


def body_to_ned(v_body: Vec3, attitude_deg: tuple[float, float, float]) -> Vec3:
    return _matvec(body_to_ned_matrix(attitude_deg), v_body)


def ned_to_body(v_ned: Vec3, attitude_deg: tuple[float, float, float]) -> Vec3:
    return _matvec(_transpose(body_to_ned_matrix(attitude_deg)), v_ned)


def heading_ned(yaw_deg: float) -> Vec3:
    """The level direction the nose points to, NED."""
    return (math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg)), 0.0)


def flight_direction_ned(velocity_ned_m_s: Vec3, min_speed_m_s: float) -> Vec3 | None:
    """Unit direction of flight, NED; None below ``min_speed_m_s`` (hovering: no direction)."""
    if norm(velocity_ned_m_s) < max(min_speed_m_s, _EPS):
        return None
    return unit(velocity_ned_m_s)


# --- the camera -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Pinhole intrinsics for one frame size, and the camera's mount on the body."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    mount_pitch_deg: float = 0.0  # up-positive
    mount_yaw_deg: float = 0.0  # right-positive

    @classmethod
    def from_config(
        cls, cfg: CameraConfig, frame_shape: tuple[int, int] | None = None
    ) -> CameraModel:
        """The model of ``cfg`` (fx/fy/cx/cy when given, else square pixels from hfov_deg).

        The intrinsics describe ``cfg.width`` x ``cfg.height``; ``frame_shape`` (H, W) rescales
        them to the frame actually delivered (e.g. a camera that ignored the requested size).
        """
        if cfg.fx is not None and cfg.fy is not None and cfg.cx is not None and cfg.cy is not None:
            fx, fy, cx, cy = cfg.fx, cfg.fy, cfg.cx, cfg.cy
        else:
            fx = fy = (cfg.width / 2.0) / math.tan(math.radians(cfg.hfov_deg) / 2.0)
            cx, cy = (cfg.width - 1) / 2.0, (cfg.height - 1) / 2.0
        model = cls(cfg.width, cfg.height, fx, fy, cx, cy, cfg.mount_pitch_deg, cfg.mount_yaw_deg)
        return model if frame_shape is None else model.scaled_to(frame_shape)

    def scaled_to(self, frame_shape: tuple[int, int]) -> CameraModel:
        """The same camera for frames of ``frame_shape`` (H, W): intrinsics scale with the size."""
        height, width = frame_shape
        if height <= 0 or width <= 0:
            raise ValueError(f"frame_shape must be positive (H, W), got {frame_shape}")
        if (height, width) == (self.height_px, self.width_px):
            return self
        sx, sy = width / self.width_px, height / self.height_px
        return CameraModel(
            width,
            height,
            self.fx_px * sx,
            self.fy_px * sy,
            (self.cx_px + 0.5) * sx - 0.5,  # pixel centres scale about -0.5
            (self.cy_px + 0.5) * sy - 0.5,
            self.mount_pitch_deg,
            self.mount_yaw_deg,
        )

    def _mount(self) -> Mat3:
        # Camera axes (forward, right, down) -> body FRD: yaw first, then pitch about the new y.
        return _matmul(_rot_z(self.mount_yaw_deg), _rot_y(self.mount_pitch_deg))

    def pixel_to_bearing(self, x_px: float, y_px: float) -> Vec3:
        """Unit bearing in the body frame of the ray through pixel (x, y)."""
        ray = (1.0, (x_px - self.cx_px) / self.fx_px, (y_px - self.cy_px) / self.fy_px)
        return unit(_matvec(self._mount(), ray))

    def bearing_to_pixel(self, bearing_body: Vec3) -> Pixel | None:
        """Pixel where a body-frame direction appears (may lie outside the frame); None behind."""
        forward, right, down = _matvec(_transpose(self._mount()), bearing_body)
        if forward <= _EPS * max(norm(bearing_body), 1.0):
            return None
        return (
            self.cx_px + self.fx_px * right / forward,
            self.cy_px + self.fy_px * down / forward,
        )

    def sees(self, direction_body: Vec3) -> bool:
        """Whether a body-frame direction lies in front of the camera (not necessarily in frame)."""
        return self.bearing_to_pixel(direction_body) is not None

    def flight_direction_px(
        self,
        velocity_ned_m_s: Vec3,
        attitude_deg: tuple[float, float, float],
        min_speed_m_s: float = 0.5,
    ) -> Pixel | None:
        """The focus of expansion: where the velocity points in the image.

        None when hovering (slower than ``min_speed_m_s``) or flying away from where the camera
        looks; the potential path is then the heading direction (see ``threat.assess``).
        """
        direction = flight_direction_ned(velocity_ned_m_s, min_speed_m_s)
        if direction is None:
            return None
        return self.bearing_to_pixel(ned_to_body(direction, attitude_deg))
