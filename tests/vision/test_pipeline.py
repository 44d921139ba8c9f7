"""The vision pipeline end to end: bad input is refused by name, flow carries the ego-motion."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.config import VisionConfig
from service.decision.geometry import CameraModel
from service.errors import FrameError
from service.messages import FlowField
from service.vision.egomotion import predict, rotation_matrix
from service.vision.pipeline import CompensatedFlow, FlowEstimator, Perceiver, Pipeline

REAL_CLIP = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "svanstrom_visible"


def _texture(h: int = 120, w: int = 160, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.uint8), (0, 0), 1.5)


@pytest.mark.parametrize(
    ("image", "problem"),
    [
        (np.zeros((120, 160), np.int32), "dtype int32"),
        (np.zeros((120, 160, 2), np.uint8), "got 2"),
        (np.full((120, 160), np.nan, np.float32), "NaN"),
    ],
    ids=["wrong-dtype", "wrong-channels", "nan-float"],
)
def test_bad_frame_raises_naming_the_frame_and_the_problem(image: np.ndarray, problem: str) -> None:
    """A frame the core cannot take raises FrameError (a ValueError) saying which and why."""
    pipe = Pipeline(VisionConfig())
    pipe.step(_texture(), 0, 0.0)
    with pytest.raises(ValueError, match=problem) as info:
        pipe.step(image, 7, 7 / 30)
    assert isinstance(info.value, FrameError)
    assert "frame 7" in str(info.value)


def test_size_change_mid_stream_raises() -> None:
    """A frame of another size than the stream's is refused, with both sizes in the message."""
    pipe = Pipeline(VisionConfig())
    pipe.step(_texture(), 0, 0.0)
    message = r"frame 1: size changed mid-stream from 160x120 to 80x60"
    with pytest.raises(FrameError, match=message):
        pipe.step(_texture(60, 80), 1, 1 / 30)


def test_first_frame_gives_an_invalid_flow() -> None:
    """Nothing to compare the first frame with: its flow, detections and tracks are not valid."""
    result = Pipeline(VisionConfig()).step(_texture(), 0, 0.0)
    assert not result.detections.valid
    assert not result.tracks.valid


def test_flow_carries_the_ego_motion_and_the_compensated_difference() -> None:
    """A 2 px pan of a textured scene: the flow step fits the pan and, warped by it, the
    previous frame matches the current one nearly everywhere."""
    big = _texture(140, 200)
    flow = FlowEstimator(VisionConfig())
    flow.step(big[10:130, 20:180], 0, 0.0)
    field = flow.step(big[10:130, 18:178], 1, 1 / 30)  # content moves right by 2 px
    assert isinstance(field, CompensatedFlow)
    assert field.ego is not None
    assert field.ego.valid
    assert field.ego.matrix[0, 2] == pytest.approx(-2.0, abs=0.2)
    assert field.change is not None
    assert float(np.median(field.change)) < 1.0


def test_a_plain_flow_field_is_perceived_too() -> None:
    """The perceive step fits the ego-motion itself when handed a plain FlowField."""
    rows, cols = 15, 20
    zeros = np.zeros((rows, cols), np.float32)
    field = FlowField(
        1,
        0.0,
        True,
        zeros,
        zeros,
        np.full((rows, cols), 0.8, np.float32),
        (np.arange(cols) * 16 + 7.5).astype(np.float32),
        (np.arange(rows) * 16 + 7.5).astype(np.float32),
        16,
        (240, 320),
    )
    result = Perceiver(VisionConfig()).step(field)
    assert result.detections.ego.valid
    assert result.detections.objects == ()


def test_still_textured_scene_gives_no_tracks() -> None:
    """Identity: a still camera over a still scene (with sensor noise) reports nothing."""
    rng = np.random.default_rng(1)
    base = _texture(240, 320).astype(np.float32)
    pipe = Pipeline(VisionConfig())
    for k in range(20):
        frame = np.clip(base + rng.normal(0, 2.0, base.shape), 0, 255).astype(np.uint8)
        tracks = pipe.step(frame, k, k / 30).tracks
    assert tracks.tracks == ()


