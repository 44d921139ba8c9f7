"""Camera model: pixels <-> body bearings, mount, attitude, the flight direction in the image."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.config import CameraConfig
from service.decision.geometry import (
    CameraModel,
    angle_between_deg,
    body_to_ned,
    ned_to_body,
    norm,
)

TOL = 1e-9


def _close(a: tuple[float, ...], b: tuple[float, ...], tol: float = 1e-6) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def _camera(**overrides: float) -> CameraModel:
    return CameraModel.from_config(CameraConfig(**overrides))


def test_centre_pixel_looks_forward() -> None:
    """The principal point of an unmounted camera is the body +x axis."""
    cam = _camera()
    assert _close(cam.pixel_to_bearing(cam.cx_px, cam.cy_px), (1.0, 0.0, 0.0))


def test_principal_point_is_the_centre_between_the_middle_pixels() -> None:
    """Pixel centres sit at integers (as in the vision core): cx = (W - 1) / 2."""
    cam = _camera(width=640, height=480)
    assert (cam.cx_px, cam.cy_px) == (319.5, 239.5)


def test_hfov_puts_the_frame_edge_at_half_the_field_of_view() -> None:
    """The left edge of the frame lies hfov/2 left of the axis (negative y in FRD)."""
    cam = _camera(hfov_deg=70.0)
    b = cam.pixel_to_bearing(-0.5, cam.cy_px)  # the outer edge of the first pixel
    assert b[1] < 0.0
    assert angle_between_deg(b, (1.0, 0.0, 0.0)) == pytest.approx(35.0)


def test_image_down_is_body_down() -> None:
    """A pixel below the centre has a downward (positive z) bearing."""
    cam = _camera()
    assert cam.pixel_to_bearing(cam.cx_px, cam.cy_px + 50.0)[2] > 0.0


def test_mount_pitch_up_raises_the_optical_axis() -> None:
    """A camera pitched up 20 degrees sees the body axis 20 degrees up."""
    cam = _camera(mount_pitch_deg=20.0)
    b = cam.pixel_to_bearing(cam.cx_px, cam.cy_px)
    assert b[2] < 0.0
    assert angle_between_deg(b, (1.0, 0.0, 0.0)) == pytest.approx(20.0)


def test_mount_yaw_right_turns_the_optical_axis_right() -> None:
    """A camera yawed 30 degrees right looks 30 degrees right of the nose."""
    cam = _camera(mount_yaw_deg=30.0)
    b = cam.pixel_to_bearing(cam.cx_px, cam.cy_px)
    assert b[1] > 0.0
    assert _close(b, (math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0))


@given(
    x=st.floats(-0.5, 639.5),
    y=st.floats(-0.5, 479.5),
    pitch=st.floats(-60.0, 60.0),
    yaw=st.floats(-90.0, 90.0),
)
def test_pixel_bearing_round_trip(x: float, y: float, pitch: float, yaw: float) -> None:
    """pixel -> bearing -> pixel gives the pixel back, for any mount."""
    cam = _camera(mount_pitch_deg=pitch, mount_yaw_deg=yaw)
    b = cam.pixel_to_bearing(x, y)
    assert norm(b) == pytest.approx(1.0)
    back = cam.bearing_to_pixel(b)
    assert back is not None
    assert _close(back, (x, y), 1e-6)


def test_bearing_behind_the_camera_has_no_pixel() -> None:
    """A direction behind the image plane projects to None."""
    assert _camera().bearing_to_pixel((-1.0, 0.2, 0.0)) is None


def test_explicit_intrinsics_override_hfov() -> None:
    """fx/fy/cx/cy, when given, are used as they are."""
    cam = _camera(fx=500.0, fy=510.0, cx=300.0, cy=200.0)
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px) == (500.0, 510.0, 300.0, 200.0)
    assert _close(cam.pixel_to_bearing(300.0, 200.0), (1.0, 0.0, 0.0))


def test_intrinsics_scale_to_the_delivered_frame() -> None:
    """A half-size frame halves fx, fy, cx, cy and keeps every bearing."""
    full = _camera(fx=500.0, fy=500.0, cx=320.0, cy=240.0)
    half = CameraModel.from_config(CameraConfig(fx=500.0, fy=500.0, cx=320.0, cy=240.0), (240, 320))
    assert (half.fx_px, half.cx_px, half.cy_px) == (250.0, 159.75, 119.75)
    assert _close(half.pixel_to_bearing(79.75, 59.75), full.pixel_to_bearing(160.0, 120.0))


def test_bad_frame_shape_is_rejected() -> None:
    """A non-positive frame size raises ValueError."""
    with pytest.raises(ValueError, match="frame_shape"):
        _camera().scaled_to((0, 640))


@given(
    v=st.tuples(*(st.floats(-10.0, 10.0),) * 3).filter(lambda v: norm(v) > 1e-3),
    att=st.tuples(st.floats(-45.0, 45.0), st.floats(-45.0, 45.0), st.floats(-180.0, 180.0)),
)
def test_ned_body_round_trip(
    v: tuple[float, float, float], att: tuple[float, float, float]
) -> None:
    """Rotating into the body and back is the identity."""
    assert _close(body_to_ned(ned_to_body(v, att), att), v, 1e-9 * max(1.0, norm(v)) + TOL)


def test_yaw_east_makes_east_forward() -> None:
    """With yaw 90 degrees, NED east is body forward."""
    assert _close(ned_to_body((0.0, 1.0, 0.0), (0.0, 0.0, 90.0)), (1.0, 0.0, 0.0))


def test_flight_along_the_nose_is_the_image_centre() -> None:
    """Level flight along the heading puts the focus of expansion at the principal point."""
    cam = _camera()
    foe = cam.flight_direction_px((5.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert foe is not None
    assert _close(foe, (cam.cx_px, cam.cy_px))


def test_nose_down_forward_flight_puts_the_foe_above_centre() -> None:
    """Pitched 10 degrees nose-down in level flight, the vehicle flies above where it points."""
    cam = _camera()
    foe = cam.flight_direction_px((5.0, 0.0, 0.0), (0.0, -10.0, 0.0))
    assert foe is not None
    assert foe[1] == pytest.approx(cam.cy_px - cam.fy_px * math.tan(math.radians(10.0)))


def test_climbing_puts_the_foe_above_centre() -> None:
    """A climb (negative NED down) moves the focus of expansion up the image."""
    cam = _camera()
    foe = cam.flight_direction_px((5.0, 0.0, -1.0), (0.0, 0.0, 0.0))
    assert foe is not None
    assert foe[1] < cam.cy_px


def test_sideways_flight_moves_the_foe_right() -> None:
    """Flying forward-right moves the focus of expansion to the right of centre."""
    cam = _camera()
    foe = cam.flight_direction_px((4.0, 1.0, 0.0), (0.0, 0.0, 0.0))
    assert foe is not None
    assert foe[0] > cam.cx_px


def test_hovering_has_no_flight_direction() -> None:
    """Below the minimum speed there is no focus of expansion."""
    assert _camera().flight_direction_px((0.1, 0.1, 0.0), (0.0, 0.0, 0.0)) is None


def test_flying_backwards_has_no_flight_direction() -> None:
    """Flying away from where the camera looks gives None."""
    assert _camera().flight_direction_px((-3.0, 0.0, 0.0), (0.0, 0.0, 0.0)) is None
