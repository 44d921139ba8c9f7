"""The daemon's own cost: capture-to-decision latency, CPU, memory, drops, /healthz latency.

    python -m tools.bench_service [--json] [--seconds S] [--repeats N] [--width W --height H]
                                  [--fps F]

Runs the real service (``service.app.App``: every stage, channel, the health server, the decision
core; vehicle "none") in this process, in two phases of ``--seconds`` each, after a warm-up:

- ``paced``: the synthetic camera (rendered on a `ScriptedFlight`, intruders crossing) at
  ``--fps`` (30) and ``--width x --height`` (640x480): the service as it runs on a drone. With
  ``--camera prerendered`` (the default) its frames are rendered before the phase starts, into
  a file (in /dev/shm where they fit in a quarter of the available memory, else the temp
  directory) the camera then reads at ``--fps``: a camera's work is done by its sensor and driver,
  not by a core beside the service, and the renderer (18-52 ms of one core a frame at 640x480)
  mostly cannot keep up with 30 FPS on a 2-core machine. ``--camera live`` renders each frame
  as it is read, in a child process.
- ``max_rate``: an unpaced in-memory camera replaying pre-rendered synthetic frames as fast as
  the capture stage can take them: the latest-wins channels must drop frames, never queue them,
  and the latency must stay bounded; /healthz must stay responsive.

Measured over the window only (not start-up):
- ``latency_ms``: now - frame.t_capture when the decide stage has decided on the frame (t_capture
  is stamped at grab), p50/p99/max over every decided frame.
- ``cpu_percent``: CPU time / wall time, in percent of ONE core: the process (getrusage, all
  threads) and the synthetic camera's render process (/proc), which stands in for a camera's
  own hardware (``camera.synthetic_process``). That camera's share (``camera_cpu_percent``: the
  render process and the reading thread) and the rest (``service_cpu_percent``, the /healthz
  client thread's own CPU also taken out) are reported beside it. The target is the service's.
- ``rss_mb``: peak resident set size of the phase's process (VmHWM; each phase runs in a
  fresh interpreter). ``camera_rss_mb`` is what opening the camera and its first read
  added (the synthetic world's textures, or the replayed frames), ``service_rss_mb`` the rest.
- ``fps_in`` / ``fps_processed``: frames captured / decided per second; ``dropped``: frames
  replaced unread in the frame, flow and tracks channels.
- ``healthz_ms_p99``: GET /healthz over loopback HTTP from a client thread, 20 per second.
- ``stage_ms``: per-stage time (flow, perceive) p50/p99, as the event loop sees it (the thread
  hops included); ``stage_cpu_ms`` the CPU time of each stage's own work per frame (its worker
  thread's, ``sidestep_stage_cpu_seconds`` in /metrics), ``stage_cpu_percent`` the same over the
  window in percent of one core, and ``rest_cpu_percent`` what of ``service_cpu_percent`` is left
  (the event loop: channels, thread hops, the decide stage, HTTP, metrics, logging).

``--repeats N`` runs the paced phase N times (each in a fresh interpreter): the figures are those
of the run with the median service CPU, ``paced_runs`` has every run in brief, the min / median
/ max of the CPU and of the p99 latency, and how many runs met each target.

``--json`` prints the paced phase's figures at the top level (``latency_ms`` {p50, p99, max},
``cpu_percent``, ``rss_mb``, ``fps_in``, ``fps_processed``, ``dropped``, ...) except
``healthz_ms_p99``, which is the max-rate phase's (the loop's responsiveness under the heaviest
load); both phases in full under ``phases``, with the targets and whether each was met.
Other processes on the machine change every figure: ``load_avg_start`` records the load.
The service's ``SIDESTEP_<SECTION>__<KEY>`` environment overrides apply here too, e.g.
``SIDESTEP_VISION__APPEARANCE__ENABLED=false`` for the service without the appearance cue.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import http.client
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.app import App, CameraEvents, ScriptedFlight, TelemetryView, open_default_camera
from service.camera.sources import FrameSource, Pacer
from service.camera.synthetic import SyntheticSource
from service.config import (
    CameraConfig,
    Config,
    LoggingConfig,
    config_from_mapping,
    with_env_overrides,
)
from service.health import Metrics
from service.logs import configure_logging
from service.messages import Frame

TARGETS = {"latency_p99_ms": 15.0, "cpu_percent": 30.0, "rss_mb": 250.0}
WARMUP_S = 2.0
HEALTHZ_PERIOD_S = 0.05
REPLAY_FRAMES = 32
PHASES = ("paced", "max_rate")
CAMERAS = ("prerendered", "live")
START_TIMEOUT_S = 60.0
# Pre-rendered frames beyond the warm-up and the window: the service's start-up reads a few.
PRERENDER_SLACK_S = 5.0


class SampledMetrics(Metrics):
    """Metrics that also keep every capture-to-decision and stage latency, for percentiles."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.decision_s: list[float] = []
        self.stage_s: dict[str, list[float]] = {}
        self.stage_cpu_s: dict[str, list[float]] = {}

    def observe_decision_latency(self, seconds: float) -> None:
        super().observe_decision_latency(seconds)
        self.decision_s.append(seconds)

    def observe_stage_latency(self, stage: str, seconds: float) -> None:
        super().observe_stage_latency(stage, seconds)
        self.stage_s.setdefault(stage, []).append(seconds)

    def add_stage_cpu(self, stage: str, seconds: float) -> None:
        super().add_stage_cpu(stage, seconds)
        self.stage_cpu_s.setdefault(stage, []).append(seconds)


