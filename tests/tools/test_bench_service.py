"""tools.bench_service: its configuration takes the service's environment overrides; repeated
paced runs are summed up by their median run and their spread; the pre-rendered camera reads
back exactly what the synthetic camera renders."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.app import ScriptedFlight
from service.camera.synthetic import SyntheticSource
from tools.bench_service import (
    FileFrames,
    _frames_dir,
    bench_config,
    combine_paced,
    main,
    prerender,
)


def test_the_bench_configuration_takes_the_environment_overrides() -> None:
    plain = bench_config(640, 480, 30.0, environ={})
    assert plain.vision.appearance.enabled
    assert (plain.camera.width, plain.vehicle.url) == (640, "none")
    off = bench_config(640, 480, 30.0, environ={"SIDESTEP_VISION__APPEARANCE__ENABLED": "false"})
    assert not off.vision.appearance.enabled
    assert off.camera.width == 640  # the rest as before


def _run(cpu: float, p99: float | None, meets_cpu: bool) -> dict[str, Any]:
    return {
        "service_cpu_percent": cpu,
        "stage_cpu_percent": {"flow": 0.5 * cpu, "perceive": 0.3 * cpu},
        "rest_cpu_percent": 0.2 * cpu,
        "latency_ms": {"p50": 9.0, "p99": p99},
        "rss_mb": 120.0,
        "dropped": 0,
        "meets": {
            "latency_p99_ms": p99 is not None and p99 <= 15.0,
            "service_cpu_percent": meets_cpu,
        },
    }


def test_repeated_runs_give_the_median_run_and_the_spread() -> None:
    runs = [_run(36.0, 17.0, False), _run(30.0, 14.0, True), _run(44.0, 22.0, False)]
    median_run, spread = combine_paced(runs)
    assert median_run is runs[0]  # one whole run: the one of median CPU
    assert spread["runs"] == 3
    assert spread["service_cpu_percent"] == [30.0, 36.0, 44.0]
    assert spread["latency_p99_ms"] == [14.0, 17.0, 22.0]
    assert spread["runs_meeting"] == {"latency_p99_ms": 1, "service_cpu_percent": 1}
    assert [r["service_cpu_percent"] for r in spread["per_run"]] == [36.0, 30.0, 44.0]


def test_an_even_number_of_runs_gives_the_lower_middle_run() -> None:
    runs = [_run(40.0, None, False), _run(32.0, 16.0, False)]
    median_run, spread = combine_paced(runs)
    assert median_run is runs[1]
    assert spread["latency_p99_ms"] == [16.0, 16.0, 16.0]  # a run without latencies is left out
    with pytest.raises(ValueError, match="no runs"):
        combine_paced([])


def test_repeats_below_one_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--repeats", "0"]) == 2
    assert "--repeats must be >= 1, got 0" in capsys.readouterr().err


def test_the_prerendered_camera_reads_back_the_synthetic_cameras_frames(tmp_path: Path) -> None:
    """The frames the paced phase's camera would render at their due times (k / fps), written
    and read back in order, the same images; after the last, the first again; closed, none."""
    cfg = bench_config(64, 48, 30.0, environ={}).camera
    path = tmp_path / "frames.raw"
    prerender(cfg, 3, path)
    assert path.stat().st_size == 3 * 64 * 48 * 3
    clock = [0.0]
    flight = ScriptedFlight(cfg, lambda: None, clock=lambda: clock[0])
    direct = SyntheticSource(
        cfg, pose=flight.pose, intruders=flight.intruders, seed=cfg.synthetic_seed, pace=False
    )
    expected = []
    for k in range(3):
        clock[0] = k / cfg.fps
        frame = direct.read()
        assert frame is not None
        expected.append(frame.image)
    direct.close()
    assert not np.array_equal(expected[0], expected[2])  # the camera moved: a real check
    camera = FileFrames(path, 64, 48, fps=1000.0)  # fast pacing: the test does not wait
    try:
        frames = [camera.read() for _ in range(4)]
        assert all(f is not None for f in frames)
        assert [f.frame_id for f in frames if f is not None] == [0, 1, 2, 3]
        for f, image in zip(frames, [*expected, expected[0]], strict=True):
            assert f is not None
            np.testing.assert_array_equal(f.image, image)
        assert "pre-rendered: 3 frames" in camera.describe()
    finally:
        camera.close()
    assert camera.read() is None


def test_a_file_without_a_whole_frame_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "short.raw"
    path.write_bytes(b"\0" * 100)
    with pytest.raises(ValueError, match="holds no 64x48 frame"):
        FileFrames(path, 64, 48, fps=30.0)


@pytest.mark.skipif(not os.access("/dev/shm", os.W_OK), reason="no writable /dev/shm here")
def test_prerendered_frames_go_to_memory_only_where_they_fit() -> None:
    assert _frames_dir(1 << 20) == "/dev/shm"
    assert _frames_dir(1 << 50) is None  # a petabyte: the temp directory's default instead
