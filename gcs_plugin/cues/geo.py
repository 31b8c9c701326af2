"""Array frame <-> WGS84, with the site's yaw.

The array frame is a local tangent frame at the array origin, z up. The site's
`yaw_deg` is the compass bearing (deg clockwise from true north) of the array
frame's +y axis; with yaw 0 the array frame is ENU. The array +x axis then
points at bearing yaw + 90 deg (right-handed, z up), so

    e = x cos(yaw) + y sin(yaw)
    n = -x sin(yaw) + y cos(yaw)
    u = z

Geodetic conversion is pymap3d's ENU <-> geodetic on the WGS84 ellipsoid;
altitudes are heights above the ellipsoid as pymap3d uses them, taken here as
the site's AMSL datum (the geoid offset is constant over a site, so positions
relative to the array are unchanged).

Glossary: K points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

from adapters.clock import Utc
from adapters.session import Site
from gcs_plugin.types import Track

__all__ = ["GeoFix", "array_to_enu", "enu_to_array", "enu_to_geodetic", "geodetic_to_enu",
           "track_to_fix"]


def _rotation(site: Site) -> np.ndarray:
    """(3, 3) rotation taking array-frame vectors to ENU vectors."""
    yaw = math.radians(site.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _as_points(p: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.shape[-1:] != (3,) or arr.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape (3,) or (K, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite values: {arr.tolist()}")
    return arr


def array_to_enu(v: np.ndarray, site: Site) -> np.ndarray:
    """Rotate array-frame vectors (positions or velocities) into ENU.

    Args:
        v: (3,) or (K, 3) array-frame metres (or m/s).
        site: gives yaw_deg.
    Returns:
        Same shape, ENU.
    """
    return _as_points(v, "v") @ _rotation(site).T


def enu_to_array(v: np.ndarray, site: Site) -> np.ndarray:
    """Inverse of `array_to_enu`: (3,) or (K, 3) ENU -> array frame."""
    return _as_points(v, "v") @ _rotation(site)


def enu_to_geodetic(p_enu: np.ndarray, site: Site) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Array-frame position(s) -> WGS84.

    Args:
        p_enu: (3,) or (K, 3) metres in the array frame (ENU when site.yaw_deg == 0).
        site: array origin lat/lon (deg), alt_amsl (m) and yaw_deg.
    Returns:
        (lat_deg, lon_deg, alt_amsl_m), each a 0-d array for a (3,) input or (K,) for (K, 3).
    """
    enu = array_to_enu(p_enu, site)
    lat, lon, alt = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2],
                                         site.lat, site.lon, site.alt_amsl, deg=True)
    return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64), \
        np.asarray(alt, dtype=np.float64)


def geodetic_to_enu(lat_deg: np.ndarray | float, lon_deg: np.ndarray | float,
                    alt_amsl_m: np.ndarray | float, site: Site) -> np.ndarray:
    """WGS84 -> array-frame position(s), the inverse of `enu_to_geodetic`.

    Args:
        lat_deg, lon_deg: scalars or (K,) degrees; alt_amsl_m: scalar or (K,) metres.
        site: the array's site.
    Returns:
        (3,) for scalar input or (K, 3), metres in the array frame.
    """
    e, n, u = pymap3d.geodetic2enu(np.asarray(lat_deg, dtype=np.float64),
                                   np.asarray(lon_deg, dtype=np.float64),
                                   np.asarray(alt_amsl_m, dtype=np.float64),
                                   site.lat, site.lon, site.alt_amsl, deg=True)
    enu = np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)
    return enu_to_array(enu, site)


@dataclass(frozen=True)
class GeoFix:
    """A track's state in WGS84, predicted to one time.

    Attributes:
        t_s: time of the fix, s on the array clock.
        utc: the same instant in UTC.
        lat_deg, lon_deg: WGS84 degrees.
        alt_amsl_m: metres above mean sea level (site datum).
        vel_enu_m_s: (3,) velocity [ve, vn, vu], m/s in ENU (true north).
        pos_cov_enu_m2: (3, 3) position covariance in ENU, m^2.
        age_s: t_s minus the time of the last state estimate, s (>= 0 when predicted ahead).
    """

    t_s: float
    utc: Utc
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    vel_enu_m_s: np.ndarray
    pos_cov_enu_m2: np.ndarray
    age_s: float


def track_to_fix(track: Track, site: Site, at: Utc | None = None) -> GeoFix:
    """Constant-velocity prediction of `track` to the UTC instant `at` (default: the
    track's own time), in WGS84.

    Args:
        track: state x (6,) [x, y, z, vx, vy, vz] array frame m, m/s; P (6, 6); its `utc`.
        site: the array's site (origin, yaw).
        at: prediction instant (UTC); the lead is at - track.utc seconds.
    Raises:
        ValueError: the track has no UTC, or x is not (6,).
    """
    utc = track.require_utc()
    dt = 0.0 if at is None else at.seconds_since(utc)
    t = float(track.t) + dt
    x = np.asarray(track.x, dtype=np.float64)
    if x.shape != (6,):
        raise ValueError(f"track.x must have shape (6,), got {x.shape}")
    p = x[:3] + x[3:6] * dt
    lat, lon, alt = enu_to_geodetic(p, site)
    R = _rotation(site)
    P = np.asarray(track.P, dtype=np.float64)
    # position covariance after a constant-velocity prediction over dt
    F = np.hstack([np.eye(3), dt * np.eye(3)])
    cov = R @ (F @ P @ F.T) @ R.T
    return GeoFix(t_s=t, utc=utc if at is None else at, lat_deg=float(lat),
                  lon_deg=float(lon), alt_amsl_m=float(alt),
                  vel_enu_m_s=R @ x[3:6], pos_cov_enu_m2=cov, age_s=dt)
