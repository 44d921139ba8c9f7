"""tools.bench_service: its configuration takes the service's environment overrides."""

from __future__ import annotations

from tools.bench_service import bench_config


def test_the_bench_configuration_takes_the_environment_overrides() -> None:
    plain = bench_config(640, 480, 30.0, environ={})
    assert plain.vision.appearance.enabled
    assert (plain.camera.width, plain.vehicle.url) == (640, "none")
    off = bench_config(640, 480, 30.0, environ={"SIDESTEP_VISION__APPEARANCE__ENABLED": "false"})
    assert not off.vision.appearance.enabled
    assert off.camera.width == 640  # the rest as before
