"""Seeded synthetic sequences with exact ground truth, for evaluation, benchmarks and tests.

Each sequence is a camera path (one of EGO_MOTIONS over one of SCENES) plus 0-3 intruders
whose 3D trajectories are chosen against that path so that they stay in view, span
3-40 px and move in the image differently from the background.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from service.sim.scene import (
    Appearance,
    CameraPose,
    Intrinsics,
    Intruder,
    ObjectTruth,
    World,
    flow_at_points,
)

EGO_MOTIONS = ("pan", "roll", "forward", "vibration")  # forward: zoom about a focus of expansion
SCENES = ("ground", "sky", "horizon")  # pitched down over ground / up into clouds / level

_N_COMBOS = len(EGO_MOTIONS) * len(SCENES)
_MIN_SIZE_PX = 3.0
_MAX_SIZE_PX = 40.0
_MIN_RELATIVE_PX = 1.0  # image motion an intruder should differ from the background by
_ATTEMPTS = 150  # candidate trajectories tried per intruder
_REFERENCE_WIDTH_PX = 640  # camera-motion pixel rates are quoted at this width


@dataclass(frozen=True, slots=True)
class SequenceSpec:
    """Everything that determines a synthetic sequence; motion parameters follow from seed."""

    seed: int
    ego_motion: str
    scene: str
    n_frames: int = 120
    width: int = 640
    height: int = 480
    fps: float = 30.0
    n_objects: int = 1  # 0 for the no-object sequences
    noise_sigma: float = 2.0  # grey levels
    brightness_drift: float = 0.05  # amplitude of the slow exposure-gain change (0.05 = 5%)
    jpeg_quality: int | None = None
    hfov_deg: float = 70.0

    def __post_init__(self) -> None:
        if self.ego_motion not in EGO_MOTIONS:
            raise ValueError(f"ego_motion must be one of {EGO_MOTIONS}, got {self.ego_motion!r}")
        if self.scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES}, got {self.scene!r}")
        if self.n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {self.n_frames}")
        if self.fps <= 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if self.n_objects < 0:
            raise ValueError(f"n_objects must be >= 0, got {self.n_objects}")
        if not 0 <= self.brightness_drift < 1:
            raise ValueError(f"brightness_drift must be in [0, 1), got {self.brightness_drift}")


@dataclass(frozen=True, slots=True)
class SequenceFrame:
    """One rendered frame with its ground truth and the camera pose it was rendered from."""

    index: int
    t_s: float  # seconds from the first frame
    image: NDArray[np.uint8]  # (H, W, 3) BGR
    objects: tuple[ObjectTruth, ...]
    pose: CameraPose


# --------------------------------------------------------------------------- paths


@dataclass(frozen=True, slots=True)
class _Sine:
    channel: int  # 0 yaw, 1 pitch, 2 roll (deg); 3 north, 4 east, 5 down (m)
    amplitude: float
    freq_hz: float
    phase: float


@dataclass(frozen=True, slots=True)
class _CameraPath:
    """Constant-rate motion plus sinusoids (oscillating roll, vibration, yaw wobble)."""

    position0_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    attitude0_deg: tuple[float, float, float]  # yaw, pitch, roll
    rates_deg_s: tuple[float, float, float]
    sines: tuple[_Sine, ...]

    def pose(self, t_s: float) -> CameraPose:
        state = [
            *(a + r * t_s for a, r in zip(self.attitude0_deg, self.rates_deg_s, strict=True)),
            *(
                p + v * t_s
                for p, v in zip(self.position0_ned_m, self.velocity_ned_m_s, strict=True)
            ),
        ]
        for s in self.sines:
            state[s.channel] += s.amplitude * math.sin(2 * math.pi * s.freq_hz * t_s + s.phase)
        return CameraPose((state[3], state[4], state[5]), state[0], state[1], state[2])


@dataclass(frozen=True, slots=True)
class _IntruderPath:
    id: int
    kind: Literal["bird", "multicopter"]
    polarity: Literal["dark", "bright"]
    size_m: float
    position_ref_ned_m: tuple[float, float, float]  # where it is at t_ref_s
    t_ref_s: float
    velocity_ned_m_s: tuple[float, float, float]
    bob_m: float  # vertical undulation amplitude (birds' flap-gliding)
    bob_hz: float
    flap_hz: float  # wing-beat / rotor-flicker rate
    phase0: float

    def position(self, t_s: float) -> NDArray[np.float64]:
        dt = t_s - self.t_ref_s
        p = np.add(self.position_ref_ned_m, np.multiply(self.velocity_ned_m_s, dt))
        p[2] -= self.bob_m * math.sin(2 * math.pi * self.bob_hz * t_s)
        return p

    def at(self, t_s: float) -> Intruder:
        p = self.position(t_s)
        phase = self.phase0 + 2 * math.pi * self.flap_hz * t_s
        return Intruder(
            self.id,
            (float(p[0]), float(p[1]), float(p[2])),
            self.size_m,
            self.kind,
            self.polarity,
            phase,
        )


@dataclass(frozen=True, slots=True)
class _Plan:
    camera: _CameraPath
    intruders: tuple[_IntruderPath, ...]
    cloud_cover: float
    gain_phase: float

    def gain(self, spec: SequenceSpec, t_s: float) -> float:
        # one slow swing over about 1.5 sequence lengths: auto-exposure drift
        period_s = 1.5 * max(spec.n_frames / spec.fps, 1.0)
        return 1.0 + spec.brightness_drift * math.sin(
            2 * math.pi * t_s / period_s + self.gain_phase
        )


def _camera_path(rng: np.random.Generator, spec: SequenceSpec) -> _CameraPath:
    """The camera's motion is physical (deg/s, m/s): its pixel rates are quoted for a
    640-px-wide camera with the spec's field of view and scale with the resolution."""
    duration_s = spec.n_frames / spec.fps
    fx_ref = _REFERENCE_WIDTH_PX / 2 / math.tan(math.radians(spec.hfov_deg) / 2)
    if spec.scene == "ground":
        alt_m, pitch = rng.uniform(25, 60), rng.uniform(-60, -35)
    elif spec.scene == "sky":
        alt_m, pitch = rng.uniform(20, 80), rng.uniform(32, 42)
    else:
        alt_m, pitch = rng.uniform(15, 60), rng.uniform(-4, 2)
    yaw = rng.uniform(0, 360)
    position = (rng.uniform(-500, 500), rng.uniform(-500, 500), -alt_m)
    drift = (rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 0.0)  # hover drift, m/s
    rates = [0.0, 0.0, 0.0]
    sines: list[_Sine] = []
    sign = float(rng.choice([-1.0, 1.0]))
    if spec.ego_motion == "pan":
        # yaw about world down: the image-centre flow is f * dyaw * cos(pitch)
        px_per_frame = rng.uniform(2.0, 8.0)
        per_frame_deg = math.degrees(math.atan(px_per_frame / fx_ref))
        rates[0] = sign * per_frame_deg * spec.fps / max(math.cos(math.radians(pitch)), 0.5)
        wobble_hz = rng.uniform(0.2, 0.5)
        sines.append(
            _Sine(
                0, 0.2 * abs(rates[0]) / (2 * math.pi * wobble_hz), wobble_hz, rng.uniform(0, 6.3)
            )
        )
    elif spec.ego_motion == "roll":
        peak_deg_frame = rng.uniform(0.3, 1.5)
        hz = rng.uniform(0.25, 0.8)
        amp = min(peak_deg_frame * spec.fps / (2 * math.pi * hz), 20.0)
        sines.append(_Sine(2, amp, hz, rng.uniform(0, 2 * math.pi)))
        rates[2] = rng.uniform(-5.0, 5.0)
    elif spec.ego_motion == "forward":
        speed = rng.uniform(5.0, 12.0)
        if spec.scene == "ground":
            # pitched down with the focus of expansion in the frame means descending: keep the
            # descent over the sequence under 40% of the height
            alt_m, pitch = rng.uniform(12, 25), rng.uniform(-33, -28)
            position = (position[0], position[1], -alt_m)
            cap = math.degrees(math.asin(min(0.4 * alt_m / (speed * duration_s), 1.0)))
            gamma = max(pitch + rng.uniform(8, 18), -cap)
        elif spec.scene == "horizon":
            alt_m, pitch = rng.uniform(6, 15), rng.uniform(-10, -4)
            position = (position[0], position[1], -alt_m)
            gamma = rng.uniform(-2, 1)
        else:
            gamma = pitch - rng.uniform(10, 20)
        heading = math.radians(yaw + rng.uniform(-6, 6))
        g = math.radians(gamma)
        drift = (
            speed * math.cos(g) * math.cos(heading),
            speed * math.cos(g) * math.sin(heading),
            -speed * math.sin(g),
        )
    else:  # vibration: high-frequency pitch/yaw jitter and a little translation
        px_rms = rng.uniform(0.5, 2.0)
        for channel in (0, 1):
            for _ in range(3):
                hz = rng.uniform(5.0, 13.0)
                per_frame = 2 * math.sin(math.pi * hz / spec.fps) * math.sqrt(1.5)
                amp = math.degrees(px_rms / math.sqrt(2) / fx_ref) / per_frame
                sines.append(_Sine(channel, amp, hz, rng.uniform(0, 2 * math.pi)))
        sines.extend(
            _Sine(channel, rng.uniform(0.01, 0.05), rng.uniform(2, 8), rng.uniform(0, 6.3))
            for channel in (3, 4, 5)
        )
    return _CameraPath(
        position0_ned_m=(float(position[0]), float(position[1]), float(position[2])),
        velocity_ned_m_s=(float(drift[0]), float(drift[1]), float(drift[2])),
        attitude0_deg=(float(yaw), float(pitch), 0.0),
        rates_deg_s=(rates[0], rates[1], rates[2]),
        sines=tuple(sines),
    )