@pytest.mark.data
def test_a_real_drone_is_detected() -> None:
    """On a real clip (a drone over fields and trees, still camera) the target is reported."""
    clip = REAL_CLIP / "V_DRONE_001.mp4"
    if not clip.exists():
        pytest.skip(f"{clip} not found: the real clips live in ../shared/data (see its README)")
    boxes: dict[int, tuple[float, float, float, float]] = {}
    for line in clip.with_name("V_DRONE_001_boxes.csv").read_text().splitlines()[1:]:
        fields = line.split(",")
        if fields[1].strip() == "1":
            bx, by, bw, bh = (float(v) for v in fields[2:6])
            boxes[int(fields[0])] = (bx - 1, by - 1, bw, bh)
    cap = cv2.VideoCapture(str(clip))
    pipe = Pipeline(VisionConfig())
    hits = counted = 0
    try:
        for k in range(60):
            ok, image = cap.read()
            assert ok
            tracks = pipe.step(image, k, k / 30).tracks
            if k < 10 or k not in boxes:
                continue
            x, y, w, h = boxes[k]
            counted += 1
            hits += any(
                t.confirmed
                and t.last_detection is not None
                and t.bbox_px[0] < x + w + 8
                and x - 8 < t.bbox_px[0] + t.bbox_px[2]
                and t.bbox_px[1] < y + h + 8
                and y - 8 < t.bbox_px[1] + t.bbox_px[3]
                for t in tracks.tracks
            )
    finally:
        cap.release()
    assert counted > 0
    assert hits >= 0.5 * counted


