"""A pose-driven renderer of what a drone's forward camera sees, with exact ground truth.

The world is an infinite textured ground plane (down = 0 in NED), a sky dome of clouds at
infinity and haze where they meet; intruders (birds, multicopters) are sprites placed at
their projected 3D positions. `World.background_flow` gives the exact image motion of the
static world between two poses, which the flow and ego-motion stages are measured against.

The sky is looked up by ray direction through a stereographic map of the sphere (a
function of azimuth and elevation with no seam at north and no pinch at the zenith, and
no trigonometry per pixel); the ground through a mip-mapped texture atlas at the ray's
intersection with the plane.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]

_GROUND_TEX_PX = 1024  # ground tile resolution (texels per tile side)
_SKY_TEX_PX = 1024  # sky texture resolution (stereographic disc)
_SKY_RADIUS = 1.08  # stereographic radius covered by the sky texture (1.0 = horizon)
_MIP_PAD_PX = 2  # wrapped border around each mip level so bilinear taps stay in the level
_MIN_ALTITUDE_M = 0.1  # a landed vehicle's camera still sits above the ground plane
_NEAR_M = 0.3  # intruders closer than this to the image plane are not drawn
_ALPHA_DRAWN = 0.25  # alpha above which a pixel counts as drawn for ground truth
_DETAIL_TEX_PX = 256  # detail tile resolution
_DETAIL_LOG2 = 2  # detail texels are ground texels / 2**_DETAIL_LOG2
_DETAIL_FADE_LOD = 1.5  # detail fades out over this many octaves of footprint


def _f32(a: object) -> F32:
    return np.asarray(a, dtype=np.float32)


def _at_least(a: F32, v: float) -> F32:
    """max(a, v): cv2.max is 3x numpy's on images, but mistakes tiny arrays for scalars."""
    return _f32(cv2.max(a, v)) if a.ndim == 2 and a.size > 16 else np.maximum(a, np.float32(v))


def _at_most(a: F32, v: float) -> F32:
    """min(a, v), as `_at_least`."""
    return _f32(cv2.min(a, v)) if a.ndim == 2 and a.size > 16 else np.minimum(a, np.float32(v))


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole camera: image x right, y down, pixel centres at integer coordinates."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view."""
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


@dataclass(frozen=True, slots=True)
class CameraPose:
    """Camera position (NED, metres) and optical-axis orientation (ZYX yaw, pitch, roll).

    The camera looks along body +x; image x is body +y (right), image y is body +z (down).
    Pitch is positive nose-up; the ground is down = 0, so altitude h is down = -h.
    """

    position_ned_m: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float

    def rotation(self) -> NDArray[np.float64]:
        """Body-to-world (NED) rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll)."""
        return _rotation(self.yaw_deg, self.pitch_deg, self.roll_deg)


@dataclass(frozen=True, slots=True)
class Intruder:
    """A flying object in the world; `phase` (radians) drives wing flap / rotor flicker."""

    id: int
    position_ned_m: tuple[float, float, float]
    size_m: float
    kind: Literal["bird", "multicopter"]
    polarity: Literal["dark", "bright"]
    phase: float = 0.0


@dataclass(frozen=True, slots=True)
class ObjectTruth:
    """Ground truth of one drawn object; pixels of the rendered frame."""

    id: int
    bbox_px: tuple[int, int, int, int]  # x, y, w, h of pixels with alpha > 0.25, clipped
    center_px: tuple[float, float]  # projected 3D centre (may lie outside when clipped)
    size_px: float  # max(w, h) of the drawn shape's extent before clipping
    distance_m: float
    fully_inside: bool


@dataclass(frozen=True, slots=True)
class RenderedFrame:
    image: NDArray[np.uint8]  # (H, W, 3) BGR
    objects: tuple[ObjectTruth, ...]  # objects at least partly in view, in front of the camera


@dataclass(frozen=True, slots=True)
class Appearance:
    """Sensor effects applied after the scene is drawn: out = gain * scene + offset + noise."""

    noise_sigma: float = 2.0  # Gaussian sensor noise, grey levels
    gain: float = 1.0  # exposure gain (auto-exposure drift)
    offset: float = 0.0  # grey levels
    jpeg_quality: int | None = None  # JPEG round trip when set

    def __post_init__(self) -> None:
        if self.noise_sigma < 0:
            raise ValueError(f"noise_sigma must be >= 0, got {self.noise_sigma}")
        if self.gain <= 0:
            raise ValueError(f"gain must be > 0, got {self.gain}")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")


# --------------------------------------------------------------------------- geometry


def _rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> NDArray[np.float64]:
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    cy, sy, cp, sp, cr, sr = (
        math.cos(y),
        math.sin(y),
        math.cos(p),
        math.sin(p),
        math.cos(r),
        math.sin(r),
    )
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return np.asarray(rz @ ry @ rx, dtype=np.float64)


def _altitude_m(pose: CameraPose) -> float:
    return max(-pose.position_ned_m[2], _MIN_ALTITUDE_M)


