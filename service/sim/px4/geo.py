"""Flat-earth conversion between the local NED frame at home and WGS84 latitude/longitude.

Flights here span a few hundred metres, where an equirectangular projection about home is
off by millimetres; PX4's own map projection agrees with it to that order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

#: The sphere PX4 uses (CONSTANTS_RADIUS_OF_EARTH).
EARTH_RADIUS_M: Final = 6_371_000.0


@dataclass(frozen=True)
class GeoPoint:
    """A WGS84 position; altitude above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def ned_to_geo(origin: GeoPoint, north_m: float, east_m: float, down_m: float) -> GeoPoint:
    """The global position of a local NED point relative to `origin`."""
    lat_deg = origin.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    cos_lat = math.cos(math.radians(origin.lat_deg))
    lon_deg = origin.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * cos_lat))
    return GeoPoint(lat_deg, lon_deg, origin.alt_amsl_m - down_m)


def geo_to_ne(origin: GeoPoint, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """North and east metres of a latitude/longitude from `origin`."""
    north_m = math.radians(lat_deg - origin.lat_deg) * EARTH_RADIUS_M
    cos_lat = math.cos(math.radians(origin.lat_deg))
    east_m = math.radians(lon_deg - origin.lon_deg) * EARTH_RADIUS_M * cos_lat
    return north_m, east_m
