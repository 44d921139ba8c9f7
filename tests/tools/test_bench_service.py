"""tools.bench_service: its configuration takes the service's environment overrides; repeated
paced runs are summed up by their median run and their spread."""

from __future__ import annotations

from typing import Any

import pytest

from tools.bench_service import bench_config, combine_paced, main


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