def _flow_normalised(
    xn: F32, yn: F32, intr: Intrinsics, pose_prev: CameraPose, pose_cur: CameraPose
) -> tuple[F32, F32]:
    """Flow (x_cur - x_prev, y_cur - y_prev) at normalised current coordinates (x-cx)/fx.

    A ground point seen along body ray d = (1, xn, yn) is p_cur + (h / d_down) R_cur d; in
    the previous camera it is along R_prev^T (R_cur d + (d_down / h) (p_cur - p_prev)), and a
    sky direction is the same with the translation term dropped (d_down <= 0), so one
    expression covers both and is continuous across the horizon.
    """
    r_cur = pose_cur.rotation()
    r_prev = pose_prev.rotation()
    m = r_prev.T @ r_cur
    dp = np.subtract(pose_cur.position_ned_m, pose_prev.position_ned_m)
    b = r_prev.T @ dp / _altitude_m(pose_cur)
    d_down = xn * np.float32(r_cur[2, 1]) + yn * np.float32(r_cur[2, 2]) + np.float32(r_cur[2, 0])
    w = _at_least(d_down, 0.0)
    q = [
        xn * np.float32(m[k, 1])
        + yn * np.float32(m[k, 2])
        + np.float32(m[k, 0])
        + w * np.float32(b[k])
        for k in range(3)
    ]
    behind = q[0] <= np.float32(1e-6)
    inv = np.float32(1.0) / np.where(behind, np.float32(1.0), q[0])
    flow_x = (xn - q[1] * inv) * np.float32(intr.fx)
    flow_y = (yn - q[2] * inv) * np.float32(intr.fy)
    if behind.any():
        flow_x[behind] = np.nan
        flow_y[behind] = np.nan
    return _f32(flow_x), _f32(flow_y)


def flow_at_points(
    intr: Intrinsics, pose_prev: CameraPose, pose_cur: CameraPose, points_px: NDArray[np.floating]
) -> F32:
    """Exact background flow (N, 2) at current-frame pixel positions `points_px` (N, 2).

    Same model as `World.background_flow` (ground plane and sky at infinity); NaN where the
    world point was behind the previous camera.
    """
    pts = np.asarray(points_px, dtype=np.float32).reshape(-1, 2)
    xn = _f32((pts[:, 0] - intr.cx) / intr.fx)
    yn = _f32((pts[:, 1] - intr.cy) / intr.fy)
    fx_, fy_ = _flow_normalised(xn, yn, intr, pose_prev, pose_cur)
    return _f32(np.stack([fx_, fy_], axis=-1))


# --------------------------------------------------------------------------- textures


def _tile_noise(rng: np.random.Generator, size: int, cell: int) -> F32:
    """Tileable smooth noise (zero mean, unit-ish std) with features of about `cell` texels."""
    n = max(size // cell, 2)
    grid = _f32(rng.standard_normal((n, n)))
    pad = 3
    padded = cv2.copyMakeBorder(grid, pad, pad, pad, pad, cv2.BORDER_WRAP)
    scale = size / n
    big = cv2.resize(
        padded,
        (round((n + 2 * pad) * scale), round((n + 2 * pad) * scale)),
        interpolation=cv2.INTER_CUBIC,
    )
    off = round(pad * scale)
    out = _f32(big[off : off + size, off : off + size])
    return _f32(out / max(float(out.std()), 1e-6))


def _wrap_blur(img: F32, sigma: float) -> F32:
    pad = int(3 * sigma) + 1
    padded = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_WRAP)
    blurred = cv2.GaussianBlur(padded, (0, 0), sigma)
    return _f32(blurred[pad:-pad, pad:-pad])


