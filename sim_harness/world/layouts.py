"""Site layouts: where the arrays of a simulated site stand.

A `Layout` is a list of arrays, each an `adapters.placement.ArrayPlacement` (its origin in
the site frame, ENU m, and its yaw) and an array preset (`adapters.arrays`), plus the site
origin (WGS84) or None for the scene's site. The site frame is the frame the trajectories
are in: the packaged MMAUD flights were recorded around the one MMAUD rig, so that rig's
origin is the site origin, and a preset's array `a` stands there with yaw 0 (the single
array of today's sessions).

Presets (`LAYOUTS`):

- `single`: one array `a` at the origin (today's sessions; `cuas sim`'s default).
- `triangle-3`: three `mmaud-rig` arrays on a near-equilateral triangle of ~20 m sides
  whose centroid (2.9, 11.2) m lies over the MMAUD flight area (the five flights span
  x -2..6 m, y -5..19 m, heights 0-19 m; median (2.5, 8, 8.5) m): `a` (0, 0, 0) yaw 0,
  `b` (14, 14.5, 1.5) yaw 115, `c` (-5.5, 19, 3) yaw 235 (sides 20.2, 19.8, 20.0 m).
- `carpark-4`: four `mmaud-rig` arrays on a 60 m square standing on one corner, the
  origin, with its diagonal up the +y axis over the carpark flights (the Avata and M300
  flights scaled x4.5 / x3.5 span x -8..27 m, y -21..66 m): `a` (0, 0, 0) yaw 0,
  `b` (42.43, 42.43, 1.5) yaw 80, `c` (0, 84.85, 3) yaw 190, `d` (-42.43, 42.43, 1.5) yaw 275.
- a site.toml PATH (`load_layout_file`): its `[[arrays]]` tables give `id`, `preset`
  (default `mmaud-rig`), the placement as `east_m`/`north_m`/`up_m` (m from the site
  origin) or `lat`/`lon`/`alt_amsl` (WGS84; then `[site]` lat/lon/alt_amsl is needed),
  and `yaw_deg`; other keys (those of `cuas run`'s site.toml) are ignored, so the same
  file can describe the live site and its simulation.

Heights differ (0, 1.5, 3 m) so that the arrays' roof reflections differ and no two
arrays share a plane; yaws differ so each array's frame is exercised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adapters.arrays import ARRAY_PRESETS
from adapters.placement import ArrayPlacement, placement_from_geodetic
from adapters.session import Site
from adapters.toml_file import read_toml

__all__ = ["LAYOUTS", "Layout", "LayoutArray", "get_layout", "load_layout_file"]

DEFAULT_PRESET = "mmaud-rig"


@dataclass(frozen=True)
class LayoutArray:
    """One array of a layout: its placement in the site frame and its geometry preset."""

    placement: ArrayPlacement
    preset: str = DEFAULT_PRESET

    def __post_init__(self) -> None:
        if self.preset not in ARRAY_PRESETS:
            raise ValueError(f"array {self.placement.array_id!r}: preset {self.preset!r} is "
                             f"not one of {', '.join(sorted(ARRAY_PRESETS))}")


@dataclass(frozen=True)
class Layout:
    """The arrays of a site.

    Attributes:
        name: the preset's name, or the site.toml file's stem.
        arrays: (A,) the arrays, ids unique.
        site: the site origin, or None for the scene's site.
    """

    name: str
    arrays: tuple[LayoutArray, ...]
    site: Site | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "arrays", tuple(self.arrays))
        if not self.arrays:
            raise ValueError(f"layout {self.name!r} has no arrays")
        ids = [a.placement.array_id for a in self.arrays]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"layout {self.name!r}: array ids must be unique, repeated: {dup}")

    @property
    def placements(self) -> tuple[ArrayPlacement, ...]:
        return tuple(a.placement for a in self.arrays)

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-ready description (what a cache name hashes)."""
        return {"name": self.name,
                "site": None if self.site is None else [self.site.name, self.site.lat,
                                                        self.site.lon, self.site.alt_amsl],
                "arrays": [{**a.placement.to_dict(), "preset": a.preset} for a in self.arrays]}


def _preset_layout(name: str, rows: list[tuple[str, float, float, float, float]]) -> Layout:
    return Layout(name=name, arrays=tuple(
        LayoutArray(ArrayPlacement(i, e, n, u, yaw)) for i, e, n, u, yaw in rows))


_H = round(60.0 / math.sqrt(2.0), 2)  # half the diagonal of a 60 m square, m