class MeteredSource:
    """A FrameSource that meters its reads: CPU time (in the reading thread) and delay.

    The synthetic camera stamps a frame when it samples the scene, then renders it (~10 ms at
    640x480), which a real camera does in its sensor and driver before the grab. So the frame is
    stamped again here, as it is delivered, the moment a real camera's grab would stamp it:
    ``latency_ms`` is the service's own. ``delays_s`` keeps what each render took.
    """

    def __init__(self, inner: FrameSource, rss_before_open_mb: float) -> None:
        self.inner = inner
        self.cpu_s = 0.0
        self.delays_s: list[float] = []
        self.fps = getattr(inner, "fps", None)
        self._rss_before_mb = rss_before_open_mb
        self.rss_mb: float | None = None  # what opening and the first read added (textures)

    def child_cpu_s(self) -> float:
        """The CPU time of the camera's render process, if it has one (not in getrusage)."""
        renderer = getattr(self.inner, "renderer", None)
        return renderer.cpu_s() if renderer is not None else 0.0

    def camera_cpu_s(self) -> float:
        """The camera's CPU time: its reads in the reading thread and its render process."""
        return self.cpu_s + self.child_cpu_s()

    def read(self) -> Frame | None:
        t0 = time.thread_time()
        try:
            frame = self.inner.read()
        finally:
            self.cpu_s += time.thread_time() - t0
        if self.rss_mb is None:
            self.rss_mb = _rss_now_mb() - self._rss_before_mb
        if frame is None:
            return None
        delivered = time.monotonic()
        self.delays_s.append(delivered - frame.t_capture)
        return dataclasses.replace(frame, t_capture=delivered)

    def close(self) -> None:
        self.inner.close()

    def describe(self) -> str:
        return self.inner.describe()


class ReplaySource:
    """Pre-rendered frames replayed in a loop, unpaced: the fastest camera there can be."""

    def __init__(self, images: Sequence[np.ndarray[Any, np.dtype[np.uint8]]]) -> None:
        self._images = list(images)
        self._next = 0
        self._closed = False

    def read(self) -> Frame | None:
        if self._closed:
            return None
        image = self._images[self._next % len(self._images)]
        frame = Frame(self._next, time.monotonic(), True, image, "replay")
        self._next += 1
        return frame

    def close(self) -> None:
        self._closed = True

    def describe(self) -> str:
        return f"replay of {len(self._images)} synthetic frames (unpaced)"


