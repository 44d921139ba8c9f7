"""Tests for the pose-driven scene renderer and its exact background flow."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.sim.scene import (
    Appearance,
    CameraPose,
    Intrinsics,
    Intruder,
    World,
    flow_at_points,
)

W, H = 160, 120
INTR = Intrinsics.from_hfov(W, H, 70.0)
CLEAN = Appearance(noise_sigma=0.0)


@pytest.fixture(scope="module")
def world() -> World:
    return World(11)


def _rng() -> np.random.Generator:
    return np.random.default_rng(0)


def _grid() -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    return xx, yy


def _in_front(pose: CameraPose, forward_m: float, right_m: float = 0.0, down_m: float = 0.0):
    """World point at the given camera-frame offsets (forward, right, down) from `pose`."""
    p = np.asarray(pose.position_ned_m) + pose.rotation() @ np.array([forward_m, right_m, down_m])
    return (float(p[0]), float(p[1]), float(p[2]))


def _warp_errors(world: World, prev: CameraPose, cur: CameraPose) -> tuple[float, float]:
    """(median |warped prev - cur|, median |prev - cur|) over textured, valid pixels."""
    a = world.render(INTR, prev, [], CLEAN, _rng()).image.astype(np.float32)
    b = world.render(INTR, cur, [], CLEAN, _rng()).image.astype(np.float32)
    flow = world.background_flow(INTR, prev, cur)
    xx, yy = _grid()
    warped = cv2.remap(
        a,
        xx - flow[..., 0],
        yy - flow[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(-1.0, -1.0, -1.0),
    )
    grey = cv2.cvtColor(b, cv2.COLOR_BGR2GRAY)
    grad = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)) / 8
    mask = (warped[..., 0] >= 0) & np.isfinite(flow[..., 0]) & (grad > 2.0)
    assert mask.mean() > 0.1
    err = np.abs(warped - b).mean(axis=-1)[mask]
    still = np.abs(a - b).mean(axis=-1)[mask]
    return float(np.median(err)), float(np.median(still))


def test_from_hfov_puts_principal_point_at_centre():
    """from_hfov gives square pixels, f = (W/2)/tan(hfov/2) and the centre at (W-1)/2."""
    intr = Intrinsics.from_hfov(640, 480, 90.0)
    assert intr.fx == pytest.approx(320.0)
    assert intr.fy == intr.fx
    assert (intr.cx, intr.cy) == (319.5, 239.5)


def test_from_hfov_rejects_impossible_fov():
    """A field of view outside (0, 180) degrees is refused."""
    with pytest.raises(ValueError, match="hfov_deg"):
        Intrinsics.from_hfov(640, 480, 180.0)


def test_no_motion_gives_zero_flow(world):
    """The same pose twice gives exactly zero background flow."""
    pose = CameraPose((5.0, -3.0, -30.0), 40.0, -20.0, 3.0)
    flow = world.background_flow(INTR, pose, pose)
    assert np.abs(flow).max() < 1e-4


def test_background_flow_is_float32_h_w_2(world):
    """background_flow returns an (H, W, 2) float32 array."""
    pose = CameraPose((0.0, 0.0, -30.0), 0.0, -30.0, 0.0)
    flow = world.background_flow(INTR, pose, pose)
    assert flow.shape == (H, W, 2)
    assert flow.dtype == np.float32


@pytest.mark.parametrize(
    ("prev", "cur"),
    [
        pytest.param(
            CameraPose((0, 0, -30), 10, -20, 0), CameraPose((0, 0, -30), 11.5, -20, 0), id="yaw"
        ),
        pytest.param(
            CameraPose((0, 0, -30), 10, -5, 0), CameraPose((0, 0, -30), 10, -5, 2.0), id="roll"
        ),
        pytest.param(
            CameraPose((0, 0, -10), 0, -30, 0), CameraPose((0.5, 0, -9.9), 0, -30, 0), id="forward"
        ),
        pytest.param(
            CameraPose((3, 4, -30), 10, -3, 2),
            CameraPose((3.3, 4.2, -30.1), 10.6, -3.4, 2.5),
            id="mixed-horizon",
        ),
    ],
)
def test_warping_previous_frame_by_flow_reproduces_current(world, prev, cur):
    """Sampling the previous frame at (x - flow) reproduces the current frame."""
    err, still = _warp_errors(world, prev, cur)
    assert err < 1.5
    assert err < still / 3


def test_pure_yaw_gives_uniform_horizontal_flow_near_centre(world):
    """A level camera yawing by d moves the centre by -f tan(d) horizontally, uniformly."""
    dyaw = 1.0
    prev = CameraPose((0.0, 0.0, -30.0), 20.0, 0.0, 0.0)
    cur = CameraPose((0.0, 0.0, -30.0), 20.0 + dyaw, 0.0, 0.0)
    flow = world.background_flow(INTR, prev, cur)
    centre = flow[H // 2 - 10 : H // 2 + 10, W // 2 - 10 : W // 2 + 10]
    expected = -INTR.fx * math.tan(math.radians(dyaw))
    assert np.allclose(centre[..., 0], expected, rtol=0.02)
    assert np.abs(centre[..., 1]).max() < 0.02 * abs(expected)


def test_pure_roll_rotates_about_principal_point(world):
    """A roll by d maps each current pixel back by a rotation of d about the principal point."""
    droll = math.radians(1.5)
    prev = CameraPose((0.0, 0.0, -30.0), 0.0, -10.0, 0.0)
    cur = CameraPose((0.0, 0.0, -30.0), 0.0, -10.0, math.degrees(droll))
    flow = world.background_flow(INTR, prev, cur)
    xx, yy = _grid()
    rx, ry = xx - INTR.cx, yy - INTR.cy
    c, s = math.cos(droll), math.sin(droll)
    expected_x = rx - (c * rx - s * ry)
    expected_y = ry - (s * rx + c * ry)
    assert np.abs(flow[..., 0] - expected_x).max() < 1e-3
    assert np.abs(flow[..., 1] - expected_y).max() < 1e-3


def test_forward_translation_radiates_from_focus_of_expansion(world):
    """Moving along the optical axis gives flow pointing away from the principal point."""
    prev = CameraPose((0.0, 0.0, -20.0), 0.0, -35.0, 0.0)
    step = prev.rotation()[:, 0] * 0.5
    cur = CameraPose(tuple(np.add(prev.position_ned_m, step)), 0.0, -35.0, 0.0)
    flow = world.background_flow(INTR, prev, cur)
    xx, yy = _grid()
    rx, ry = xx - INTR.cx, yy - INTR.cy
    radius = np.hypot(rx, ry)
    far = radius > 10
    mag = np.hypot(flow[..., 0], flow[..., 1])
    cosine = (flow[..., 0] * rx + flow[..., 1] * ry) / np.maximum(mag * radius, 1e-9)
    assert cosine[far].min() > 0.999
    assert mag[H // 2 - 1 : H // 2 + 1, W // 2 - 1 : W // 2 + 1].max() < 0.05


def test_translation_does_not_move_the_sky(world):
    """Sky pixels are directions at infinity: translation alone leaves them still."""
    prev = CameraPose((0.0, 0.0, -30.0), 0.0, 30.0, 0.0)
    cur = CameraPose((3.0, 1.0, -31.0), 0.0, 30.0, 0.0)
    flow = world.background_flow(INTR, prev, cur)
    assert np.abs(flow).max() < 1e-4


@settings(max_examples=25, deadline=None)
@given(
    yaw=st.floats(-180, 180),
    pitch=st.floats(-80, 80),
    roll=st.floats(-60, 60),
    d=st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)),
    alt=st.floats(2, 200),
)
def test_rotation_flow_does_not_depend_on_altitude(yaw, pitch, roll, d, alt):
    """Without translation the flow is the same at any altitude (depth drops out)."""
    intr = Intrinsics.from_hfov(32, 24, 70.0)
    pts = np.stack(np.meshgrid(np.arange(0, 32, 4.0), np.arange(0, 24, 4.0)), -1).reshape(-1, 2)

    def flow_at(alt_m: float) -> np.ndarray:
        prev = CameraPose((0.0, 0.0, -alt_m), yaw, pitch, roll)
        cur = CameraPose((0.0, 0.0, -alt_m), yaw + d[0], pitch + d[1], roll + d[2])
        return flow_at_points(intr, prev, cur, pts)

    a, b = flow_at(alt), flow_at(10.0)
    ok = np.isfinite(a) & np.isfinite(b)
    assert np.allclose(a[ok], b[ok], atol=1e-3)


def test_flow_at_points_matches_the_dense_field(world):
    """flow_at_points at pixel centres equals background_flow there."""
    prev = CameraPose((0.0, 0.0, -15.0), 5.0, -25.0, 1.0)
    cur = CameraPose((0.4, 0.1, -15.1), 5.5, -25.2, 1.3)
    dense = world.background_flow(INTR, prev, cur)
    pts = np.array([[0.0, 0.0], [80.0, 60.0], [159.0, 119.0], [17.0, 93.0]])
    sparse = flow_at_points(INTR, prev, cur, pts)
    expected = dense[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    assert np.allclose(sparse, expected, atol=1e-4)


def test_intruder_in_front_has_bbox_around_its_centre_and_projected_size(world):
    """An intruder ahead is reported with a bbox containing its centre, size ~ f*size/depth."""
    pose = CameraPose((0.0, 0.0, -40.0), 30.0, -10.0, 0.0)
    bird = Intruder(7, _in_front(pose, 15.0, 1.0, -0.5), 1.0, "bird", "dark", 0.4)
    frame = world.render(INTR, pose, [bird], CLEAN, _rng())
    (truth,) = frame.objects
    x, y, w, h = truth.bbox_px
    cx, cy = truth.center_px
    assert truth.id == 7
    assert x <= cx <= x + w
    assert y <= cy <= y + h
    expected = INTR.fx * 1.0 / 15.0
    assert truth.size_px == pytest.approx(expected, rel=0.25)
    assert max(w, h) == pytest.approx(expected, rel=0.3, abs=1.5)
    assert truth.distance_m == pytest.approx(math.hypot(15.0, 1.0, 0.5), rel=1e-6)
    assert truth.fully_inside


def test_intruder_behind_the_camera_is_not_reported(world):
    """An intruder behind the camera is neither drawn nor reported."""
    pose = CameraPose((0.0, 0.0, -40.0), 30.0, -10.0, 0.0)
    bird = Intruder(1, _in_front(pose, -10.0), 1.0, "bird", "dark")
    with_bird = world.render(INTR, pose, [bird], CLEAN, _rng())
    without = world.render(INTR, pose, [], CLEAN, _rng())
    assert with_bird.objects == ()
    assert np.array_equal(with_bird.image, without.image)


def test_intruder_out_of_view_is_not_reported(world):
    """An intruder in front but far outside the field of view is not reported."""
    pose = CameraPose((0.0, 0.0, -40.0), 30.0, -10.0, 0.0)
    drone = Intruder(1, _in_front(pose, 20.0, 40.0), 0.5, "multicopter", "bright")
    assert world.render(INTR, pose, [drone], CLEAN, _rng()).objects == ()


def test_object_on_the_edge_is_clipped_and_not_fully_inside(world):
    """An object straddling the left edge has a clipped bbox and fully_inside False."""
    pose = CameraPose((0.0, 0.0, -40.0), 30.0, -10.0, 0.0)
    right_m = -INTR.cx / INTR.fx * 10.0  # its centre on the left edge
    drone = Intruder(1, _in_front(pose, 10.0, right_m), 1.0, "multicopter", "dark")
    (truth,) = world.render(INTR, pose, [drone], CLEAN, _rng()).objects
    x, _, w, _ = truth.bbox_px
    assert x == 0
    assert w < truth.size_px
    assert not truth.fully_inside


@pytest.mark.parametrize("kind", ["bird", "multicopter"])
def test_three_pixel_object_is_drawn(world, kind):
    """An object 3 px across still changes the pixels where it is."""
    pose = CameraPose((0.0, 0.0, -40.0), 30.0, 20.0, 0.0)
    depth = INTR.fx * 0.5 / 3.0
    obj = Intruder(1, _in_front(pose, depth, 0.3, -0.2), 0.5, kind, "dark", 1.0)
    with_obj = world.render(INTR, pose, [obj], CLEAN, _rng())
    without = world.render(INTR, pose, [], CLEAN, _rng())
    (truth,) = with_obj.objects
    assert truth.size_px == pytest.approx(3.0, rel=0.25)
    diff = np.abs(with_obj.image.astype(int) - without.image.astype(int)).max(axis=-1)
    assert diff.max() > 20
    ys, xs = np.nonzero(diff > 5)
    assert xs.max() - xs.min() <= 5
    assert ys.max() - ys.min() <= 5


def test_bird_shape_changes_with_phase(world):
    """The wings flap: the same bird at another phase draws different pixels."""
    pose = CameraPose((0.0, 0.0, -40.0), 30.0, 20.0, 0.0)
    pos = _in_front(pose, 20.0)
    up = world.render(
        INTR, pose, [Intruder(1, pos, 1.0, "bird", "dark", math.pi / 2)], CLEAN, _rng()
    )
    down = world.render(
        INTR, pose, [Intruder(1, pos, 1.0, "bird", "dark", -math.pi / 2)], CLEAN, _rng()
    )
    assert not np.array_equal(up.image, down.image)


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_polarity_sets_darker_or_brighter_than_background(world, polarity):
    """A dark object is drawn darker than what is behind it, a bright one brighter."""
    pose = CameraPose((0.0, 0.0, -40.0), 30.0, -45.0, 0.0)
    obj = Intruder(1, _in_front(pose, 8.0), 1.0, "bird", polarity, 0.0)
    with_obj = world.render(INTR, pose, [obj], CLEAN, _rng())
    without = world.render(INTR, pose, [], CLEAN, _rng())
    x, y, w, h = with_obj.objects[0].bbox_px
    delta = with_obj.image[y : y + h, x : x + w].astype(float) - without.image[
        y : y + h, x : x + w
    ].astype(float)
    change = delta.mean(axis=-1)
    strongest = change.flat[np.abs(change).argmax()]
    assert (strongest < -20) if polarity == "dark" else (strongest > 20)


def test_same_seed_gives_same_pixels():
    """Two worlds with the same seed and noise stream render identical frames."""
    pose = CameraPose((1.0, 2.0, -30.0), 15.0, -5.0, 2.0)
    a = World(3).render(INTR, pose, [], Appearance(), np.random.default_rng(5)).image
    b = World(3).render(INTR, pose, [], Appearance(), np.random.default_rng(5)).image
    assert np.array_equal(a, b)


def test_different_seeds_give_different_worlds(world):
    """Worlds with different seeds look different from the same pose."""
    pose = CameraPose((1.0, 2.0, -30.0), 15.0, -5.0, 2.0)
    a = world.render(INTR, pose, [], CLEAN, _rng()).image
    b = World(12).render(INTR, pose, [], CLEAN, _rng()).image
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5


def test_rendered_frame_is_uint8_bgr(world):
    """The image is (H, W, 3) uint8."""
    pose = CameraPose((0.0, 0.0, -30.0), 0.0, 0.0, 0.0)
    image = world.render(INTR, pose, [], Appearance(), _rng()).image
    assert image.shape == (H, W, 3)
    assert image.dtype == np.uint8


def test_noise_has_the_requested_sigma(world):
    """Sensor noise changes pixels with about noise_sigma grey levels of spread."""
    pose = CameraPose((0.0, 0.0, -30.0), 0.0, -30.0, 0.0)
    clean = world.render(INTR, pose, [], CLEAN, _rng()).image.astype(float)
    noisy = world.render(INTR, pose, [], Appearance(noise_sigma=3.0), _rng()).image.astype(float)
    assert np.std(noisy - clean) == pytest.approx(3.0, rel=0.15)


def test_jpeg_changes_pixels(world):
    """A JPEG round trip alters the image."""
    pose = CameraPose((0.0, 0.0, -30.0), 0.0, -30.0, 0.0)
    clean = world.render(INTR, pose, [], CLEAN, _rng()).image
    jpeg = world.render(INTR, pose, [], Appearance(noise_sigma=0.0, jpeg_quality=50), _rng()).image
    diff = np.abs(clean.astype(int) - jpeg.astype(int))
    assert diff.mean() > 0.5


def test_gain_changes_mean_brightness(world):
    """A higher gain makes the frame brighter in proportion."""
    pose = CameraPose((0.0, 0.0, -30.0), 0.0, -40.0, 0.0)
    base = world.render(INTR, pose, [], CLEAN, _rng()).image.astype(float).mean()
    bright = world.render(INTR, pose, [], Appearance(noise_sigma=0.0, gain=1.2), _rng())
    assert bright.image.astype(float).mean() == pytest.approx(1.2 * base, rel=0.03)


def test_appearance_rejects_negative_noise():
    """A negative noise sigma is refused."""
    with pytest.raises(ValueError, match="noise_sigma"):
        Appearance(noise_sigma=-1.0)


def test_appearance_rejects_out_of_range_jpeg_quality():
    """A JPEG quality outside 1-100 is refused."""
    with pytest.raises(ValueError, match="jpeg_quality"):
        Appearance(jpeg_quality=0)