def _periodic_voronoi(seeds_px: NDArray[np.float64], size: int) -> NDArray[np.intp]:
    """Label (size, size) texels with the index of the nearest seed on the torus."""
    margin = size // 4
    canvas_px = size + 2 * margin
    canvas = np.ones((canvas_px, canvas_px), np.uint8)
    rows, cols, ids = [], [], []
    for i, (sx, sy) in enumerate(seeds_px):
        for dx in (-size, 0, size):
            for dy in (-size, 0, size):
                px, py = int(sx + dx) + margin, int(sy + dy) + margin
                if 0 <= px < canvas_px and 0 <= py < canvas_px:
                    rows.append(py)
                    cols.append(px)
                    ids.append(i)
    canvas[rows, cols] = 0
    _, labels = cv2.distanceTransformWithLabels(
        canvas, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    labels = np.asarray(labels, np.intp)
    lut = np.zeros(int(labels.max()) + 1, np.intp)
    lut[labels[rows, cols]] = ids
    return np.asarray(lut[labels[margin : margin + size, margin : margin + size]], dtype=np.intp)


# field kinds: base colour (BGR), stripe contrast, noise contrast
_FIELD_KINDS: tuple[tuple[tuple[float, float, float], float, float], ...] = (
    ((62.0, 128.0, 92.0), 0.16, 0.10),  # green crop in rows
    ((88.0, 168.0, 188.0), 0.07, 0.08),  # ripe wheat
    ((72.0, 98.0, 128.0), 0.22, 0.12),  # ploughed soil
    ((70.0, 140.0, 112.0), 0.02, 0.14),  # meadow
    ((112.0, 150.0, 168.0), 0.04, 0.10),  # dry grass
    ((42.0, 84.0, 52.0), 0.0, 0.0),  # forest (canopy texture)
)
_FIELD_P = (0.26, 0.16, 0.16, 0.2, 0.1, 0.12)


def _ground_texture(rng: np.random.Generator, size: int, texel_m: float) -> F32:
    """A tileable aerial-looking texture: fields, hedges, roads, trees; BGR float32 0-255."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    n_fields = int(rng.integers(24, 40))
    labels = _periodic_voronoi(rng.uniform(0, size, (n_fields, 2)), size)
    kinds = rng.choice(len(_FIELD_KINDS), size=n_fields, p=_FIELD_P)
    base = np.array([_FIELD_KINDS[k][0] for k in kinds], np.float32)
    base *= _f32(rng.uniform(0.85, 1.15, (n_fields, 1)) * rng.uniform(0.93, 1.07, (n_fields, 3)))
    stripe_c = np.array([_FIELD_KINDS[k][1] for k in kinds], np.float32)
    noise_c = np.array([_FIELD_KINDS[k][2] for k in kinds], np.float32)
    # integer wave vectors keep the crop rows periodic over the tile
    period_px = rng.uniform(1.0, 2.4, n_fields) / texel_m
    theta = rng.uniform(0, np.pi, n_fields)
    kx = np.round(size / period_px * np.cos(theta)).astype(np.float32)
    ky = np.round(size / period_px * np.sin(theta)).astype(np.float32)
    phase = (kx[labels] * xx + ky[labels] * yy) * np.float32(2 * np.pi / size)
    stripes = np.sin(phase) * stripe_c[labels]

    coarse = _tile_noise(rng, size, 96)
    mid = _tile_noise(rng, size, 20)
    fine = _tile_noise(rng, size, 5)
    grain = _wrap_blur(_f32(rng.standard_normal((size, size))), 0.7) * np.float32(2.0)
    shade = (
        1.0 + 0.07 * coarse + noise_c[labels] * (0.8 * mid + 0.7 * fine) + 0.05 * grain + stripes
    )
    img = base[labels] * _f32(shade)[..., None]

    # forest canopy: blobby crowns with dark gaps
    forest = (kinds == len(_FIELD_KINDS) - 1)[labels]
    crowns = np.clip(0.55 + 0.3 * _tile_noise(rng, size, 6) + 0.15 * fine, 0.25, 1.1)
    img[forest] *= _f32(crowns)[forest][:, None]

    # hedges and tracks along field boundaries
    edge = (labels != np.roll(labels, 1, axis=0)) | (labels != np.roll(labels, 1, axis=1))
    pad = 4
    edge_u8 = cv2.copyMakeBorder(edge.astype(np.uint8), pad, pad, pad, pad, cv2.BORDER_WRAP)
    width_px = max(round(0.9 / texel_m), 2)
    edge_u8 = cv2.dilate(edge_u8, np.ones((width_px, width_px), np.uint8))[pad:-pad, pad:-pad]
    hedge = (edge_u8 > 0) & (mid > -0.4)
    hedge_col = np.array([40.0, 78.0, 52.0], np.float32)
    img[hedge] = hedge_col * _f32(0.75 + 0.25 * fine[hedge] + 0.15 * mid[hedge])[:, None]

    margin = size // 4
    canvas = cv2.copyMakeBorder(img, margin, margin, margin, margin, cv2.BORDER_WRAP)
    canvas = np.ascontiguousarray(canvas)
    # roads: periodic meanders so the tile still wraps
    for horizontal in (True, False)[: int(rng.integers(1, 3))]:
        pos0 = rng.uniform(0, size)
        amp = rng.uniform(5, 60)
        cycles = int(rng.integers(1, 3))
        ph = rng.uniform(0, 2 * np.pi)
        s = np.arange(-margin, size + margin + 8, 8, dtype=np.float64)
        offs = pos0 + amp * np.sin(2 * np.pi * cycles * s / size + ph)
        asphalt = bool(rng.random() < 0.6)
        colour = (112.0, 116.0, 120.0) if asphalt else (128.0, 158.0, 178.0)
        thick = max(round((6.0 if asphalt else 3.5) / texel_m), 2)
        for rep in (-size, 0, size):
            if horizontal:
                pts = np.stack([s + margin, offs + rep + margin], axis=-1)
            else:
                pts = np.stack([offs + rep + margin, s + margin], axis=-1)
            cv2.polylines(
                canvas, [np.round(pts).astype(np.int32)], False, colour, thick, cv2.LINE_AA
            )
    # scattered trees and copses: shadow, crown, highlight
    n_trees = int(rng.integers(150, 300))
    centres = rng.uniform(0, size, (n_trees // 6, 2))
    tree_xy = centres[rng.integers(0, len(centres), n_trees)] + rng.normal(
        0, 4.0 / texel_m, (n_trees, 2)
    )
    radius = rng.uniform(1.2, 3.5, n_trees) / texel_m
    tone = rng.uniform(0.8, 1.2, n_trees)
    for (tx, ty), r, k in zip(tree_xy % size, radius, tone, strict=True):
        for dx in (-size, 0, size):
            for dy in (-size, 0, size):
                cx, cy = tx + dx + margin, ty + dy + margin
                if (
                    -r * 2 < cx < size + 2 * margin + r * 2
                    and -r * 2 < cy < size + 2 * margin + r * 2
                ):
                    ri = round(r)
                    sh = round(0.45 * r)
                    cv2.circle(
                        canvas, (int(cx) + sh, int(cy) + sh), ri, (28, 45, 34), -1, cv2.LINE_AA
                    )
                    cv2.circle(
                        canvas, (int(cx), int(cy)), ri, (40 * k, 88 * k, 56 * k), -1, cv2.LINE_AA
                    )
                    cv2.circle(
                        canvas,
                        (int(cx - 0.3 * r), int(cy - 0.3 * r)),
                        max(int(0.45 * r), 1),
                        (52 * k, 108 * k, 72 * k),
                        -1,
                        cv2.LINE_AA,
                    )
    out = canvas[margin : margin + size, margin : margin + size]
    # a last layer of grain over everything, roads and crowns included
    out = out * (np.float32(1.0) + np.float32(0.05) * fine + np.float32(0.03) * grain)[..., None]
    return _f32(np.clip(out, 0, 255))


def _mip_atlas(tex: F32) -> tuple[F32, int]:
    """Pack the pyramid of a tileable texture side by side, each level with a wrapped border
    of _MIP_PAD_PX: level l starts at x = 2T (1 - 2^-l) + 2 p l, y = 0, so a texel address
    is affine in 2^-l and l (cheap to compute per pixel)."""
    size = tex.shape[0]
    p = _MIP_PAD_PX
    levels = [tex]
    while levels[-1].shape[0] > 4:
        padded = cv2.copyMakeBorder(levels[-1], 4, 4, 4, 4, cv2.BORDER_WRAP)
        levels.append(_f32(cv2.pyrDown(padded))[2:-2, 2:-2])
    width = sum(lvl.shape[0] + 2 * p for lvl in levels)
    atlas = np.zeros((size + 2 * p, width, 3), np.float32)
    x = 0
    for lvl in levels:
        s = lvl.shape[0]
        atlas[: s + 2 * p, x : x + s + 2 * p] = cv2.copyMakeBorder(lvl, p, p, p, p, cv2.BORDER_WRAP)
        x += s + 2 * p
    return atlas, len(levels)


def _smoothstep(e0: float, e1: float, x: F32) -> F32:
    t = np.clip((x - np.float32(e0)) * np.float32(1.0 / (e1 - e0)), 0.0, 1.0)
    return _f32(t * t * (np.float32(3.0) - np.float32(2.0) * t))


def _sky_texture(rng: np.random.Generator, size: int, cloud_cover: float, haze_bgr: F32) -> F32:
    """Sky colours over the stereographic disc s = (d_n, d_e) / (|d| - d_down).

    The radius encodes elevation (r = 1 at the horizon: sin(el) = (1 - r^2) / (1 + r^2)),
    so the gradient and horizon haze are baked in; beyond the horizon it is pure haze, which
    is what the far ground fades into.
    """
    coords = np.linspace(-_SKY_RADIUS, _SKY_RADIUS, size, dtype=np.float32)
    sx, sy = np.meshgrid(coords, coords)  # x: east component, y: north component
    r2 = sx * sx + sy * sy
    sin_el = np.clip((1 - r2) / (1 + r2), 0.0, 1.0)
    zenith = np.array([200.0, 148.0, 96.0]) * rng.uniform(0.92, 1.05)
    grad = _f32(sin_el**0.55)

    # clouds live on a layer at infinity: the horizontal offset along the ray is
    # cot(el) = 2r / (1 - r^2), which compresses them toward the horizon like perspective
    lift = np.float32(2.0) / np.maximum(np.float32(1.0) - r2, np.float32(0.06))
    noise_px = 512
    scale = np.float32(110.0)
    mx = _f32((sx * lift * scale) % noise_px)
    my = _f32((sy * lift * scale) % noise_px)
    octaves = [_tile_noise(rng, noise_px, c) for c in (128, 48, 18, 6)]
    dens = octaves[0] + 0.55 * octaves[1] + 0.3 * octaves[2] + 0.15 * octaves[3]
    shade_n = _tile_noise(rng, noise_px, 40)
    wrap = cv2.BORDER_WRAP
    dens_s = _f32(cv2.remap(_f32(dens), mx, my, cv2.INTER_LINEAR, borderMode=wrap))
    coarse_s = _f32(cv2.remap(octaves[0], mx, my, cv2.INTER_LINEAR, borderMode=wrap))
    shade_s = _f32(cv2.remap(shade_n, mx, my, cv2.INTER_LINEAR, borderMode=wrap))
    # far clouds are sampled more sparsely than the noise varies: keep only the coarse
    # octave there so they do not alias into streaks
    far = _smoothstep(2.5, 7.0, _f32(lift * np.sqrt(r2)))
    dens_s = _f32(dens_s + (coarse_s * np.float32(1.2) - dens_s) * far)
    if cloud_cover > 0:
        above = sin_el[::4, ::4] > 0.05
        thr = float(np.quantile(dens_s[::4, ::4][above], 1.0 - cloud_cover))
        alpha = _smoothstep(thr - 0.05, thr + 0.45, dens_s) * _smoothstep(0.02, 0.2, sin_el)
        thick = np.clip(
            np.clip((dens_s - np.float32(thr)) * np.float32(0.5), 0, 0.6)
            + np.float32(0.125) * (shade_s + np.float32(1.0)),
            0,
            1,
        )
    else:
        alpha = np.zeros_like(sin_el)
        thick = alpha
    haze = _f32(np.exp(-sin_el / np.float32(0.07)))
    # the sky is a per-texel mix of four colours: haze, zenith blue, lit and shaded cloud
    clear = (1 - alpha) * (1 - haze)
    weights = np.stack(
        [
            (1 - grad) * clear + haze,
            grad * clear,
            (1 - thick) * alpha * (1 - haze),
            thick * alpha * (1 - haze),
        ],
        axis=-1,
    )
    colours = _f32(np.stack([haze_bgr, zenith, [246.0, 246.0, 248.0], [168.0, 170.0, 178.0]]))
    return _f32(weights.reshape(-1, 4) @ colours).reshape(size, size, 3)


# --------------------------------------------------------------------------- intruders


_CIRCLES = {
    n: np.stack(
        [
            np.cos(np.linspace(0, 2 * np.pi, n, endpoint=False)),
            np.sin(np.linspace(0, 2 * np.pi, n, endpoint=False)),
        ],
        axis=-1,
    )
    for n in (10, 12, 20)
}


def _ellipse(cx: float, cy: float, ax: float, ay: float, n: int = 20) -> NDArray[np.float64]:
    return np.asarray(_CIRCLES[n] * np.array([ax, ay]) + np.array([cx, cy]), dtype=np.float64)


def _bar(x0: float, y0: float, x1: float, y1: float, w: float) -> NDArray[np.float64]:
    d = np.array([x1 - x0, y1 - y0])
    nrm = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9) * (w / 2)
    p0, p1 = np.array([x0, y0]), np.array([x1, y1])
    return np.stack([p0 + nrm, p1 + nrm, p1 - nrm, p0 - nrm])


def _sprite(kind: str, phase: float) -> list[tuple[NDArray[np.float64], float]]:
    """Polygons (sprite units: span 1, x right, y up) with their opacity, drawn in order."""
    if kind == "bird":
        flap = math.radians(38.0) * math.sin(phase)
        elbow = 0.55 * flap
        polys: list[tuple[NDArray[np.float64], float]] = []
        for s in (-1.0, 1.0):
            wing = np.array(
                [
                    [s * 0.04, 0.03],
                    [s * 0.24 * math.cos(elbow), 0.24 * math.sin(elbow) + 0.035],
                    [s * 0.5 * math.cos(flap), 0.5 * math.sin(flap)],
                    [s * 0.25 * math.cos(elbow), 0.24 * math.sin(elbow) - 0.06],
                    [s * 0.05, -0.07],
                ]
            )
            polys.append((wing, 1.0))
        polys.append((_ellipse(0.0, -0.01, 0.07, 0.06), 1.0))
        polys.append((_ellipse(0.0, 0.06, 0.035, 0.035, 12), 1.0))
        polys.append((np.array([[-0.045, -0.05], [0.045, -0.05], [0.0, -0.17]]), 1.0))
        return polys
    fz = 0.45  # seen slightly from above/below: the X frame is foreshortened
    polys = []
    for k, (sx, sy) in enumerate(((-1, 1), (1, 1), (1, -1), (-1, -1))):
        flicker = 0.55 + 0.2 * math.sin(phase + k * math.pi / 2)
        polys.append((_ellipse(sx * 0.3, sy * 0.3 * fz, 0.2, 0.2 * fz), flicker))
    for sx, sy in ((-1, 1), (1, 1), (1, -1), (-1, -1)):
        polys.append((_bar(0.0, 0.0, sx * 0.3, sy * 0.3 * fz, 0.05), 1.0))
        polys.append((_ellipse(sx * 0.3, sy * 0.3 * fz, 0.04, 0.04, 10), 1.0))
    polys.append((_ellipse(0.0, 0.0, 0.11, 0.07), 1.0))
    polys.append((_bar(-0.07, -0.05, -0.1, -0.16, 0.025), 1.0))
    polys.append((_bar(0.07, -0.05, 0.1, -0.16, 0.025), 1.0))
    return polys


@dataclass(frozen=True, slots=True)
class _View:
    """What drawing an intruder needs to know about the camera and the air."""

    intr: Intrinsics
    pose: CameraPose
    r_wb: NDArray[np.float64]  # body-to-world rotation of `pose`
    haze: F32  # (4,) haze colour
    visibility_m: float


def _draw_intruder(img: F32, view: _View, obj: Intruder) -> ObjectTruth | None:
    """Composite one intruder into `img` in place; its truth, or None when nothing is drawn."""
    intr, pose, r_wb = view.intr, view.pose, view.r_wb
    rel = np.subtract(obj.position_ned_m, pose.position_ned_m)
    body = r_wb.T @ rel
    depth = float(body[0])
    if depth < _NEAR_M:
        return None
    cx = intr.cx + intr.fx * body[1] / depth
    cy = intr.cy + intr.fy * body[2] / depth
    span_px = math.sqrt(intr.fx * intr.fy) * obj.size_m / depth
    # sprite "up" follows world up as the camera sees it (so roll tilts the sprite)
    up_body = r_wb.T @ np.array([0.0, 0.0, -1.0])
    e_up = np.array([up_body[1], up_body[2]]) - np.array([body[1], body[2]]) * up_body[0] / depth
    nrm = float(np.hypot(*e_up))
    e_up = e_up / nrm if nrm > 1e-9 else np.array([0.0, -1.0])
    e_right = np.array([-e_up[1], e_up[0]])
    polys = []
    for pts, op in _sprite(obj.kind, obj.phase):
        img_pts = np.array([cx, cy]) + span_px * (
            pts[:, :1] * e_right[None, :] + pts[:, 1:] * e_up[None, :]
        )
        polys.append((img_pts, op))
    allp = np.concatenate([p for p, _ in polys])
    xmin, ymin = allp.min(axis=0)
    xmax, ymax = allp.max(axis=0)
    h, w = img.shape[:2]
    i0 = max(math.floor(xmin + 0.5) - 1, 0)
    i1 = min(math.floor(xmax + 0.5) + 1, w - 1)
    j0 = max(math.floor(ymin + 0.5) - 1, 0)
    j1 = min(math.floor(ymax + 0.5) + 1, h - 1)
    if i0 > i1 or j0 > j1:
        return None
    pw, ph = i1 - i0 + 1, j1 - j0 + 1
    ss = int(np.clip(64 // max(span_px, 1.0), 2, 8))
    while ss > 1 and pw * ph * ss * ss > 4_000_000:
        ss -= 1
    canvas = np.zeros((ph * ss, pw * ss), np.uint8)
    shift = 4
    for pts, op in polys:
        sub = ((pts - np.array([i0, j0])) + 0.5) * ss - 0.5
        cv2.fillPoly(
            canvas,
            [np.round(sub * (1 << shift)).astype(np.int32)],
            round(255 * op),
            cv2.LINE_AA,
            shift,
        )
    if ss > 1:
        alpha = _f32(cv2.resize(canvas, (pw, ph), interpolation=cv2.INTER_AREA)) / np.float32(255)
    else:
        alpha = _f32(canvas) / np.float32(255)
    if not alpha.any():
        return None
    region = img[j0 : j1 + 1, i0 : i1 + 1]
    wsum = float(alpha.sum())
    behind = (region * alpha[..., None]).sum(axis=(0, 1)) / wsum
    if obj.polarity == "dark":
        colour = behind * np.float32(0.38)
    else:
        colour = behind + (np.float32(255.0) - behind) * np.float32(0.7)
    # the air between the camera and the object veils it like the far ground
    trans = np.float32(math.exp(-float(np.linalg.norm(rel)) / view.visibility_m))
    colour = colour * trans + view.haze * (np.float32(1.0) - trans)
    region += alpha[..., None] * (_f32(colour)[None, None, :] - region)
    drawn = alpha > _ALPHA_DRAWN
    if not drawn.any():
        return None
    cols = np.flatnonzero(drawn.any(axis=0))
    rows = np.flatnonzero(drawn.any(axis=1))
    bbox = (
        int(i0 + cols[0]),
        int(j0 + rows[0]),
        int(cols[-1] - cols[0] + 1),
        int(rows[-1] - rows[0] + 1),
    )
    inside = bool(xmin >= -0.5 and ymin >= -0.5 and xmax <= w - 0.5 and ymax <= h - 0.5)
    return ObjectTruth(
        id=obj.id,
        bbox_px=bbox,
        center_px=(float(cx), float(cy)),
        size_px=float(max(xmax - xmin, ymax - ymin)),
        distance_m=float(np.linalg.norm(rel)),
        fully_inside=inside,
    )


# --------------------------------------------------------------------------- the world


@dataclass(frozen=True, slots=True)
class _Rays:
    """Per-Intrinsics constants: normalised pixel coordinates and ray lengths."""

    xn: F32  # (x - cx) / fx
    yn: F32  # (y - cy) / fy
    norm: F32  # |(1, xn, yn)|
    log_norm: F32
    haze: F32  # (H, W, 4) image of the haze colour, copied rather than broadcast (faster)


# the sensor noise is drawn as random bytes through an inverse-normal table: a Gaussian
# quantised to 256 quantiles (tails cut at 2.7 sigma, rescaled to unit variance), several
# times cheaper than Generator.normal at frame size
def _inverse_normal_lut() -> F32:
    dist = NormalDist()
    z = np.array([dist.inv_cdf((i + 0.5) / 256.0) for i in range(256)])
    return _f32((z / z.std()).reshape(1, 256))


_NOISE_LUT = _inverse_normal_lut()


class World:
    """A seeded static world (ground texture, sky) that renders camera frames from poses.

    Holds its textures and a per-Intrinsics cache of ray constants; rendering itself is a
    pure function of the arguments (the caller's Generator supplies the sensor noise).
    """

    def __init__(
        self,
        seed: int,
        *,
        ground_texture_m: float = 160.0,
        cloud_cover: float = 0.35,
        visibility_m: float = 2500.0,
    ) -> None:
        """`ground_texture_m` is the side of one ground tile, `cloud_cover` the fraction of
        the sky under cloud (0-1), `visibility_m` the haze e-folding distance."""
        if ground_texture_m <= 0:
            raise ValueError(f"ground_texture_m must be > 0, got {ground_texture_m}")
        if not 0.0 <= cloud_cover <= 1.0:
            raise ValueError(f"cloud_cover must be in [0, 1], got {cloud_cover}")
        if visibility_m <= 0:
            raise ValueError(f"visibility_m must be > 0, got {visibility_m}")
        rng = np.random.default_rng(seed)
        self.seed = seed
        self.ground_texture_m = float(ground_texture_m)
        self.visibility_m = float(visibility_m)
        self._texel_m = self.ground_texture_m / _GROUND_TEX_PX
        self._haze = _f32(np.array([222.0, 211.0, 200.0]) * rng.uniform(0.95, 1.03))
        ground = _ground_texture(rng, _GROUND_TEX_PX, self._texel_m)
        # four channels throughout: OpenCV's remap is about twice as fast on 4-channel
        # images as on 3-channel ones; the fourth channel is ignored
        atlas, self._n_levels = _mip_atlas(ground)
        # 8-bit texels: a quarter of the memory traffic, which is what remap is bound by
        self._atlas = np.asarray(
            cv2.cvtColor(np.clip(atlas + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_BGR2BGRA)
        )
        sky = _sky_texture(rng, _SKY_TEX_PX, cloud_cover, self._haze)
        self._sky = np.asarray(
            cv2.cvtColor(np.clip(sky + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_BGR2BGRA)
        )
        self._haze4 = _f32(np.append(self._haze, 1.0))
        grass = _tile_noise(rng, _DETAIL_TEX_PX, 2) + 0.7 * _tile_noise(rng, _DETAIL_TEX_PX, 6)
        self._detail_tex = _f32(np.clip(grass * np.float32(0.16), -0.45, 0.45))
        self._rays: dict[Intrinsics, _Rays] = {}

    def _rays_for(self, intr: Intrinsics) -> _Rays:
        rays = self._rays.get(intr)
        if rays is None:
            xs = (np.arange(intr.width, dtype=np.float64) - intr.cx) / intr.fx
            ys = (np.arange(intr.height, dtype=np.float64) - intr.cy) / intr.fy
            xn, yn = (_f32(a) for a in np.meshgrid(xs, ys))
            norm = _f32(np.sqrt(1.0 + xn * xn + yn * yn))
            haze = np.empty((intr.height, intr.width, 4), np.float32)
            haze[:] = self._haze4
            rays = _Rays(xn, yn, norm, _f32(np.log(norm)), haze)
            self._rays[intr] = rays
        return rays

    def _ground(
        self, intr: Intrinsics, pose: CameraPose, d: list[F32], norm: F32, log_norm: F32
    ) -> tuple[F32, F32]:
        """(mip-mapped ground colour, fog transmittance) along world rays `d` (N, E, D)."""
        d_n, d_e, d_down = d
        h = _altitude_m(pose)
        dd = _at_least(d_down, 1e-7)
        # beyond 12 visibility lengths the ground is invisible; clipping keeps precision
        t = _at_most(np.float32(h) / dd, 12.0 * self.visibility_m)
        trans = _f32(cv2.exp(t * norm * np.float32(-1.0 / self.visibility_m)))
        size = np.float32(_GROUND_TEX_PX)
        inv_size = np.float32(1.0 / _GROUND_TEX_PX)
        t *= np.float32(1.0 / self._texel_m)
        n0, e0 = (
            np.float32((c % self.ground_texture_m) / self._texel_m) for c in pose.position_ned_m[:2]
        )
        u0 = t * d_e
        u0 += e0
        u0 -= np.floor(u0 * inv_size) * size
        v0 = t * d_n
        v0 += n0
        v0 -= np.floor(v0 * inv_size) * size
        # level of detail from a pixel's footprint on the ground: h |d| / (f d_down^2)
        # metres along its long axis, |d| / d_down times less across. Isotropic mip-mapping
        # on the long axis blurs grazing ground across as well; going up to half an octave
        # finer (at most 1.4x undersampled along the long axis) keeps it sharper without
        # visible aliasing. The sub-texel detail layer follows the long axis strictly.
        f = math.sqrt(intr.fx * intr.fy)
        k = math.log(h / (f * self._texel_m))
        log_dd = _f32(cv2.log(dd))
        lod = log_norm + np.float32(k)
        lod -= np.float32(2.0) * log_dd
        lod *= np.float32(1.0 / math.log(2.0))
        detail = self._detail(u0, v0, lod)
        lod -= _at_most(_f32(log_norm - log_dd), 0.5 * math.log(2.0)) * np.float32(
            1.0 / math.log(2.0)
        )
        np.clip(lod, np.float32(0.0), np.float32(self._n_levels - 1.001), out=lod)
        a = np.floor(lod)
        frac = lod - a
        # level l starts at x = 2T (1 - 2^-l) + 2p l (see _mip_atlas); level-l texel
        # coordinates are level-0 ones times 2^-l (pyrDown keeps texel centres aligned)
        p = np.float32(_MIP_PAD_PX)
        u0 -= np.float32(2.0) * size
        s_a = _f32(cv2.exp(a * np.float32(-math.log(2.0))))
        base_x = a * np.float32(2.0 * _MIP_PAD_PX)
        base_x += np.float32(2.0) * size + p
        xa = u0 * s_a
        xa += base_x
        ya = v0 * s_a
        ya += p
        ground = cv2.remap(self._atlas, xa, ya, cv2.INTER_LINEAR).astype(np.float32)
        # the next level is only needed where the blend uses it: a low camera sees much
        # of the ground magnified (level 0 alone)
        rows = np.flatnonzero(frac.max(axis=1) > 0)
        if len(rows):
            b0, b1 = int(rows[0]), int(rows[-1]) + 1
            s_b = s_a[b0:b1] * np.float32(0.5)
            xb = u0[b0:b1] * s_b
            xb += base_x[b0:b1]
            xb += np.float32(2.0) * p
            yb = v0[b0:b1] * s_b
            yb += p
            gb = cv2.remap(self._atlas, xb, yb, cv2.INTER_LINEAR).astype(np.float32)
            f = frac[b0:b1]
            band = ground[b0:b1]
            cv2.blendLinear(band.copy(), gb, _f32(np.float32(1.0) - f), f, dst=band)
        if detail is not None:
            j0, j1, gain = detail
            ground[j0:j1] *= gain[..., None]
        return ground, trans

    def _detail(self, u0: F32, v0: F32, lod: F32) -> tuple[int, int, F32] | None:
        """Rows and brightness gain of the sub-texel detail layer (grass, clods), which
        fades in where the ground texture is magnified, i.e. close to a low camera."""
        amp = lod * np.float32(-1.0 / _DETAIL_FADE_LOD)
        amp -= np.float32((_DETAIL_LOG2 - _DETAIL_FADE_LOD) / _DETAIL_FADE_LOD)
        np.clip(amp, np.float32(0.0), np.float32(1.0), out=amp)
        rows = np.flatnonzero(amp.max(axis=1) > 0)
        if not len(rows):
            return None
        j0, j1 = int(rows[0]), int(rows[-1]) + 1
        period = np.float32(_DETAIL_TEX_PX)
        scale = np.float32(2**_DETAIL_LOG2)
        ud = u0[j0:j1] * scale
        ud -= np.floor(ud * np.float32(1.0 / _DETAIL_TEX_PX)) * period
        vd = v0[j0:j1] * scale
        vd -= np.floor(vd * np.float32(1.0 / _DETAIL_TEX_PX)) * period
        det = _f32(
            cv2.remap(self._detail_tex, ud, vd, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        )
        det *= amp[j0:j1]
        det += np.float32(1.0)
        return j0, j1, det

    def _sky_colour(self, d: list[F32], norm: F32, dst: F32) -> F32:
        d_n, d_e, d_down = d
        den = _at_least(_f32(norm - d_down), 1e-4)
        inv = np.float32((_SKY_TEX_PX - 1) / (2 * _SKY_RADIUS)) / den
        off = np.float32((_SKY_TEX_PX - 1) / 2)
        lim = np.float32(2 * _SKY_TEX_PX)
        mx = d_e * inv
        mx += off
        my = d_n * inv
        my += off
        np.clip(mx, -lim, lim, out=mx)
        np.clip(my, -lim, lim, out=my)
        sky = cv2.remap(self._sky, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        dst[:] = sky
        return dst

    def render_background(self, intr: Intrinsics, pose: CameraPose) -> F32:
        """The static world as float32 BGR (H, W, 3), before intruders and sensor effects."""
        return _f32(cv2.cvtColor(self._background(intr, pose), cv2.COLOR_BGRA2BGR))

    def _background(self, intr: Intrinsics, pose: CameraPose) -> F32:
        """The static world as float32 (H, W, 4): BGR and an ignored channel."""
        rays = self._rays_for(intr)
        r = pose.rotation().astype(np.float32)
        # d_down is linear in the normalised coordinates, so each row's extremes are at its
        # ends: only the band of rows that sees ground (sky) is textured with ground (sky)
        ends = r[2, 0] + r[2, 1] * rays.xn[:, [0, -1]] + r[2, 2] * rays.yn[:, [0, -1]]
        ground_rows = np.flatnonzero(ends.max(axis=1) > 0)
        sky_rows = np.flatnonzero(ends.min(axis=1) <= 0)
        # rows that see no sky keep the haze colour: the far ground fades into it, and it
        # is what the sky is below the horizon
        out = rays.haze.copy()

        def rays_in(j0: int, j1: int) -> list[F32]:
            xn, yn = rays.xn[j0:j1], rays.yn[j0:j1]
            return [xn * r[k, 1] + yn * r[k, 2] + r[k, 0] for k in range(3)]

        if len(sky_rows):
            s0, s1 = int(sky_rows[0]), int(sky_rows[-1]) + 1
            self._sky_colour(rays_in(s0, s1), rays.norm[s0:s1], out[s0:s1])
        if len(ground_rows):
            g0, g1 = int(ground_rows[0]), int(ground_rows[-1]) + 1
            band = out[g0:g1]
            ground, trans = self._ground(
                intr, pose, rays_in(g0, g1), rays.norm[g0:g1], rays.log_norm[g0:g1]
            )
            behind = band.copy() if len(sky_rows) else rays.haze[g0:g1]
            cv2.blendLinear(ground, behind, trans, _f32(np.float32(1.0) - trans), dst=band)
        return out

    def render(
        self,
        intr: Intrinsics,
        pose: CameraPose,
        intruders: Sequence[Intruder],
        appearance: Appearance,
        rng: np.random.Generator,
    ) -> RenderedFrame:
        """Render the camera frame at `pose`; `rng` draws the sensor noise only."""
        img = self._background(intr, pose)
        view = _View(intr, pose, pose.rotation(), self._haze4, self.visibility_m)
        # far to near, so nearer objects occlude farther ones; truth in the caller's order
        dist = [math.dist(o.position_ned_m, pose.position_ned_m) for o in intruders]
        truths: dict[int, ObjectTruth] = {}
        for i in sorted(range(len(intruders)), key=lambda i: -dist[i]):
            truth = _draw_intruder(img, view, intruders[i])
            if truth is not None:
                truths[i] = truth
        objects = tuple(truths[i] for i in sorted(truths))
        if appearance.noise_sigma > 0:
            # one noise value per pixel shared by the channels (luminance noise): a grey
            # conversion sees exactly noise_sigma, and it costs a third of per-channel noise
            raw = np.frombuffer(rng.bytes(img.shape[0] * img.shape[1]), np.uint8)
            grey = cv2.LUT(raw.reshape(img.shape[:2]), _NOISE_LUT)
            noise = cv2.merge([grey, grey, grey, grey])
            out = cv2.addWeighted(
                img,
                appearance.gain,
                noise,
                appearance.noise_sigma,
                appearance.offset,
                dtype=cv2.CV_8U,
            )
        else:
            out = cv2.addWeighted(
                img, appearance.gain, img, 0.0, appearance.offset, dtype=cv2.CV_8U
            )
        image = np.asarray(cv2.cvtColor(out, cv2.COLOR_BGRA2BGR), dtype=np.uint8)
        if appearance.jpeg_quality is not None:
            ok, buf = cv2.imencode(
                ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, appearance.jpeg_quality]
            )
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            image = np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR), dtype=np.uint8)
        return RenderedFrame(image=image, objects=objects)

    def background_flow(self, intr: Intrinsics, pose_prev: CameraPose, pose_cur: CameraPose) -> F32:
        """(H, W, 2) exact flow of the static world anchored at the CURRENT frame: for each
        pixel of the current frame, (x_cur - x_prev, y_cur - y_prev) of the same world point
        (ground point for ground pixels; a direction at infinity for sky pixels, so only
        rotation moves it). NaN where that point was behind the previous camera."""
        rays = self._rays_for(intr)
        fx_, fy_ = _flow_normalised(rays.xn, rays.yn, intr, pose_prev, pose_cur)
        return _f32(cv2.merge([fx_, fy_]))
