"""The one edge module where SI values become wire units (MAVLink, SBS-1).

Everything upstream is SI: degrees for lat/lon, metres, m/s, ENU. Everything
here returns the integer or float that a field of a message carries, and the
unit is in the name. No other module multiplies by 1e7, 100 or 0.3048.

ENU velocity convention in: ve (east), vn (north), vu (up), m/s.
"""

from __future__ import annotations

import math

from adapters.clock import Utc

__all__ = [
    "FT_PER_M",
    "KNOT_PER_M_S",
    "UINT16_MAX",
    "cm_s",
    "deg_e7",
    "fpm_from_m_s",
    "ft_from_m",
    "ground_course_deg",
    "heading_cdeg",
    "knots_from_m_s",
    "mm",
    "ms_since",
    "tslc_s",
]

FT_PER_M = 1.0 / 0.3048
KNOT_PER_M_S = 3600.0 / 1852.0
UINT16_MAX = 65535
INT32_MAX = 2**31 - 1


def _finite(value: float, name: str) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def deg_e7(angle_deg: float) -> int:
    """Degrees -> int32 degE7 (ADSB_VEHICLE.lat/lon, FOLLOW_TARGET, GLOBAL_POSITION_INT)."""
    return int(round(_finite(angle_deg, "angle_deg") * 1e7))


def mm(length_m: float) -> int:
    """Metres -> int32 millimetres (ADSB_VEHICLE.altitude, GLOBAL_POSITION_INT.alt)."""
    v = int(round(_finite(length_m, "length_m") * 1000.0))
    return max(-INT32_MAX - 1, min(INT32_MAX, v))


def cm_s(speed_m_s: float, *, unsigned: bool = False) -> int:
    """m/s -> cm/s; int16 (signed, clipped) or uint16 with `unsigned`."""
    v = int(round(_finite(speed_m_s, "speed_m_s") * 100.0))
    if unsigned:
        return max(0, min(UINT16_MAX, v))
    return max(-32768, min(32767, v))


def ground_course_deg(ve_m_s: float, vn_m_s: float) -> float:
    """Course over ground, deg clockwise from true north in [0, 360)."""
    return math.degrees(math.atan2(_finite(ve_m_s, "ve_m_s"), _finite(vn_m_s, "vn_m_s"))) % 360.0


def heading_cdeg(ve_m_s: float, vn_m_s: float) -> int:
    """Course over ground -> uint16 centidegrees in [0, 35999]."""
    return int(round(ground_course_deg(ve_m_s, vn_m_s) * 100.0)) % 36000


def tslc_s(age_s: float) -> int:
    """Age of the estimate (s) -> uint8 whole seconds (ADSB_VEHICLE.tslc), clipped to 255."""
    return max(0, min(255, int(math.floor(_finite(age_s, "age_s")))))


def ms_since(t: Utc, t0: Utc) -> int:
    """uint32 milliseconds from the UTC instant t0 to t (time_boot_ms style), wraps at 2**32."""
    return ((t.ns - t0.ns) // 1_000_000) % (2**32)


def ft_from_m(length_m: float) -> float:
    """Metres -> feet (SBS-1 altitude)."""
    return _finite(length_m, "length_m") * FT_PER_M


def knots_from_m_s(speed_m_s: float) -> float:
    """m/s -> knots (SBS-1 ground speed)."""
    return _finite(speed_m_s, "speed_m_s") * KNOT_PER_M_S


def fpm_from_m_s(speed_m_s: float) -> float:
    """m/s -> feet per minute (SBS-1 vertical rate, positive up)."""
    return _finite(speed_m_s, "speed_m_s") * FT_PER_M * 60.0