class FileFrames:
    """Frames pre-rendered into a file (``prerender``), read at ``fps`` from the first read on
    (in a loop, should the file end): a camera whose frames cost the machine nothing but their
    delivery. Each read copies one frame from the page cache into a fresh array, as a driver
    hands over a buffer; nothing is held in memory."""

    def __init__(self, path: Path, width: int, height: int, fps: float) -> None:
        self._fd = os.open(path, os.O_RDONLY)
        self._shape = (height, width, 3)
        self._nbytes = height * width * 3
        self._count = os.fstat(self._fd).st_size // self._nbytes
        if self._count < 1:
            os.close(self._fd)
            raise ValueError(f"{path}: holds no {width}x{height} frame")
        self.fps = fps
        self._pacer = Pacer(fps)
        self._next = 0
        self._closed = False

    def read(self) -> Frame | None:
        if self._closed:
            return None
        self._pacer.wait(self._next)
        k = self._next % self._count
        data = os.pread(self._fd, self._nbytes, k * self._nbytes)
        image = np.frombuffer(bytearray(data), np.uint8).reshape(self._shape)
        frame = Frame(self._next, time.monotonic(), True, image, "prerendered")
        self._next += 1
        return frame

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            os.close(self._fd)

    def describe(self) -> str:
        h, w, _ = self._shape
        return (
            f"synthetic {w}x{h} @ {self.fps:g} fps (pre-rendered: {self._count} frames read "
            "from a file, paced)"
        )


def prerender(cfg: CameraConfig, n_frames: int, path: Path, *, progress: bool = False) -> None:
    """The first ``n_frames`` frames the paced phase's synthetic camera would render (the same
    `ScriptedFlight`, each frame at its due time ``k / fps``), written to ``path`` one after
    another as raw (H, W, 3) uint8."""
    clock = [0.0]
    source = _unpaced(cfg, ScriptedFlight(cfg, lambda: None, clock=lambda: clock[0]))
    try:
        with path.open("wb") as out:
            for k in tqdm(
                range(n_frames),
                desc="pre-rendering the camera",
                unit="frame",
                disable=not progress,
                file=sys.stderr,
            ):
                clock[0] = k / cfg.fps
                frame = source.read()
                if frame is None:
                    raise RuntimeError("the synthetic camera gave no frame")
                out.write(np.ascontiguousarray(frame.image, np.uint8).tobytes())
    finally:
        source.close()


def _unpaced(cfg: CameraConfig, flight: ScriptedFlight) -> SyntheticSource:
    """The synthetic camera on ``flight``, rendering in this process as fast as it is read."""
    return SyntheticSource(
        cfg, pose=flight.pose, intruders=flight.intruders, seed=cfg.synthetic_seed, pace=False
    )


def _replay_camera(
    cfg: CameraConfig, _on_event: CameraEvents, telemetry: TelemetryView
) -> FrameSource:
    source = _unpaced(cfg, ScriptedFlight(cfg, telemetry))
    images = []
    for _ in range(REPLAY_FRAMES):
        frame = source.read()
        assert frame is not None
        images.append(frame.image)
    return ReplaySource(images)


