"""Configuration: frozen pydantic models, one per component, loaded once and passed in explicitly.

Unknown keys are rejected. ``load_config`` reports every problem at once with its TOML path, the
bad value and the reason (``ConfigError``), and applies ``SIDESTEP_<SECTION>__<KEY>`` environment
overrides (nested sections join with ``__``, e.g. ``SIDESTEP_VISION__DETECT__K_SIGMA=4``).
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from service.errors import ConfigError

ENV_PREFIX = "SIDESTEP_"


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


# --- vision -------------------------------------------------------------------------------------


class PrefilterConfig(_Section):
    """Spatio-temporal Gaussian smoothing before the flow."""

    sigma_px: float = Field(1.0, ge=0.0, le=10.0)
    temporal_alpha: float = Field(0.0, ge=0.0, lt=1.0)  # recursive weight of the previous frame
    pyramid_level: int = Field(1, ge=0, le=3)  # work on the frame reduced 2**level times


class FlowConfig(_Section):
    """Block-matching optical flow (the paper's combined method)."""

    block_px: int = Field(8, gt=0, le=64)  # block side at the working resolution
    levels: int = Field(3, ge=1, le=5)  # pyramid levels of the coarse-to-fine search
    coarse_radius_px: int = Field(2, ge=1, le=8)  # exhaustive radius at the coarsest level
    refine_radius_px: int = Field(1, ge=1, le=3)  # diamond steps at the intermediate levels
    # Finest level: Lucas-Kanade steps ("gradient"; the first from the integer match, then from
    # bilinear fetches, checked by SAD) or diamond steps before the fit of the SAD minimum.
    refine_iterations: int = Field(2, ge=1, le=4)
    subpixel: Literal["parabola", "equiangular", "gradient", "none"] = "gradient"  # SAD minimum
    max_flow_px: int = Field(24, ge=2, le=128)  # largest vector searched, working-image px
    texture_floor: float = Field(1.0, gt=0.0)  # sqrt(min eigenvalue) of grad tensor: weight 1/2
    distinct_floor: float = Field(0.5, gt=0.0)  # SAD rise around the minimum that weighs 1/2
    # Blocks weighing less than this take their vector partly (all of it at weight 0) from
    # their trusted neighbourhood; their weight stays as it was. 0 turns it off.
    fill_below: float = Field(0.3, ge=0.0, le=1.0)
    # Blocks the ego-motion does not explain (their motion-compensated difference stands out
    # by the detector's change_ratio, yet their vector is the background's: an object faster
    # than the candidates reach, or smaller than its block) are searched again this far around
    # the ego-motion's vector, working px (0: off), the most changed first, at most
    # ``rescan_blocks`` of them per frame.
    rescan_radius_px: int = Field(10, ge=0, le=32)
    rescan_blocks: int = Field(16, ge=1, le=256)


class EgoMotionConfig(_Section):
    """Robust fit of the camera's own motion to the weighted block field."""

    model: Literal["affine", "homography"] = "homography"  # the richest model fitted
    iterations: int = Field(4, ge=1, le=50)  # IRLS iterations
    huber_px: float = Field(0.5, gt=0.0)  # Huber threshold on the residual
    inlier_px: float = Field(1.5, gt=0.0)  # a block agrees with a model within this residual
    min_support: float = Field(0.02, gt=0.0, le=1.0)  # min fraction of blocks that agree
    min_inlier_fraction: float = Field(0.5, gt=0.0, le=1.0)  # of the trusted weight that agrees
    min_weight: float = Field(0.1, ge=0.0, le=1.0)  # block weight that counts as trustworthy
    hold_frames: int = Field(3, ge=0)  # invalid fit: detect with the last valid motion this long
    # With the camera's intrinsics: a pure rotation competes where the agreeing blocks are too
    # compact for a homography (it extrapolates right where an affine map bends away).
    rotation: bool = True
    # Blocks too weak to trust whose texture is an edge (a corrugated wall, a roof line) join
    # the fit with the one component their flow fixes, across the edge.
    edges: bool = True


class DetectConfig(_Section):
    """Threshold T_V = |mu| + K sigma on residual speed (paper eq. 4) and clustering.

    The speed a block is tested with is its residual speed times ``min(weight / full_weight,
    1)``: a poorly textured block's flow is that much less certain, so it must move that much
    more to count. With the motion-compensated difference from the flow step, a block must
    also have changed ``change_ratio`` times more than the blocks around it.
    """

    k_sigma: float = Field(4.0, gt=0.0)
    ma_alpha: float = Field(0.05, gt=0.0, le=1.0)  # moving-average weight of mu and sigma
    stats_blocks: int = Field(64, ge=1)  # a frame with this many trusted blocks counts fully
    prior_mu: float = Field(0.1, ge=0.0)  # px/frame: mu and sigma before any statistics
    prior_sigma: float = Field(0.1, ge=0.0)
    min_speed_px_per_frame: float = Field(0.8, ge=0.0)  # floor under T_V
    # Where lower, the floor from the frame's own residual tail (0: off): this many times the
    # 99th percentile of its trusted blocks' tested speeds, not below the next key.
    tail_floor_ratio: float = Field(0.0, ge=0.0)
    tail_floor_min_px_per_frame: float = Field(0.4, ge=0.0)
    min_weight: float = Field(0.1, ge=0.0, le=1.0)  # blocks below this weight never detect
    full_weight: float = Field(0.4, gt=0.0, le=1.0)  # block weight whose speed counts in full
    # Residual along a block's edge counts sqrt(lambda_min / lambda_max) of its structure tensor,
    # but at least sqrt(aperture_floor) (1: the plain speed).
    aperture_floor: float = Field(0.1, ge=0.0, le=1.0)
    track_ratio: float = Field(0.6, gt=0.0, le=1.0)  # T_V is this much lower at a track
    border_ratio: float = Field(3.0, ge=1.0)  # ... and this much higher near the frame's edge
    border_blocks: int = Field(2, ge=0)  # rings of blocks along the edge that border_ratio covers
    change_ratio: float = Field(3.0, ge=0.0)  # compensated difference vs the local one (0: off)
    # A block whose own content changed a lot counts on its plain speed (an object over an edge
    # of the background), if its aperture-tested speed still reaches this fraction of T_V
    # (0: on its plain speed alone; an edge that merely slides along itself does not).
    own_change_speed_ratio: float = Field(0.45, ge=0.0, le=1.0)
    max_area_fraction: float = Field(0.25, gt=0.0, le=1.0)  # larger blobs are a bad ego fit
    # A confirmed track the motion cue misses in a frame is still present where, around its
    # predicted position, the motion-compensated difference changed presence_ratio times what
    # the blocks around show and by presence_min_change grey levels (cue "change"; 0: off).
    presence_ratio: float = Field(8.0, ge=0.0)
    presence_min_change: float = Field(8.0, ge=0.0)
    # Without a valid ego-motion, each patch of trusted blocks is taken against the median
    # residual of the trusted blocks outside it, where there are enough (off: against the held
    # or no motion alone).
    against_rest: bool = True
    # Centre, box and size from the object's own pixels where it stands out from a plain
    # background (see service/vision/extent.py); off: from its blocks.
    extent: bool = True
    extent_k_spread: float = Field(4.0, gt=0.0)  # object pixels: this many background spreads off
    extent_min_contrast: float = Field(10.0, ge=0.0)  # ... and at least this many grey levels


class TrackConfig(_Section):
    """Association, confirmation (m consistent hits of n frames) and ending of tracks."""

    gate_px: float = Field(24.0, gt=0.0)  # around the motion-compensated prediction
    # A consistent hit: the track moved against the background at least (1 - flow_gate_ratio)
    # of what its flow, summed since an anchor, says, less flow_gate_px.
    flow_gate_px: float = Field(4.0, gt=0.0)
    flow_gate_ratio: float = Field(0.5, ge=0.0, le=1.0)
    anchor_frames: int = Field(10, ge=2, le=64)  # the flow is checked over up to this many frames
    confirm_hits: int = Field(3, ge=1)  # m
    confirm_window: int = Field(5, ge=1)  # n
    max_misses: int = Field(5, ge=1)
    velocity_alpha: float = Field(0.5, gt=0.0, le=1.0)  # smoothing of a track's velocities
    growth_frames: int = Field(15, ge=3, le=64)  # hits the size growth rate is fitted over
    growth_alpha: float = Field(0.3, gt=0.0, le=1.0)  # smoothing of the size growth rate

    @model_validator(mode="after")
    def _m_of_n(self) -> TrackConfig:
        if self.confirm_hits > self.confirm_window:
            raise ValueError("confirm_hits must not exceed confirm_window (m of n)")
        return self


class AppearanceConfig(_Section):
    """The appearance cue (service/vision/appearance.py): spots that stand out from a plain
    background, watched until they loom or move against it, then detections."""

    enabled: bool = True
    pyramid_level: int = Field(1, ge=0, le=3)  # on the frame reduced 2**level times
    max_size_px: int = Field(25, ge=3, le=99)  # the horizontal line of the top-hat, input px
    min_contrast: float = Field(6.0, gt=0.0)  # grey levels off the background, reduced frame
    min_ratio: float = Field(6.0, gt=1.0)  # response over the mean response around it
    ratio_window_px: int = Field(51, ge=3)  # ... over a square this wide, input px
    max_aspect: float = Field(3.0, ge=1.0)  # a spot's box: neither side over this x the other + 1
    max_ring: float = Field(0.3, gt=0.0, le=1.0)  # the ring around it: response <= this x contrast
    max_candidates: int = Field(16, ge=1, le=256)  # per frame, the highest ratio first
    gate_px: float = Field(6.0, gt=0.0)  # association gate (plus half the size), input px
    max_misses: int = Field(3, ge=0)  # frames without a sighting before a watch ends
    velocity_alpha: float = Field(0.3, gt=0.0, le=1.0)  # smoothing of the drift per frame
    min_frames: int = Field(12, ge=4)  # sightings before a candidate can be promoted
    history_frames: int = Field(45, ge=4, le=300)  # sightings the growth is fitted over
    min_growth_per_s: float = Field(0.15, gt=0.0)  # growth faster than the background, 1/s
    min_growth_t: float = Field(4.0, gt=0.0)  # ... with this t-statistic
    min_residual_px_per_frame: float = Field(0.3, gt=0.0)  # or drift against it, px/frame
    promote_frames: int = Field(4, ge=1)  # ... at this many sightings in a row
    max_sweep_px_per_frame: float = Field(1.5, gt=0.0)  # moving faster in the image: start over
    max_roll_deg: float = Field(3.0, gt=0.0)  # ... or the camera rolled more since: start over
    hold_frames: int = Field(30, ge=0)  # watched afresh, a detection stays one this long at most

    @model_validator(mode="after")
    def _history(self) -> AppearanceConfig:
        if self.history_frames < self.min_frames:
            raise ValueError("history_frames must be at least min_frames")
        return self


class VisionConfig(_Section):
    # OpenCV worker threads (0: OpenCV's default, one per core). At 640x480 on a companion
    # computer's few cores, one thread costs least: a pool's hand-offs and spinning cost more
    # CPU than the small images' parallelism saves.
    threads: int = Field(1, ge=0, le=64)
    # Keep freed frame buffers for the next frame (glibc's allocator) instead of touching fresh
    # pages every frame: offline (`sidestep detect`, tools.evaluate) a quarter less time a
    # frame; in the service, paced at 30 FPS, within the machine's noise.
    reuse_memory: bool = True
    prefilter: PrefilterConfig = PrefilterConfig()
    flow: FlowConfig = FlowConfig()
    egomotion: EgoMotionConfig = EgoMotionConfig()
    detect: DetectConfig = DetectConfig()
    track: TrackConfig = TrackConfig()
    appearance: AppearanceConfig = AppearanceConfig()


# --- camera -------------------------------------------------------------------------------------


class CameraConfig(_Section):
    """Where frames come from and the camera model (intrinsics and mounting)."""

    source: str = "synthetic"  # "synthetic", V4L2 index or /dev/videoN, file, URL, GStreamer
    width: int = Field(640, gt=0)
    height: int = Field(480, gt=0)
    fps: float = Field(30.0, gt=0.0)
    fourcc: str | None = None  # e.g. "MJPG" for V4L2
    loop: bool = False  # video files: start again at the end
    pace: bool = True  # video files: deliver at their own fps (False: as fast as possible)
    hfov_deg: float = Field(70.0, gt=1.0, lt=179.0)
    fx: float | None = Field(None, gt=0.0)  # fx/fy/cx/cy override hfov_deg when all are set
    fy: float | None = Field(None, gt=0.0)
    cx: float | None = None
    cy: float | None = None
    mount_pitch_deg: float = Field(0.0, ge=-90.0, le=90.0)  # up-positive, relative to the body
    mount_yaw_deg: float = Field(0.0, ge=-180.0, le=180.0)
    reconnect_initial_s: float = Field(0.5, gt=0.0)
    reconnect_max_s: float = Field(10.0, gt=0.0)
    frame_timeout_s: float = Field(1.0, gt=0.0)  # no frame for this long: camera lost
    synthetic_seed: int = Field(0, ge=0)  # source "synthetic": the rendered world's seed
    # Source "synthetic": a scripted intruder crosses ahead every this many seconds (0: none).
    synthetic_intruder_every_s: float = Field(20.0, ge=0.0)
    # Source "synthetic": render in a child process, as a real camera works outside the service
    # (False: in the service's own process, sharing its interpreter and cores' GIL).
    synthetic_process: bool = True

    @model_validator(mode="after")
    def _intrinsics_all_or_none(self) -> CameraConfig:
        given = [v is not None for v in (self.fx, self.fy, self.cx, self.cy)]
        if any(given) and not all(given):
            raise ValueError("fx, fy, cx and cy must be given together (or none: hfov_deg)")
        return self


# --- vehicle ------------------------------------------------------------------------------------


class VehicleConfig(_Section):
    """The autopilot link (MAVSDK) and what we may command."""

    url: str = "udpin://127.0.0.1:14540"  # "none" for no vehicle
    connect_timeout_s: float = Field(30.0, gt=0.0)
    command_timeout_s: float = Field(3.0, gt=0.0)
    mode_confirm_timeout_s: float = Field(3.0, gt=0.0)  # confirm every mode change from telemetry
    setpoint_rate_hz: float = Field(20.0, ge=10.0, le=100.0)
    telemetry_rate_hz: float = Field(20.0, gt=0.0)
    link_timeout_s: float = Field(2.0, gt=0.0)
    set_loss_action_hold: bool = False  # set COM_OBL_RC_ACT=5 (Hold) at start-up if it is not
    statustext: bool = True  # tell the ground station what sidestep did
    # A velocity setpoint not re-issued within this is stale: streaming stops and we command HOLD.
    setpoint_timeout_s: float = Field(0.3, gt=0.0, le=2.0)
    # Wait this long for telemetry to show a requested mode before sending the request again;
    # above PX4's 1 Hz HEARTBEAT, which is where MAVSDK reads the flight mode from.
    mode_retry_interval_s: float = Field(1.2, gt=0.0)
    # The autopilot's MAVLink system id; None: the first system with an autopilot component.
    autopilot_system_id: int | None = Field(None, ge=1, le=255)


# --- decision -----------------------------------------------------------------------------------


class ThreatConfig(_Section):
    """When a confirmed track threatens the flight path."""

    corridor_deg: float = Field(12.0, gt=0.0, le=60.0)  # half-angle of the potential path
    caution_deg: float = Field(25.0, gt=0.0, le=90.0)
    max_los_rate_deg_s: float = Field(3.0, gt=0.0)  # small line-of-sight rate = collision course
    # ... or the miss it predicts is within this many object sizes: LOS rate x time to contact
    # / angular size (range-free; a close object on a collision course sweeps fast)
    max_miss_sizes: float = Field(6.0, ge=0.0)
    min_growth_per_s: float = Field(0.05, ge=0.0)  # looming needed to call it approaching
    avoid_ttc_s: float = Field(6.0, gt=0.0)
    stop_ttc_s: float = Field(2.5, gt=0.0)
    confirm_frames: int = Field(3, ge=1)
    min_path_speed_m_s: float = Field(0.5, ge=0.0)  # slower: hovering, the path is the heading
    los_window_s: float = Field(0.5, gt=0.0, le=5.0)  # the line-of-sight rate is fitted over this


class DecisionConfig(_Section):
    """The avoid / hold-until-clear / resume state machine and its bounds."""

    allowed_modes: tuple[str, ...] = ("MISSION", "HOLD", "POSCTL", "OFFBOARD")
    action: Literal["avoid", "hold", "reroute"] = "avoid"
    max_speed_m_s: float = Field(5.0, gt=0.0, le=15.0)
    # The sidestep's vertical part (at most 0.6 of max_speed_m_s; 0: level): up, or down from an
    # object above. Vertical acceleration is limited apart from the horizontal one that braking
    # uses up, and vertical speed is low: diagonal beats both level and straight up or down.
    vertical_m_s: float = Field(3.0, ge=0.0, le=15.0)
    # A sidestep climbs at most this far above where sidestep took the vehicle in an episode.
    max_climb_m: float = Field(10.0, ge=0.0)
    max_avoid_s: float = Field(6.0, gt=0.0)
    min_avoid_s: float = Field(2.0, ge=0.0)  # a sidestep lasts at least this (0: until clear)
    clear_s: float = Field(2.0, gt=0.0)  # T_clear: path clear this long before resuming
    # A hold whose path stays blocked this long by an object that does not close in (one
    # hovering in the path) goes around it: a sidestep, counted like a re-trigger.
    blocked_s: float = Field(10.0, gt=0.0)
    min_altitude_m: float = Field(5.0, ge=0.0)  # no vertical escape below this
    max_retriggers: int = Field(2, ge=0)  # per track, then hold for the operator
    perception_timeout_s: float = Field(0.5, gt=0.0)
    reroute_offset_m: float = Field(15.0, gt=0.0)
    rtl_on_operator_hold_s: float | None = Field(None, gt=0.0)  # RTL failsafe, off by default
    safety_radius_m: float = Field(5.0, gt=0.0)
    mode_change_lag_s: float = Field(1.5, gt=0.0)  # telemetry may show the old mode this long
    telemetry_timeout_s: float = Field(2.0, gt=0.0)  # older telemetry: link lost
    ego_invalid_timeout_s: float = Field(1.0, gt=0.0)  # ego-motion invalid this long: blind
    resume_confirm_s: float = Field(3.0, gt=0.0)  # telemetry must show the resumed mode within
    resume_retries: int = Field(2, ge=0)  # then hold for the operator


# --- service ------------------------------------------------------------------------------------


class HealthConfig(_Section):
    """The read-only HTTP endpoint."""

    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    debug_frames: bool = False  # /debug/frame.jpg and /debug/stream
    frame_budget_s: float = Field(1.0, gt=0.0)  # /readyz: a frame within this
    lag_budget_s: float = Field(0.2, gt=0.0)  # /readyz: capture-to-decision within this
    heartbeat_budget_s: float = Field(2.0, gt=0.0)  # /healthz: every stage beat within this


class LoggingConfig(_Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "json", "console"] = "auto"  # auto: console on a TTY, JSON otherwise


class RecorderConfig(_Section):
    enabled: bool = False
    directory: str = "/var/lib/sidestep/recordings"
    max_bytes: int = Field(50_000_000, gt=0)
    keep_files: int = Field(10, ge=1)
    video: bool = False


class Config(_Section):
    vision: VisionConfig = VisionConfig()
    camera: CameraConfig = CameraConfig()
    vehicle: VehicleConfig = VehicleConfig()
    threat: ThreatConfig = ThreatConfig()
    decision: DecisionConfig = DecisionConfig()
    health: HealthConfig = HealthConfig()
    logging: LoggingConfig = LoggingConfig()
    recorder: RecorderConfig = RecorderConfig()

    def digest(self) -> str:
        """A short stable hash of the effective configuration, for /status and logs."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def _env_overrides(environ: Mapping[str, str]) -> dict[str, Any]:
    """``SIDESTEP_A__B__C=value`` -> ``{"a": {"b": {"c": value}}}``; values parse as TOML."""
    tree: dict[str, Any] = {}
    for name, raw in environ.items():
        if not name.startswith(ENV_PREFIX) or "__" not in name:
            continue
        keys = name[len(ENV_PREFIX) :].lower().split("__")
        try:
            value: Any = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # a bare string
        node = tree
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
    return tree


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def config_from_mapping(data: Mapping[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed TOML mapping; every problem is reported at once."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            path = ".".join(str(p) for p in err["loc"]) or "<root>"
            reason = err["msg"]
            if err["type"] == "extra_forbidden":
                reason = "unknown key"
            problems.append((path, err.get("input"), reason))
        raise ConfigError(source, problems) from None


def load_config(path: str | Path | None, environ: Mapping[str, str] | None = None) -> Config:
    """Load ``path`` (None: the built-in defaults), apply environment overrides, validate."""
    data: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(source, [("<file>", source, exc.strerror or str(exc))]) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(source, [("<toml>", None, f"not valid TOML: {exc}")]) from None
    return config_from_mapping(with_env_overrides(data, environ), source)


def with_env_overrides(
    data: Mapping[str, Any], environ: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """``data`` (a parsed TOML mapping) with the ``SIDESTEP_<SECTION>__<KEY>`` overrides of
    ``environ`` (None: the process's environment) laid over it."""
    overrides = _env_overrides(os.environ if environ is None else environ)
    return _merge(dict(data), overrides)