@dataclass(frozen=True, slots=True)
class _Setting:
    """What intruder trajectories are chosen against: the camera over the sequence."""

    intr: Intrinsics
    poses: tuple[CameraPose, ...]
    times_s: NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class _Track:
    """Per-frame view of an intruder candidate."""

    centers_px: NDArray[np.float64]  # (n, 2)
    size_px: NDArray[np.float64]  # (n,)
    in_view: NDArray[np.bool_]  # (n,)
    ok_geometry: bool  # above ground and never at the camera


def _track(path: _IntruderPath, setting: _Setting) -> _Track:
    intr, poses, times_s = setting.intr, setting.poses, setting.times_s
    rot = np.stack([p.rotation() for p in poses])
    cam = np.array([p.position_ned_m for p in poses])
    pts = np.stack([path.position(float(t)) for t in times_s])
    body = np.einsum("nji,nj->ni", rot, pts - cam)
    depth = body[:, 0]
    safe = np.where(depth > 1e-6, depth, 1e-6)
    centers = np.stack(
        [intr.cx + intr.fx * body[:, 1] / safe, intr.cy + intr.fy * body[:, 2] / safe], axis=-1
    )
    size = intr.fx * path.size_m / safe
    in_view = (
        (depth > 1.0)
        & (centers[:, 0] >= 0)
        & (centers[:, 0] <= intr.width - 1)
        & (centers[:, 1] >= 0)
        & (centers[:, 1] <= intr.height - 1)
    )
    ok = bool(np.all(pts[:, 2] < -1.5) and np.all(np.linalg.norm(pts - cam, axis=1) > 3.0))
    return _Track(centers, np.where(depth > 1e-6, size, np.inf), in_view, ok)


