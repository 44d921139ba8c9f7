"""Test-harness flights for closed-loop runs: arm, take off, load and start a mission.

The service never arms, takes off or lands; the encounter runner (tools/encounter) and the
integration tests do, through these helpers. MAVSDK calls go through
`service.vehicle.mavsdk_adapter.HarnessOps`, so mavsdk stays imported in one module only.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import structlog

from service.config import VehicleConfig
from service.errors import CommandRejected, VehicleTimeout
from service.vehicle.mavsdk_adapter import HarnessOps, MavsdkVehicle

log = structlog.get_logger()

EARTH_RADIUS_M = 6_378_137.0


@dataclass(frozen=True, slots=True)
class NE:
    """A waypoint as metres north and east of home."""

    north_m: float
    east_m: float


@dataclass(frozen=True, slots=True)
class LatLon:
    """A waypoint as WGS84 degrees."""

    lat_deg: float
    lon_deg: float


def ne_to_lat_lon(
    home_lat_deg: float, home_lon_deg: float, north_m: float, east_m: float
) -> LatLon:
    """Flat-earth offset from home; good to centimetres over a few hundred metres."""
    lat = home_lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = home_lon_deg + math.degrees(
        east_m / (EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg)))
    )
    return LatLon(lat, lon)


@dataclass
class MissionFlight:
    """A vehicle flying a mission the harness started; ``close()`` drops a link it opened."""

    vehicle: MavsdkVehicle
    ops: HarnessOps
    waypoints: tuple[LatLon, ...]
    owns_vehicle: bool

    async def close(self) -> None:
        if self.owns_vehicle:
            await self.vehicle.close()


async def wait_until(what: str, check: Callable[[], bool], timeout_s: float) -> None:
    """Poll ``check()`` every 50 ms until true; VehicleTimeout naming ``what`` otherwise."""
    deadline = time.monotonic() + timeout_s
    while not check():
        if time.monotonic() >= deadline:
            raise VehicleTimeout(f"harness: {what} not within {timeout_s:.0f} s")
        await asyncio.sleep(0.05)


async def upload_and_fly_mission(
    url_or_vehicle: str | MavsdkVehicle,
    waypoints: Sequence[NE | LatLon],
    alt_m: float,
    speed_m_s: float,
    *,
    timeout_s: float = 60.0,
) -> MissionFlight:
    """Arm, take off to ``alt_m``, upload ``waypoints`` at ``alt_m`` and start the mission.

    Returns once telemetry shows MISSION. Mission item k is MAVLink sequence number k (plain
    NAV_WAYPOINTs; the cruise speed goes to MPC_XY_CRUISE rather than a DO_CHANGE_SPEED item,
    which would shift the numbering). A URL opens a link of the harness's own (read-only for
    commands; the harness flies through `HarnessOps`).
    """
    if not isinstance(url_or_vehicle, str):
        points = await _fly(url_or_vehicle, waypoints, alt_m, speed_m_s, timeout_s)
        return MissionFlight(url_or_vehicle, HarnessOps(url_or_vehicle), points, False)
    vehicle = MavsdkVehicle(VehicleConfig(url=url_or_vehicle), read_only=True)
    await vehicle.connect()
    try:
        points = await _fly(vehicle, waypoints, alt_m, speed_m_s, timeout_s)
    except BaseException:
        await vehicle.close()
        raise
    return MissionFlight(vehicle, HarnessOps(vehicle), points, True)


async def _fly(
    vehicle: MavsdkVehicle,
    waypoints: Sequence[NE | LatLon],
    alt_m: float,
    speed_m_s: float,
    timeout_s: float,
) -> tuple[LatLon, ...]:
    ops = HarnessOps(vehicle)
    await wait_until(
        "home position", lambda: vehicle.telemetry().home_lat_lon_alt is not None, timeout_s
    )
    home = vehicle.telemetry().home_lat_lon_alt or (0.0, 0.0, 0.0)
    points = tuple(
        ne_to_lat_lon(home[0], home[1], w.north_m, w.east_m) if isinstance(w, NE) else w
        for w in waypoints
    )
    await ops.set_param_float("MPC_XY_CRUISE", speed_m_s)
    await ops.upload_mission([(p.lat_deg, p.lon_deg, alt_m) for p in points])
    log.info("harness_mission_uploaded", items=len(points), alt_m=alt_m, speed_m_s=speed_m_s)
    await ops.arm()
    took_off = await ops.takeoff(alt_m)
    if not took_off.ok and vehicle.telemetry().altitude_rel_m < 1.0:
        raise CommandRejected(f"harness: take-off did not start: {took_off.detail}")
    await wait_until(
        f"altitude {alt_m:.0f} m",
        lambda: vehicle.telemetry().altitude_rel_m >= alt_m - 1.0,
        timeout_s,
    )
    result = await ops.start_mission()
    if not result.ok:
        raise CommandRejected(f"harness: mission did not start: {result.detail}")
    log.info("harness_mission_started", items=len(points))
    return points
