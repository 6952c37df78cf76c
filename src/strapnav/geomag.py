"""Magnetic declination, inclination and intensity from the World Magnetic Model (via
``pygeomag``).

The magnetometer gives magnetic heading; yaw is relative to geodetic north, so the
declination at the flight's place and date is added (SPEC §6: heading errors of
several degrees otherwise). The WMM coefficient set is chosen by the log's year
(WMM2010/2015/2020/2025, clamped to their validity span); when the log carries no
date the current WMM epoch is used, which costs a fraction of a degree per year of
error in typical places.
"""

from __future__ import annotations

import math
from functools import lru_cache

from .sensors import SensorLog

_MODELS = ((2010.0, "wmm/WMM_2010.COF"), (2015.0, "wmm/WMM_2015.COF"),
           (2020.0, "wmm/WMM_2020.COF"), (2025.0, "wmm/WMM_2025.COF"))
DEFAULT_YEAR = 2025.0


@lru_cache(maxsize=8)
def _model(cof: str):  # noqa: ANN202
    from pygeomag import GeoMag

    return GeoMag(coefficients_file=cof)


@lru_cache(maxsize=64)  # a tuning run asks for the same place and year hundreds of times
def _calculate(lat_rad: float, lon_rad: float, alt_m: float, year: float | None):  # noqa: ANN202
    y = DEFAULT_YEAR if year is None or not math.isfinite(year) else float(year)
    y = min(max(y, _MODELS[0][0]), _MODELS[-1][0] + 4.99)
    cof = [c for start, c in _MODELS if start <= y][-1]
    return _model(cof).calculate(glat=math.degrees(lat_rad), glon=math.degrees(lon_rad),
                                 alt=alt_m / 1000.0, time=y, allow_date_outside_lifespan=True)


def declination(lat_rad: float, lon_rad: float, alt_m: float = 0.0, year: float | None = None) -> float:
    """Declination [rad], east positive, from the WMM for the given year."""
    return math.radians(_calculate(lat_rad, lon_rad, alt_m, year).d)


def field(lat_rad: float, lon_rad: float, alt_m: float = 0.0,
          year: float | None = None) -> tuple[float, float, float]:
    """(total intensity [gauss], inclination [rad, down positive], declination [rad, east
    positive]) from the WMM for the given year (1 gauss = 1e5 nT)."""
    res = _calculate(lat_rad, lon_rad, alt_m, year)
    return res.f * 1e-5, math.radians(res.i), math.radians(res.d)


def field_ned(intensity: float, inclination: float, declination: float) -> tuple[float, float, float]:
    """The NED earth-field vector [gauss] of an intensity, inclination and declination."""
    h = intensity * math.cos(inclination)
    return h * math.cos(declination), h * math.sin(declination), intensity * math.sin(inclination)


def log_year(log: SensorLog) -> float | None:
    """The decimal year a log was recorded, from what its reader found (GPS time or
    wall-clock stamps); None if unknown."""
    meta = log.meta
    if isinstance(meta.get("utc_year"), (int, float)):
        return float(meta["utc_year"])
    for key in ("unix_minus_boot_first_us", "unix_minus_boot_us", "arrival_minus_boot_us"):
        year = year_from_unix_offset(meta.get(key))
        if year is not None:
            return year
    return None


def year_from_unix_offset(unix_minus_boot_us: float | None) -> float | None:
    """Decimal year from a UNIX-minus-boot clock offset (boot time itself, minutes at
    most, is below what the declination can resolve)."""
    if isinstance(unix_minus_boot_us, (int, float)) and unix_minus_boot_us > 1e15:
        return 1970.0 + unix_minus_boot_us * 1e-6 / (365.2425 * 86400.0)
    return None