LAYOUTS: dict[str, Layout] = {
    "single": _preset_layout("single", [("a", 0.0, 0.0, 0.0, 0.0)]),
    "triangle-3": _preset_layout("triangle-3", [
        ("a", 0.0, 0.0, 0.0, 0.0), ("b", 14.0, 14.5, 1.5, 115.0),
        ("c", -5.5, 19.0, 3.0, 235.0)]),
    "carpark-4": _preset_layout("carpark-4", [
        ("a", 0.0, 0.0, 0.0, 0.0), ("b", _H, _H, 1.5, 80.0), ("c", 0.0, 2 * _H, 3.0, 190.0),
        ("d", -_H, _H, 1.5, 275.0)]),
}


def _num(t: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    v = t.get(key, default)
    if v is None:
        raise ValueError(f"{where} is missing key {key!r}")
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where}.{key} = {v!r}: expected a number")
    return float(v)


def _site(doc: dict[str, Any], path: Path) -> Site | None:
    t = doc.get("site")
    if t is None:
        return None
    if not isinstance(t, dict):
        raise ValueError(f"{path}: [site] must be a table")
    where = f"{path}: [site]"
    lat, lon = _num(t, "lat", where), _num(t, "lon", where)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ValueError(f"{where}: lat {lat}, lon {lon} outside [-90, 90] x [-180, 180]")
    return Site(name=str(t.get("name", path.stem)), lat=lat, lon=lon,
                alt_amsl=_num(t, "alt_amsl", where, 0.0))


def _layout_array(t: Any, i: int, path: Path, site: Site | None) -> LayoutArray:
    where = f"{path}: [arrays][{i}]"
    if not isinstance(t, dict):
        raise ValueError(f"{where} must be a table, got {t!r}")
    if not isinstance(t.get("id"), str) or not t["id"]:
        raise ValueError(f"{where}.id = {t.get('id')!r}: expected a non-empty string")
    aid = t["id"]
    preset = t.get("preset", DEFAULT_PRESET)
    if "preset" not in t and "mic_positions" in t:
        raise ValueError(f"{where}: the simulator needs a preset (one of "
                         f"{', '.join(sorted(ARRAY_PRESETS))}), not mic_positions")
    if preset not in ARRAY_PRESETS:
        raise ValueError(f"{where}.preset = {preset!r}: expected one of "
                         f"{', '.join(sorted(ARRAY_PRESETS))}")
    yaw = _num(t, "yaw_deg", where, 0.0)
    enu = [k for k in ("east_m", "north_m", "up_m") if k in t]
    geo = [k for k in ("lat", "lon", "alt_amsl") if k in t]
    try:
        if enu and geo:
            raise ValueError(f"{where}: give east_m/north_m/up_m or lat/lon/alt_amsl, not both")
        if geo:
            if site is None:
                raise ValueError(f"{where}: lat/lon/alt_amsl need the site origin in [site]")
            placement = placement_from_geodetic(
                aid, _num(t, "lat", where), _num(t, "lon", where),
                _num(t, "alt_amsl", where, site.alt_amsl), yaw, site.lat, site.lon,
                site.alt_amsl)
        else:
            placement = ArrayPlacement(aid, _num(t, "east_m", where, 0.0),
                                       _num(t, "north_m", where, 0.0),
                                       _num(t, "up_m", where, 0.0), yaw)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(str(path)) else f"{where}: {msg}") from None
    return LayoutArray(placement=placement, preset=preset)


def load_layout_file(path: str | Path) -> Layout:
    """A layout from a site.toml's [site] and [[arrays]] (see the module docstring).

    Raises:
        ValueError / FileNotFoundError naming the file and the key.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"layout file {p} does not exist")
    doc = read_toml(p)
    site = _site(doc, p)
    rows = doc.get("arrays")
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{p}: [[arrays]]: expected at least one [[arrays]] table")
    arrays = tuple(_layout_array(t, i, p, site) for i, t in enumerate(rows))
    try:
        return Layout(name=p.stem, arrays=arrays, site=site)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


def get_layout(spec: str) -> Layout:
    """A preset by name, or a site.toml path (anything with a path separator or ending in
    .toml).

    Raises:
        ValueError: an unknown preset name (the message lists them), a bad file.
        FileNotFoundError: a path that does not exist.
    """
    if spec in LAYOUTS:
        return LAYOUTS[spec]
    if spec.endswith(".toml") or "/" in spec or Path(spec).is_file():
        return load_layout_file(spec)
    raise ValueError(f"unknown layout {spec!r}; choose from {', '.join(LAYOUTS)} "
                     "or give a site.toml path")