def _relative_motion_px(track: _Track, setting: _Setting) -> NDArray[np.float64]:
    """|image motion - background flow| per frame pair where the object is in view both times."""
    intr, poses = setting.intr, setting.poses
    out = []
    for k in range(1, len(poses)):
        if track.in_view[k] and track.in_view[k - 1]:
            bg = flow_at_points(intr, poses[k - 1], poses[k], track.centers_px[k][None, :])[0]
            own = track.centers_px[k] - track.centers_px[k - 1]
            out.append(float(np.hypot(*(own - bg))))
    return np.asarray(out)


def _candidate(rng: np.random.Generator, ident: int, setting: _Setting) -> _IntruderPath:
    intr, poses, times_s = setting.intr, setting.poses, setting.times_s
    kind: Literal["bird", "multicopter"] = "bird" if rng.random() < 0.55 else "multicopter"
    polarity_draw = rng.random()
    size_m = rng.uniform(0.3, 1.4) if kind == "bird" else rng.uniform(0.3, 1.0)
    speed = rng.uniform(6, 18) if kind == "bird" else rng.uniform(3, 14)
    pattern = rng.choice(["crossing", "diagonal", "approaching", "vertical"])
    n = len(poses)
    if pattern == "approaching":
        k_ref = n - 1
        size_ref = rng.uniform(18, _MAX_SIZE_PX - 2)
    else:
        k_ref = int(rng.integers(int(0.3 * n), max(int(0.7 * n), int(0.3 * n) + 1)))
        size_ref = rng.uniform(5, 25)
    pose = poses[k_ref]
    rot = pose.rotation()
    spread = 0.3 if pattern == "approaching" else 0.5
    xn = rng.uniform(-spread, spread) * intr.width / 2 / intr.fx
    yn = rng.uniform(-spread, spread) * intr.height / 2 / intr.fy
    depth = intr.fx * size_m / size_ref
    ref = np.asarray(pose.position_ned_m) + rot @ (depth * np.array([1.0, xn, yn]))
    up = np.array([0.0, 0.0, -1.0])
    right = rot[:, 1] - rot[:, 1] @ up * up
    right /= max(float(np.linalg.norm(right)), 1e-9)
    los = ref - np.asarray(pose.position_ned_m)
    los /= float(np.linalg.norm(los))
    # against the sky, objects are nearly always seen dark (backlit); a bright one there
    # is a sunlit gull against cloud: rare and low in contrast
    dark_p = 0.9 if los[2] < 0 else 0.5
    polarity: Literal["dark", "bright"] = "dark" if polarity_draw < dark_p else "bright"
    side = float(rng.choice([-1.0, 1.0]))
    if pattern == "crossing":
        direction = side * right + rng.uniform(-0.15, 0.15) * up + rng.uniform(-0.2, 0.2) * los
    elif pattern == "diagonal":
        beta = math.radians(rng.uniform(25, 55))
        direction = (
            side * math.cos(beta) * right
            + float(rng.choice([-1.0, 1.0])) * math.sin(beta) * up
            + rng.uniform(-0.3, 0.3) * los
        )
    elif pattern == "vertical":  # climbing or descending
        speed = rng.uniform(2, 6) if kind == "bird" else rng.uniform(2, 8)
        gamma = math.radians(rng.uniform(5, 30))
        direction = (
            float(rng.choice([-1.0, 1.0])) * math.cos(gamma) * up + side * math.sin(gamma) * right
        )
    else:  # approaching on a collision-like line that misses by a little
        perp = rng.standard_normal(3)
        perp -= perp @ los * los
        perp /= max(float(np.linalg.norm(perp)), 1e-9)
        direction = -los + rng.uniform(0.05, 0.3) * perp
    direction /= float(np.linalg.norm(direction))
    velocity = speed * direction
    bob = rng.uniform(0.0, 0.4) if kind == "bird" else 0.0
    return _IntruderPath(
        id=ident,
        kind=kind,
        polarity=polarity,
        size_m=float(size_m),
        position_ref_ned_m=(float(ref[0]), float(ref[1]), float(ref[2])),
        t_ref_s=float(times_s[k_ref]),
        velocity_ned_m_s=(float(velocity[0]), float(velocity[1]), float(velocity[2])),
        bob_m=float(bob),
        bob_hz=float(rng.uniform(0.3, 1.0)),
        flap_hz=float(rng.uniform(3, 8)) if kind == "bird" else float(rng.uniform(9, 14)),
        phase0=float(rng.uniform(0, 2 * math.pi)),
    )


