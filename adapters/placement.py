"""Where an array stands in a site: the site frame, array placements and the conversions.

A site of several arrays has one frame, the **site frame**: ENU metres (x east, y north,
z up) at the site's origin (`Site` lat/lon/alt_amsl of site.toml's [site], or of a site
session's meta.toml). Each array has its own **array frame** (the frame its mic positions,
its localizer's output and its single-array truth.csv are in): origin at the array's
reference point, z up, +y at compass bearing `yaw_deg` (deg clockwise from true north),
the same convention as `adapters.session.Site` and gcs_plugin.cues.geo:

    e = x cos(yaw) + y sin(yaw)
    n = -x sin(yaw) + y cos(yaw)
    u = z

An `ArrayPlacement` is that array frame's origin in the site frame (east_m, north_m,
up_m) and its yaw. Positions convert with `to_site`/`to_array`, directions (unit vectors)
with `dir_to_site`/`dir_to_array` (rotation only).

The site frame is a local tangent plane: for a site a few hundred metres across the
flat-earth error of treating offsets from lat/lon as ENU is below a millimetre
(`placement_from_geodetic` uses pymap3d.geodetic2enu, exact on the ellipsoid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ArrayPlacement", "placement_from_geodetic"]


@dataclass(frozen=True)
class ArrayPlacement:
    """One array's placement in the site frame.

    Attributes:
        array_id: the array's name.
        east_m, north_m, up_m: the array frame's origin in the site frame, metres.
        yaw_deg: compass bearing (deg clockwise from true north) of the array's +y axis.
    """

    array_id: str
    east_m: float = 0.0
    north_m: float = 0.0
    up_m: float = 0.0
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if not self.array_id:
            raise ValueError("ArrayPlacement.array_id must be a non-empty string")
        for name in ("east_m", "north_m", "up_m", "yaw_deg"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"placement of {self.array_id!r}: {name} = {v} is not finite")
            object.__setattr__(self, name, v)
        if not -360.0 <= self.yaw_deg <= 360.0:
            raise ValueError(f"placement of {self.array_id!r}: yaw_deg = {self.yaw_deg} "
                             "is outside [-360, 360]")

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 the array origin in the site frame, m."""
        return np.array([self.east_m, self.north_m, self.up_m], dtype=np.float64)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 R with v_site = R @ v_array."""
        yaw = math.radians(self.yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float64)

    def dir_to_site(self, v: np.ndarray) -> np.ndarray:
        """(3,) or (K, 3) vectors in the array frame -> the same vectors in the site frame."""
        return np.asarray(v, dtype=np.float64) @ self.rotation.T

    def dir_to_array(self, v: np.ndarray) -> np.ndarray:
        """(3,) or (K, 3) vectors in the site frame -> the array frame."""
        return np.asarray(v, dtype=np.float64) @ self.rotation

    def to_site(self, p: np.ndarray) -> np.ndarray:
        """(3,) or (K, 3) positions in the array frame, m -> site frame, m."""
        return self.dir_to_site(p) + self.origin

    def to_array(self, p: np.ndarray) -> np.ndarray:
        """(3,) or (K, 3) positions in the site frame, m -> array frame, m."""
        return self.dir_to_array(np.asarray(p, dtype=np.float64) - self.origin)

    def to_dict(self) -> dict[str, object]:
        """TOML/JSON-ready dict (the keys of a site session's [[arrays]] rows)."""
        return {"id": self.array_id, "east_m": self.east_m, "north_m": self.north_m,
                "up_m": self.up_m, "yaw_deg": self.yaw_deg}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> ArrayPlacement:
        """Inverse of `to_dict`; ValueError naming a missing or non-numeric key."""
        if "id" not in d:
            raise ValueError(f"array placement {d!r} has no 'id'")
        vals: dict[str, float] = {}
        for key in ("east_m", "north_m", "up_m", "yaw_deg"):
            v = d.get(key, 0.0)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"array placement {d['id']!r}: {key} = {v!r} is not a number")
            vals[key] = float(v)
        return cls(array_id=str(d["id"]), **vals)


def placement_from_geodetic(array_id: str, lat: float, lon: float, alt_amsl: float,
                            yaw_deg: float, site_lat: float, site_lon: float,
                            site_alt_amsl: float) -> ArrayPlacement:
    """The placement of an array given in WGS84 (deg, m AMSL) relative to the site origin."""
    import pymap3d  # a light pure-Python dependency; imported here to keep `import adapters` cheap

    e, n, u = pymap3d.geodetic2enu(lat, lon, alt_amsl, site_lat, site_lon, site_alt_amsl)
    return ArrayPlacement(array_id=array_id, east_m=float(e), north_m=float(n), up_m=float(u),
                          yaw_deg=float(yaw_deg))