def _jump_pair() -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """A still textured scene and a dark textured 32x32 patch that jumps 24 px right: the
    patch fills block (4, 7) of the current frame (16-px blocks at the default settings)."""
    scene = _texture(240, 320, seed=3)
    patch = (_texture(32, 32, seed=4) // 4).astype(np.uint8)
    prev, cur = scene.copy(), scene.copy()
    prev[64:96, 112 - 24 : 112 - 24 + 32] = patch
    cur[64:96, 112:144] = patch
    return prev, cur, (4, 7)


@pytest.mark.parametrize(("radius", "found"), [(16, True), (0, False)])
def test_the_flow_step_searches_unexplained_blocks_again(radius: int, found: bool) -> None:
    """With a search too short for the jump (one level, radius 2), the patch's blocks keep the
    background's vector, but the ego-motion leaves them changed: searched again around it,
    they get the patch's motion (and the detector can see it); with the rescan off they do not."""
    cfg = VisionConfig()
    flow_cfg = cfg.flow.model_copy(
        update={
            "levels": 1,
            "coarse_radius_px": 2,
            "rescan_radius_px": radius,
            "rescan_blocks": 64,  # the patch's wake (blocks it left) changed even more
        }
    )
    est = FlowEstimator(cfg.model_copy(update={"flow": flow_cfg}))
    prev, cur, (row, col) = _jump_pair()
    est.step(prev, 0, 0.0)
    field = est.step(cur, 1, 1 / 30)
    if found:
        assert field.u_px[row, col] == pytest.approx(24.0, abs=1.0)
        assert field.weight[row, col] > 0.3
    else:
        assert abs(field.u_px[row, col] - 24.0) > 4.0
    # the background stays still either way
    assert np.abs(field.u_px[:2, :]).max() < 0.5


def _first_sighting_m(appearance: bool) -> tuple[float | None, int]:
    """An encounter's crosser (a pale bird converging at a steady bearing, on the horizon)
    filmed from a straight flight until it is 12 m away: the range at which a detection first
    covers it, and the number of appearance-cue detections elsewhere."""
    import math

    from service.sim.encounter import make_encounter
    from service.sim.scene import Appearance, CameraPose, Intrinsics, World

    spec = make_encounter(1, 1)
    assert (spec.geometry, spec.kind, spec.polarity) == ("crossing_left", "bird", "bright")
    m = spec.mission
    start = (0.0, 0.0, -m.alt_m)
    traj = spec.trajectory(0.0, start)
    world, intr = World(0), Intrinsics.from_hfov(640, 480, 70.0)
    cfg = VisionConfig()
    cfg = cfg.model_copy(
        update={"appearance": cfg.appearance.model_copy(update={"enabled": appearance})}
    )
    pipe, rng = Pipeline(cfg), np.random.default_rng(0)
    cn, ce = m.leg_ne
    first, elsewhere = None, 0
    for k in range(10_000):
        t = k / 30.0
        pos = (start[0] + cn * m.speed_m_s * t, start[1] + ce * m.speed_m_s * t, start[2])
        bird = traj.at(t)
        assert bird is not None
        distance = math.dist(bird.position_ned_m, pos)
        if distance < 12.0:
            break
        pose = CameraPose(pos, m.heading_deg, -3.0, 0.0)
        frame = world.render(intr, pose, [bird], Appearance(), rng)
        (truth,) = frame.objects
        x, y, w, h = truth.bbox_px
        for d in pipe.step(frame.image, k, t).detections.objects:
            bx, by, bw, bh = d.bbox_px
            if bx < x + w and x < bx + bw and by < y + h and y < by + bh:
                first = first or distance
            elif d.cue == "appearance":
                elsewhere += 1
    return first, elsewhere


def test_a_crosser_on_a_steady_bearing_is_seen_farther_out_by_its_appearance() -> None:
    """Motion alone finds this bird only about 12 m out (it keeps its bearing, on blank sky);
    its appearance (a spot that looms faster than the background) farther: 18 m or more."""
    seen, elsewhere = _first_sighting_m(appearance=True)
    assert seen is not None
    assert seen >= 18.0
    assert elsewhere == 0
    assert _first_sighting_m(appearance=False)[0] is None


def test_a_motion_detection_takes_the_measure_of_the_one_spot_inside_it() -> None:
    """One measure, whichever cue sees the object: a motion detection's blocks without a span
    of their own and with exactly one appearance spot inside take its centre, size and span;
    with none or two, or a span the extent measured, nothing changes."""
    from service.messages import Detection
    from service.vision.appearance import Candidate
    from service.vision.pipeline import _measured_by_spot

    det = Detection((96, 48, 32, 32), (112.0, 64.0), (1.0, 0.0), 0.0, 4, 2.0, size_px=32.0)
    spot = Candidate((100, 60, 9, 4), (104.5, 61.8), 5.1, 9.6, 40.0, 12.0)
    out = _measured_by_spot(det, (spot,))
    assert (out.center_px, out.size_px, out.span_px) == ((104.5, 61.8), 5.1, 9.6)
    assert (out.bbox_px, out.velocity_px_per_frame) == (det.bbox_px, det.velocity_px_per_frame)
    far = Candidate((300, 60, 9, 4), (304.5, 61.8), 5.1, 9.6, 40.0, 12.0)
    assert _measured_by_spot(det, (far,)) == det
    twin = Candidate((110, 70, 5, 5), (112.0, 72.0), 4.0, 6.0, 30.0, 9.0)
    assert _measured_by_spot(det, (spot, twin)) == det
    measured = replace(det, center_px=(105.0, 62.0), size_px=7.0, span_px=12.0)
    assert _measured_by_spot(measured, (spot,)) == measured


def test_the_camera_lets_the_flow_step_fit_a_rotation() -> None:
    """A fast pan over open sky with texture only in one corner: given the camera (its model
    for twice the frame size, rescaled), the flow step fits the pan as a rotation, right over
    the whole frame; without it, the fit bends away from the pan far from that corner."""
    h, w, f = 480, 640, 450.0
    sky = np.full((h, w), 150, np.uint8)
    sky[h - 96 :, :112] = _texture(96, 112, seed=4)  # the only texture: a corner of cloud
    truth = rotation_matrix(np.radians([0.2, -0.9, 0.3]), (f, f, (w - 1) / 2, (h - 1) / 2))
    # The next frame: each pixel shows where the same distant point was before.
    panned = cv2.warpPerspective(sky, truth, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    camera = CameraModel(2 * w, 2 * h, 2 * f, 2 * f, w - 0.5, h - 0.5)  # scales to (f, cx, cy)

    def far_corner_error(camera: CameraModel | None) -> tuple[str, float]:
        flow = FlowEstimator(VisionConfig(), camera)
        flow.step(sky, 0, 0.0)
        field = flow.step(panned, 1, 1 / 30)
        assert isinstance(field, CompensatedFlow)
        assert field.ego is not None
        assert field.ego.valid
        xs, ys = np.array([600.0]), np.array([40.0])  # far from the texture
        fu, fv = predict(field.ego.matrix, xs, ys)
        tu, tv = predict(truth, xs, ys)
        return field.ego.model, float(np.hypot(fu - tu, fv - tv)[0])

    model, error = far_corner_error(camera)
    assert model == "rotation"
    assert error < 0.5
    plain_model, plain_error = far_corner_error(None)
    assert plain_model != "rotation"
    assert plain_error > 2.0