def _intruder_path(rng: np.random.Generator, ident: int, setting: _Setting) -> _IntruderPath:
    """Rejection-sample a trajectory that is in view >= 80% of frames, 3-40 px and moving
    >= 1 px/frame against the background >= 80% of the time; else the best one tried."""
    best: tuple[float, _IntruderPath] | None = None
    for _ in range(_ATTEMPTS):
        path = _candidate(rng, ident, setting)
        track = _track(path, setting)
        if not track.ok_geometry:
            continue
        in_view = float(track.in_view.mean())
        sizes = track.size_px[track.in_view]
        # never larger than 40 px; smaller than 3 px only briefly
        sized = float(np.mean(sizes >= _MIN_SIZE_PX)) if len(sizes) else 0.0
        if len(sizes) and sizes.max() > _MAX_SIZE_PX:
            sized = 0.0
        score = in_view + sized
        if (in_view >= 0.8 and sized >= 0.9) or best is None or score > best[0] - 1.0:
            rel = _relative_motion_px(track, setting)
            moving = (
                float(np.mean(rel >= _MIN_RELATIVE_PX))
                if len(rel)
                else (1.0 if len(setting.poses) == 1 else 0.0)
            )
            score += moving
            if in_view >= 0.8 and sized >= 0.9 and moving >= 0.8:
                return path
            if best is None or score > best[0]:
                best = (score, path)
    if best is None:  # every candidate hit the ground or the camera: take one anyway
        return _candidate(rng, ident, setting)
    return best[1]


def _plan(spec: SequenceSpec, intr: Intrinsics) -> _Plan:
    rng = np.random.default_rng([spec.seed, 1])
    camera = _camera_path(rng, spec)
    times = np.arange(spec.n_frames) / spec.fps
    setting = _Setting(intr, tuple(camera.pose(float(t)) for t in times), times)
    intruders = tuple(_intruder_path(rng, i + 1, setting) for i in range(spec.n_objects))
    cloud_cover = float(rng.uniform(0.15, 0.6))
    return _Plan(camera, intruders, cloud_cover, float(rng.uniform(0, 2 * math.pi)))


