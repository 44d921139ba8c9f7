"""systemd/sidestep.service: systemd-analyze verify accepts it, and the hardening is there."""

from __future__ import annotations

import shutil
import subprocess
from collections import defaultdict
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "sidestep.service"


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Section -> key -> every value (DeviceAllow= and friends repeat)."""
    sections: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, _, value = line.partition("=")
        sections[section][key.strip()].append(value.strip())
    return sections


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT.read_text(encoding="utf-8"))


def test_systemd_analyze_verify(tmp_path: Path) -> None:
    """systemd-analyze verify reports nothing about the unit (ExecStart made to exist)."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed (apt-get install -y systemd)")
    # verify insists that ExecStart= exists; /opt/sidestep is only there on a vehicle.
    text = UNIT.read_text(encoding="utf-8")
    lines = [
        "ExecStart=/bin/true" if line.startswith("ExecStart=") else line
        for line in text.splitlines()
    ]
    copy = tmp_path / "sidestep.service"
    copy.write_text("\n".join(lines) + "\n", encoding="utf-8")
    result = subprocess.run(
        [analyze, "verify", str(copy)], capture_output=True, text=True, timeout=60, check=False
    )
    output = result.stdout + result.stderr
    # verify exits 0 even for unknown keys (it only warns), so any line about our unit fails.
    about_unit = [ln for ln in output.splitlines() if "sidestep.service" in ln]
    assert result.returncode == 0, output
    assert about_unit == [], output


def test_notify_and_watchdog(unit: dict[str, dict[str, list[str]]]) -> None:
    """Type=notify with a watchdog, the ExecStart the install layout expects, restarts."""
    service = unit["Service"]
    expected = {
        "Type": "notify",
        "NotifyAccess": "main",
        "ExecStart": "/opt/sidestep/venv/bin/sidestep run --config /etc/sidestep/config.toml",
        "WatchdogSec": "5",
        "Restart": "on-failure",
        "RestartSec": "2",
        "TimeoutStopSec": "10",
        "KillSignal": "SIGTERM",
        "User": "sidestep",
        "Group": "sidestep",
        "StandardOutput": "journal",
        "StandardError": "journal",
        "StateDirectory": "sidestep",
    }
    assert {key: service[key][-1] for key in expected} == expected
    assert service["SupplementaryGroups"] == ["video dialout"]
    assert {"StartLimitIntervalSec", "StartLimitBurst"} <= set(unit["Unit"])


def test_hardening_keys(unit: dict[str, dict[str, list[str]]]) -> None:
    """The sandboxing the design asks for is present with the right values."""
    service = unit["Service"]
    expected = {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "ProtectKernelTunables": "yes",
        "ProtectKernelModules": "yes",
        "ProtectControlGroups": "yes",
        "LockPersonality": "yes",
        "RestrictRealtime": "yes",
        "SystemCallArchitectures": "native",
        "DevicePolicy": "closed",
        "MemoryMax": "512M",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6 AF_NETLINK",
    }
    assert {key: service[key][-1] for key in expected} == expected
    assert service["DeviceAllow"] == [
        "char-video4linux rw",
        "char-ttyACM rw",
        "char-ttyUSB rw",
    ]
    assert "PrivateDevices" not in service  # it would hide the camera


def test_compiled_kernels_cache_in_the_cache_directory(
    unit: dict[str, dict[str, list[str]]],
) -> None:
    """numba's cache is the unit's own CacheDirectory: writable under ProtectSystem=strict."""
    service = unit["Service"]
    assert service["CacheDirectory"] == ["sidestep"]
    assert "NUMBA_CACHE_DIR=/var/cache/sidestep" in service["Environment"]
    assert service["ProtectSystem"] == ["strict"]