class HealthzClient(threading.Thread):
    """GET /healthz every HEALTHZ_PERIOD_S over one keep-alive loopback connection."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__(name="healthz-client", daemon=True)
        self._host, self._port = host, port
        self.stop = threading.Event()
        self.measuring = threading.Event()
        self.samples_s: list[float] = []
        self.failures = 0
        self.cpu_s = 0.0

    def run(self) -> None:
        conn = http.client.HTTPConnection(self._host, self._port, timeout=5.0)
        while not self.stop.is_set():
            t0 = time.perf_counter()
            cpu0 = time.thread_time()
            try:
                conn.request("GET", "/healthz")
                response = conn.getresponse()
                response.read()
                ok = response.status in (200, 503)  # an answer is what is timed here
            except (OSError, http.client.HTTPException):
                ok = False
                conn.close()
                conn = http.client.HTTPConnection(self._host, self._port, timeout=5.0)
            elapsed = time.perf_counter() - t0
            self.cpu_s += time.thread_time() - cpu0  # the client's own cost, taken out
            if self.measuring.is_set():
                if ok:
                    self.samples_s.append(elapsed)
                else:
                    self.failures += 1
            self.stop.wait(HEALTHZ_PERIOD_S)
        conn.close()


def _percentiles_ms(samples_s: Iterable[float]) -> dict[str, float | int | None]:
    values = np.asarray(list(samples_s), dtype=np.float64) * 1e3
    if values.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {
        "p50": round(float(np.percentile(values, 50)), 3),
        "p99": round(float(np.percentile(values, 99)), 3),
        "max": round(float(values.max()), 3),
        "n": int(values.size),
    }


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _peak_rss_mb() -> float:
    """This process's peak resident set since it started (VmHWM). Not getrusage's ru_maxrss:
    Linux folds into that the resident set of the process it was forked from as it was at
    the fork (the benchmark's parent, which pre-renders the camera's frames)."""
    peak = _status_mb("VmHWM")
    if math.isnan(peak):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return peak


def _rss_now_mb() -> float:
    return _status_mb("VmRSS")


def _status_mb(key: str) -> float:
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


@dataclass
class _Counters:
    wall_s: float
    cpu_s: float
    camera_cpu_s: float
    client_cpu_s: float
    captured: int
    decided: int
    dropped: dict[str, int] = field(default_factory=dict)
    n_latency: int = 0
    n_delay: int = 0
    n_stage: dict[str, int] = field(default_factory=dict)
    n_stage_cpu: dict[str, int] = field(default_factory=dict)


def _counters(
    app: App, metrics: SampledMetrics, source: MeteredSource, client: HealthzClient
) -> _Counters:
    beats = app.heartbeat.snapshot()
    return _Counters(
        wall_s=time.perf_counter(),
        cpu_s=_cpu_s() + source.child_cpu_s(),
        camera_cpu_s=source.camera_cpu_s(),
        client_cpu_s=client.cpu_s,
        captured=beats["capture"].frames,
        decided=beats["decide"].frames,
        dropped={ch.name: ch.statistics().dropped for ch in (app.frames, app.flows, app.tracks)},
        n_latency=len(metrics.decision_s),
        n_delay=len(source.delays_s),
        n_stage={stage: len(s) for stage, s in metrics.stage_s.items()},
        n_stage_cpu={stage: len(s) for stage, s in metrics.stage_cpu_s.items()},
    )


def _in_window(
    samples: Mapping[str, list[float]], start: Mapping[str, int], end: Mapping[str, int]
) -> dict[str, list[float]]:
    """Per stage, the samples taken between two ``_counters`` snapshots (their list lengths)."""
    return {stage: s[start.get(stage, 0) : end.get(stage, 0)] for stage, s in samples.items()}


async def run_phase(
    name: str, cfg: Config, seconds: float, frames_file: Path | None = None
) -> dict[str, Any]:
    """Run the service for ``seconds`` after start-up and warm-up, and measure that window.
    ``frames_file``: the paced phase's camera reads these pre-rendered frames (``prerender``)
    instead of rendering its own."""
    sources: list[MeteredSource] = []

    def camera(c: CameraConfig, on_event: CameraEvents, telemetry: TelemetryView) -> FrameSource:
        before = _rss_now_mb()
        inner: FrameSource
        if name == "max_rate":
            inner = _replay_camera(c, on_event, telemetry)
        elif frames_file is not None:
            inner = FileFrames(frames_file, c.width, c.height, c.fps)
        else:
            inner = open_default_camera(c, on_event, telemetry)
        sources.append(MeteredSource(inner, before))
        return sources[0]

    app = App(cfg, camera=camera, metrics_class=SampledMetrics, handle_signals=False)
    metrics = app.metrics
    assert isinstance(metrics, SampledMetrics)
    task = asyncio.ensure_future(app.run())
    client: HealthzClient | None = None
    try:
        async with asyncio.timeout(START_TIMEOUT_S):
            while app.heartbeat.stale(cfg.health.heartbeat_budget_s, ("capture", "decide")):
                if task.done():
                    raise RuntimeError(f"the service ended during start-up: {task.result()}")
                await asyncio.sleep(0.05)
        client = HealthzClient(cfg.health.host, app.health.port)
        client.start()
        await asyncio.sleep(WARMUP_S)
        client.measuring.set()
        start = _counters(app, metrics, sources[0], client)
        await asyncio.sleep(seconds)
        end = _counters(app, metrics, sources[0], client)
        client.measuring.clear()
        rss_mb = _peak_rss_mb()
    finally:
        if client is not None:
            client.stop.set()
            await asyncio.to_thread(client.join, 10.0)
        app.request_stop("benchmark over")
        code = await task
    wall = end.wall_s - start.wall_s
    cpu = end.cpu_s - start.cpu_s
    camera_cpu = end.camera_cpu_s - start.camera_cpu_s
    client_cpu = end.client_cpu_s - start.client_cpu_s
    dropped = {k: end.dropped[k] - start.dropped[k] for k in end.dropped}
    latency = _percentiles_ms(metrics.decision_s[start.n_latency : end.n_latency])
    camera_rss_mb = sources[0].rss_mb or 0.0
    healthz = _percentiles_ms(client.samples_s)
    result: dict[str, Any] = {
        "phase": name,
        "camera": sources[0].describe(),
        "seconds": round(wall, 2),
        "latency_ms": latency,
        "camera_delay_ms": _percentiles_ms(sources[0].delays_s[start.n_delay : end.n_delay]),
        "cpu_percent": round(100.0 * cpu / wall, 1),
        "camera_cpu_percent": round(100.0 * camera_cpu / wall, 1),
        "service_cpu_percent": round(100.0 * (cpu - camera_cpu - client_cpu) / wall, 1),
        "client_cpu_percent": round(100.0 * client_cpu / wall, 1),
        "rss_mb": round(rss_mb, 1),
        "camera_rss_mb": round(camera_rss_mb, 1),
        "service_rss_mb": round(rss_mb - camera_rss_mb, 1),
        "frames_in": end.captured - start.captured,
        "frames_processed": end.decided - start.decided,
        "fps_in": round((end.captured - start.captured) / wall, 1),
        "fps_processed": round((end.decided - start.decided) / wall, 1),
        "dropped": sum(dropped.values()),
        "dropped_by_channel": dropped,
        "healthz_ms": healthz,
        "healthz_ms_p99": healthz["p99"],
        "healthz_failures": client.failures,
        "stage_ms": {
            stage: _percentiles_ms(s)
            for stage, s in _in_window(metrics.stage_s, start.n_stage, end.n_stage).items()
        },
        "exit_code": code,
    }
    # What of the service's CPU each stage's own work is (its worker thread's CPU time); the
    # rest is the event loop's (channels, thread hops, decide, HTTP, metrics, logging).
    stage_cpu = _in_window(metrics.stage_cpu_s, start.n_stage_cpu, end.n_stage_cpu)
    result["stage_cpu_ms"] = {stage: _percentiles_ms(s) for stage, s in stage_cpu.items()}
    result["stage_cpu_percent"] = {
        stage: round(100.0 * sum(s) / wall, 1) for stage, s in stage_cpu.items()
    }
    result["rest_cpu_percent"] = round(
        result["service_cpu_percent"] - sum(result["stage_cpu_percent"].values()), 1
    )
    p99 = latency["p99"]
    result["meets"] = {
        "latency_p99_ms": p99 is not None and p99 <= TARGETS["latency_p99_ms"],
        "service_cpu_percent": result["service_cpu_percent"] <= TARGETS["cpu_percent"],
        "rss_mb": result["rss_mb"] <= TARGETS["rss_mb"],
    }
    return result


def bench_config(
    width: int,
    height: int,
    fps: float,
    threads: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> Config:
    """The benchmark's configuration: the defaults, its camera, no vehicle, and the
    ``SIDESTEP_<SECTION>__<KEY>`` overrides of ``environ`` (None: this process's) over them,
    as the service takes them (e.g. ``SIDESTEP_VISION__APPEARANCE__ENABLED=false``)."""
    base = {
        **({"vision": {"threads": threads}} if threads is not None else {}),
        "camera": {"source": "synthetic", "width": width, "height": height, "fps": fps},
        "vehicle": {"url": "none"},
        "health": {"port": 0},
        "logging": {"level": "warning"},
    }
    return config_from_mapping(with_env_overrides(base, environ), source="bench_service")


def _run_child(
    phase: str, args: argparse.Namespace, frames_file: Path | None = None
) -> dict[str, Any]:
    """One phase in a fresh interpreter: its CPU time and peak RSS are its own."""
    argv = [
        sys.executable,
        "-m",
        "tools.bench_service",
        "--phase",
        phase,
        "--seconds",
        str(args.seconds),
        "--width",
        str(args.width),
        "--height",
        str(args.height),
        "--fps",
        str(args.fps),
    ]
    if args.cv_threads is not None:
        argv += ["--cv-threads", str(args.cv_threads)]
    if frames_file is not None:
        argv += ["--frames-file", str(frames_file)]
    done = subprocess.run(argv, capture_output=True, text=True, check=False, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"bench_service phase {phase} failed:\n{done.stderr}")
    result: dict[str, Any] = json.loads(done.stdout)
    return result


def _summary(run: dict[str, Any]) -> dict[str, Any]:
    """One paced run in brief: what ``--repeats`` lists per run."""
    return {
        "service_cpu_percent": run["service_cpu_percent"],
        "stage_cpu_percent": run["stage_cpu_percent"],
        "rest_cpu_percent": run["rest_cpu_percent"],
        "latency_ms": {k: run["latency_ms"][k] for k in ("p50", "p99")},
        "rss_mb": run["rss_mb"],
        "dropped": run["dropped"],
        "meets": run["meets"],
    }


def combine_paced(runs: Sequence[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The run of median service CPU (the lower of the middle two for an even count: one whole
    run, not a mix of figures from several), and the spread over all: min, median and max of
    the CPU and of the p99 latency, and how many runs met each target."""
    if not runs:
        raise ValueError("combine_paced: no runs")
    order = sorted(range(len(runs)), key=lambda i: runs[i]["service_cpu_percent"])
    median_run = runs[order[(len(runs) - 1) // 2]]

    def spread(values: list[float]) -> list[float]:
        return [min(values), float(np.median(values)), max(values)]

    p99 = [r["latency_ms"]["p99"] for r in runs if r["latency_ms"]["p99"] is not None]
    return median_run, {
        "runs": len(runs),
        "service_cpu_percent": spread([r["service_cpu_percent"] for r in runs]),
        "latency_p99_ms": spread(p99) if p99 else None,
        "runs_meeting": {k: sum(bool(r["meets"][k]) for r in runs) for k in runs[0]["meets"]},
        "per_run": [_summary(r) for r in runs],
    }


def bench(args: argparse.Namespace) -> dict[str, Any]:
    load = [round(x, 2) for x in os.getloadavg()]
    n = math.ceil((WARMUP_S + args.seconds + PRERENDER_SLACK_S) * args.fps)
    where = _frames_dir(n * args.width * args.height * 3)
    with tempfile.TemporaryDirectory(prefix="sidestep-bench-", dir=where) as tmp:
        frames_file: Path | None = None
        if args.camera == "prerendered":
            frames_file = Path(tmp) / "frames.raw"
            cfg = bench_config(args.width, args.height, args.fps, args.cv_threads)
            prerender(cfg.camera, n, frames_file, progress=sys.stderr.isatty())
        runs = [_run_child("paced", args, frames_file) for _ in range(args.repeats)]
    paced, spread = combine_paced(runs)
    phases = {"paced": paced, "max_rate": _run_child("max_rate", args)}
    max_rate = phases["max_rate"]
    top = {k: v for k, v in paced.items() if k not in ("phase", "healthz_ms", "healthz_ms_p99")}
    return {
        **top,
        "healthz_ms_p99": max_rate["healthz_ms_p99"],
        "paced_runs": spread,
        "config": {
            "width": args.width,
            "height": args.height,
            "fps": args.fps,
            "seconds_per_phase": args.seconds,
            "repeats": args.repeats,
            "cv_threads": args.cv_threads,
            "camera": args.camera,
            "cpu_count": os.cpu_count(),
            "load_avg_start": load,
        },
        "targets": TARGETS,
        "phases": phases,
    }


def _frames_dir(nbytes: int) -> str | None:
    """Where ``nbytes`` of pre-rendered frames go: memory (/dev/shm) where there is and they take
    at most a quarter of the memory available, else the temp directory (None: its default)."""
    shm = "/dev/shm"
    if not (os.path.isdir(shm) and os.access(shm, os.W_OK)):
        return None
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None
    return shm if nbytes <= available // 4 else None


def _report(result: dict[str, Any]) -> str:
    c = result["config"]
    lines = [
        f"sidestep service benchmark: {c['width']}x{c['height']} @ {c['fps']:g} fps, vehicle "
        f"none, {c['seconds_per_phase']:g} s per phase, OpenCV threads "
        f"{c['cv_threads'] if c['cv_threads'] is not None else 'as configured'}, camera "
        f"{c['camera']}, {c['cpu_count']} cores, load average at start {c['load_avg_start']}",
    ]
    for phase in result["phases"].values():
        lat, hz, delay = phase["latency_ms"], phase["healthz_ms"], phase["camera_delay_ms"]
        lines += [
            f"[{phase['phase']}] camera: {phase['camera']}",
            f"  capture-to-decision ms: p50 {lat['p50']}  p99 {lat['p99']}  max {lat['max']}"
            f"  (n={lat['n']}; target p99 <= {TARGETS['latency_p99_ms']:g}); the camera's own "
            f"delay before that (render): p50 {delay['p50']}",
            f"  CPU % of one core: {phase['cpu_percent']} = camera {phase['camera_cpu_percent']}"
            f" + service {phase['service_cpu_percent']} + http client "
            f"{phase['client_cpu_percent']}  (target <= {TARGETS['cpu_percent']:g})",
            "  service CPU % by its stages' own work: "
            + " + ".join(f"{st} {v}" for st, v in phase["stage_cpu_percent"].items())
            + f" + the rest (event loop, decide, HTTP) {phase['rest_cpu_percent']}",
            f"  peak RSS MB: {phase['rss_mb']} = camera {phase['camera_rss_mb']} + the rest "
            f"{phase['service_rss_mb']}  (target <= {TARGETS['rss_mb']:g})",
            f"  frames: in {phase['frames_in']} ({phase['fps_in']} fps), processed "
            f"{phase['frames_processed']} ({phase['fps_processed']} fps), dropped "
            f"{phase['dropped']} {phase['dropped_by_channel']}",
            "  stage ms: "
            + ", ".join(f"{s} p50 {v['p50']} p99 {v['p99']}" for s, v in phase["stage_ms"].items()),
            f"  /healthz ms: p50 {hz['p50']}  p99 {hz['p99']}  max {hz['max']}  (n={hz['n']}, "
            f"failures {phase['healthz_failures']})",
        ]
    runs = result["paced_runs"]
    if runs["runs"] > 1:
        lines.append(f"[paced] {runs['runs']} runs (the one above: median service CPU):")
        for i, r in enumerate(runs["per_run"], 1):
            lines.append(
                f"  run {i}: service CPU {r['service_cpu_percent']}%, capture-to-decision p50 "
                f"{r['latency_ms']['p50']} p99 {r['latency_ms']['p99']} ms, RSS {r['rss_mb']} MB"
            )
        cpu, p99 = runs["service_cpu_percent"], runs["latency_p99_ms"]
        lines.append(
            f"  service CPU min/median/max {cpu[0]}/{cpu[1]}/{cpu[2]}%, p99 "
            + (f"{p99[0]}/{p99[1]}/{p99[2]} ms" if p99 else "none")
            + "; runs meeting each target: "
            + ", ".join(f"{k} {n}" for k, n in runs["runs_meeting"].items())
        )
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.bench_service", description=__doc__.split("\n")[0]
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seconds", type=float, default=10.0, help="measured seconds per phase")
    p.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="paced runs, each in a fresh interpreter (default 1): the figures are the run of "
        "median service CPU, with the spread over all (the machine's speed drifts from run to "
        "run by more than the targets' margins)",
    )
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument(
        "--cv-threads",
        type=int,
        default=None,
        help="the service's vision.threads (OpenCV threads; 0: OpenCV's default) for the run "
        "(default: the configuration's, as the service runs)",
    )
    p.add_argument(
        "--camera",
        choices=CAMERAS,
        default="prerendered",
        help="the paced phase's synthetic camera: rendered before the phase and read from a file "
        "(default: no renderer busy beside the service, as a real camera's work is not), or "
        "rendered live in a child process",
    )
    p.add_argument("--phase", choices=PHASES, help=argparse.SUPPRESS)  # internal: one child
    p.add_argument("--frames-file", type=Path, help=argparse.SUPPRESS)  # internal: its camera
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.seconds <= 0:
        print("bench_service: --seconds must be > 0", file=sys.stderr)
        return 2
    if args.repeats < 1:
        print(f"bench_service: --repeats must be >= 1, got {args.repeats}", file=sys.stderr)
        return 2
    if args.phase is not None:
        configure_logging(LoggingConfig(level="warning"), stream=sys.stderr)
        cfg = bench_config(args.width, args.height, args.fps, args.cv_threads)
        result = asyncio.run(run_phase(args.phase, cfg, args.seconds, args.frames_file))
        print(json.dumps(result))
        return 0
    result = bench(args)
    print(json.dumps(result, indent=1) if args.json else _report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