# --------------------------------------------------------------------------- public API


def render_sequence(spec: SequenceSpec) -> Iterator[SequenceFrame]:
    """Render the frames of `spec` one by one (about 10 ms each at 640x480)."""
    intr = Intrinsics.from_hfov(spec.width, spec.height, spec.hfov_deg)
    plan = _plan(spec, intr)
    world = World(spec.seed, cloud_cover=plan.cloud_cover)
    noise_rng = np.random.default_rng([spec.seed, 2])
    for k in range(spec.n_frames):
        t = k / spec.fps
        pose = plan.camera.pose(t)
        appearance = Appearance(
            noise_sigma=spec.noise_sigma,
            gain=plan.gain(spec, t),
            jpeg_quality=spec.jpeg_quality,
        )
        frame = world.render(intr, pose, [p.at(t) for p in plan.intruders], appearance, noise_rng)
        yield SequenceFrame(k, t, frame.image, frame.objects, pose)


def suite_specs(
    n_sequences: int = 24,
    *,
    n_frames: int = 120,
    width: int = 640,
    height: int = 480,
    seed: int = 0,
) -> tuple[SequenceSpec, ...]:
    """Covers every ego-motion with every scene as evenly as n allows; at least a quarter of
    sequences have no object; varied noise/brightness drift/JPEG."""
    if n_sequences < 1:
        raise ValueError(f"n_sequences must be >= 1, got {n_sequences}")
    # sequence i gets ego i % 4 and scene i % 3: every 12 consecutive ones are the 12
    # combinations. The no-object ones are spread out and shifted by one ego-motion each
    # time so that they do not all land on the same combination.
    n_empty = math.ceil(n_sequences / 4)
    empty: set[int] = set()
    for j in range(n_empty):
        i = min(round(j * n_sequences / n_empty) + j % len(EGO_MOTIONS), n_sequences - 1)
        while i in empty:
            i = (i + 1) % n_sequences
        empty.add(i)
    specs = []
    for i in range(n_sequences):
        rng = np.random.default_rng([seed, i, 7])
        specs.append(
            SequenceSpec(
                seed=seed * 1000 + i,
                ego_motion=EGO_MOTIONS[i % len(EGO_MOTIONS)],
                scene=SCENES[i % len(SCENES)],
                n_frames=n_frames,
                width=width,
                height=height,
                n_objects=0 if i in empty else int(rng.integers(1, 4)),
                noise_sigma=float(rng.choice([0.5, 1.0, 2.0, 3.0, 4.0])),
                brightness_drift=float(rng.choice([0.0, 0.03, 0.08, 0.15])),
                jpeg_quality=None if rng.random() < 0.6 else int(rng.integers(55, 91)),
            )
        )
    return tuple(specs)


def synthetic_spec(
    seed: int, *, n_frames: int = 120, width: int = 640, height: int = 480
) -> SequenceSpec:
    """A deterministic spec for `sidestep detect synthetic:SEED` (always has >= 1 object)."""
    return SequenceSpec(
        seed=seed,
        ego_motion=EGO_MOTIONS[seed % len(EGO_MOTIONS)],
        scene=SCENES[(seed // len(EGO_MOTIONS)) % len(SCENES)],
        n_frames=n_frames,
        width=width,
        height=height,
        n_objects=1 + (seed // _N_COMBOS) % 3,
    )


def flow_pair(
    seed: int, width: int, height: int, ego_motion: str, scene: str
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.float32]]:
    """(previous BGR, current BGR, exact background flow anchored at the current frame,
    (H, W, 2)) for flow benchmarks; no intruders. The frames are the first two of the
    sequence with this seed, ego-motion and scene, with 2 grey levels of sensor noise."""
    spec = SequenceSpec(seed, ego_motion, scene, width=width, height=height, n_objects=0)
    intr = Intrinsics.from_hfov(width, height, spec.hfov_deg)
    plan = _plan(spec, intr)
    world = World(seed, cloud_cover=plan.cloud_cover)
    rng = np.random.default_rng([seed, 2])
    pose_prev, pose_cur = plan.camera.pose(0.0), plan.camera.pose(1.0 / spec.fps)
    appearance = Appearance(noise_sigma=spec.noise_sigma)
    prev = world.render(intr, pose_prev, [], appearance, rng).image
    cur = world.render(intr, pose_cur, [], appearance, rng).image
    return prev, cur, world.background_flow(intr, pose_prev, pose_cur)
