"""Site sessions: several placed arrays that heard the same sky, as one directory.

A site session is a directory:

    meta.toml        [site] name, lat, lon (deg WGS84), alt_amsl (m): the site origin
                     [stream] utc_start (RFC 3339, UTC of sample 0 on the site clock)
                     [scene] what made it (free-form; the simulator's config)
                     [[arrays]] id, east_m, north_m, up_m, yaw_deg (ArrayPlacement.to_dict),
                                and clock_offset_s where that array's clock is off
    truth.csv        the drone in the SITE frame (ENU m at the site origin), the header of
                     a single-array session's truth.csv (t, x, y, z, present; t in s since
                     the site's utc_start; several drones add its `drone` column, one row
                     per drone per time); absent when there is no truth
    arrays/<id>/     a complete single-array session (adapters.session): its meta.toml
                     [site] is the array's own lat/lon/alt_amsl and yaw_deg, its truth.csv
                     is in that array's frame, so every single-array command (`cuas
                     replay`, `cuas eval`'s loaders, spectrograms) works on one array

Frames and clocks: an array's frame relates to the site frame by its ArrayPlacement
(adapters.placement). Each array's `[stream] utc_start` is the site's plus its
clock_offset_s (0 when not recorded): an array whose clock runs 20 ms fast has
clock_offset_s = 0.020 and utc_start 20 ms late, while its samples are the same physical
instants as the other arrays' (simulated sites start every array at the same instant).

`read_site_session` validates: [[arrays]] ids unique, every arrays/<id> readable by
`adapters.session.read_session`, every placement consistent with that array's own Site
(position within PLACEMENT_TOLERANCE_M, yaw within YAW_TOLERANCE_DEG), and every array's
utc_start equal to the site's plus its recorded clock offset (within 1 us). Failures raise
`SessionError` naming the file and key.

Glossary: A arrays, K truth rows.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import tomli_w

from adapters.clock import Utc
from adapters.placement import ArrayPlacement, placement_from_geodetic
from adapters.session import (
    META_FILE,
    TRUTH_FILE,
    Session,
    SessionError,
    Site,
    Truth,
    read_session,
    read_truth,
    write_session,
    write_truth,
)
from adapters.toml_file import read_toml

__all__ = ["ARRAYS_DIR", "PLACEMENT_TOLERANCE_M", "YAW_TOLERANCE_DEG", "SiteSession",
           "array_site", "is_site_session", "read_site_session", "site_array_dir",
           "write_site_meta", "write_site_session"]

ARRAYS_DIR = "arrays"
PLACEMENT_TOLERANCE_M = 0.01
YAW_TOLERANCE_DEG = 1e-6
UTC_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class SiteSession:
    """An in-memory site session.

    Attributes:
        site: the site origin (its yaw_deg is 0: the site frame is ENU).
        placements: (A,) every array's placement, in the order of meta.toml [[arrays]].
        arrays: array id -> that array's single-array Session (its own frame and Site).
        utc_start: UTC of sample 0 on the site clock.
        truth: the drone(s) in the site frame (t s since utc_start), or None.
        clock_offsets_s: array id -> how far that array's clock is off, s (its utc_start
            minus the site's); arrays not named are on the site clock.
        scene: the [scene] table (free-form: what made the session).
    """

    site: Site
    placements: tuple[ArrayPlacement, ...]
    arrays: Mapping[str, Session]
    utc_start: Utc
    truth: Truth | None = None
    clock_offsets_s: Mapping[str, float] = field(default_factory=dict)
    scene: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "placements", tuple(self.placements))
        object.__setattr__(self, "arrays", MappingProxyType(dict(self.arrays)))
        object.__setattr__(self, "clock_offsets_s",
                           MappingProxyType({str(k): float(v)
                                             for k, v in self.clock_offsets_s.items()}))
        object.__setattr__(self, "scene", MappingProxyType(dict(self.scene)))
        ids = [p.array_id for p in self.placements]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"site {self.site.name!r}: array ids must be unique, repeated: {dup}")
        if set(ids) != set(self.arrays):
            raise ValueError(f"site {self.site.name!r}: placements {ids} and sessions "
                             f"{sorted(self.arrays)} name different arrays")
        stray = sorted(set(self.clock_offsets_s) - set(ids))
        if stray:
            raise ValueError(f"site {self.site.name!r}: clock offsets for unknown arrays {stray}")

    @property
    def array_ids(self) -> tuple[str, ...]:
        """(A,) the array ids in placement order."""
        return tuple(p.array_id for p in self.placements)

    def placement(self, array_id: str) -> ArrayPlacement:
        """The placement of array `array_id`; KeyError naming the known ids."""
        for p in self.placements:
            if p.array_id == array_id:
                return p
        raise KeyError(f"no array {array_id!r} in site {self.site.name!r} "
                       f"(arrays: {', '.join(self.array_ids)})")

    def clock_offset_s(self, array_id: str) -> float:
        """How far array `array_id`'s clock is off, s (0 when none is recorded)."""
        return float(self.clock_offsets_s.get(array_id, 0.0))


def site_array_dir(site_dir: str | Path, array_id: str) -> Path:
    """The single-array session directory of `array_id` inside a site session."""
    return Path(site_dir) / ARRAYS_DIR / array_id


def array_site(site: Site, placement: ArrayPlacement) -> Site:
    """The array's own Site (WGS84 of its origin, its yaw) from the site origin and its
    placement (pymap3d.enu2geodetic, exact on the ellipsoid)."""
    import pymap3d  # a light pure-Python dependency; imported here to keep `import adapters` cheap

    lat, lon, alt = pymap3d.enu2geodetic(placement.east_m, placement.north_m, placement.up_m,
                                         site.lat, site.lon, site.alt_amsl)
    return Site(name=f"{site.name}/{placement.array_id}", lat=float(lat), lon=float(lon),
                alt_amsl=float(alt), yaw_deg=placement.yaw_deg)


def is_site_session(path: str | Path) -> bool:
    """True if `path` is a site session directory: a meta.toml with [[arrays]] and an
    arrays/ folder (a single-array session has neither)."""
    d = Path(path)
    if not (d / META_FILE).is_file() or not (d / ARRAYS_DIR).is_dir():
        return False
    try:
        meta = tomllib.loads((d / META_FILE).read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return False
    return isinstance(meta.get("arrays"), list)


def write_site_meta(out_dir: str | Path, site: Site, placements: tuple[ArrayPlacement, ...],
                    utc_start: Utc, truth: Truth | None = None,
                    clock_offsets_s: Mapping[str, float] | None = None,
                    scene: Mapping[str, Any] | None = None) -> Path:
    """Write a site session's own files (meta.toml, truth.csv) into `out_dir` (created),
    for a writer that writes arrays/<id>/ one at a time (the simulator, to hold one
    array's audio at a time). Returns the directory."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    offsets = dict(clock_offsets_s or {})
    rows = []
    for p in placements:
        row = p.to_dict()
        if float(offsets.get(p.array_id, 0.0)) != 0.0:
            row["clock_offset_s"] = float(offsets[p.array_id])
        rows.append(row)
    meta: dict[str, Any] = {
        "site": {"name": site.name, "lat": float(site.lat), "lon": float(site.lon),
                 "alt_amsl": float(site.alt_amsl)},
        "stream": {"utc_start": utc_start.isoformat(9)},
        "scene": dict(scene or {}),
        "arrays": rows,
    }
    (out / META_FILE).write_text(tomli_w.dumps(meta))
    if truth is not None:
        write_truth(truth, out / TRUTH_FILE)
    elif (out / TRUTH_FILE).exists():
        (out / TRUTH_FILE).unlink()
    return out


def write_site_session(site_session: SiteSession, out_dir: str | Path) -> Path:
    """Write `site_session` into `out_dir` (created): meta.toml, truth.csv and every
    arrays/<id>/ (adapters.session.write_session). Returns the directory.

    Raises SessionError (from write_session) for an unwritable array session."""
    out = write_site_meta(out_dir, site_session.site, site_session.placements,
                          site_session.utc_start, site_session.truth,
                          site_session.clock_offsets_s, site_session.scene)
    for p in site_session.placements:
        write_session(site_session.arrays[p.array_id], site_array_dir(out, p.array_id))
    return out


def _site_table(meta: dict[str, Any], mpath: Path) -> Site:
    t = meta.get("site")
    if not isinstance(t, dict):
        raise SessionError(f"{mpath}: missing table [site]")
    vals: dict[str, float] = {}
    for key, lo, hi in (("lat", -90.0, 90.0), ("lon", -180.0, 180.0),
                        ("alt_amsl", -500.0, 9000.0)):
        v = t.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or not lo <= v <= hi:
            raise SessionError(f"{mpath}: [site] {key} = {v!r}: expected a number in "
                               f"[{lo:g}, {hi:g}]")
        vals[key] = float(v)
    if "name" not in t:
        raise SessionError(f"{mpath}: [site] is missing key 'name'")
    return Site(name=str(t["name"]), **vals)


def _placements(meta: dict[str, Any], mpath: Path
                ) -> tuple[tuple[ArrayPlacement, ...], dict[str, float]]:
    rows = meta.get("arrays")
    if not isinstance(rows, list) or not rows:
        raise SessionError(f"{mpath}: [[arrays]]: expected at least one [[arrays]] table")
    out, offsets = [], {}
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise SessionError(f"{mpath}: [arrays][{i}] must be a table, got {row!r}")
        try:
            p = ArrayPlacement.from_dict(row)
        except ValueError as exc:
            raise SessionError(f"{mpath}: [arrays][{i}]: {exc}") from None
        if "clock_offset_s" in row:
            off = row["clock_offset_s"]
            if isinstance(off, bool) or not isinstance(off, int | float) \
                    or not math.isfinite(off) or abs(off) > 3600.0:
                raise SessionError(f"{mpath}: [arrays][{i}].clock_offset_s = {off!r}: "
                                   "expected seconds in [-3600, 3600]")
            offsets[p.array_id] = float(off)
        out.append(p)
    ids = [p.array_id for p in out]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise SessionError(f"{mpath}: [[arrays]] id: ids must be unique, repeated: {dup}")
    return tuple(out), offsets


def _check_placement(site: Site, p: ArrayPlacement, s: Session, apath: Path) -> None:
    """SessionError if the array's own Site disagrees with its placement."""
    own = placement_from_geodetic(p.array_id, s.site.lat, s.site.lon, s.site.alt_amsl,
                                  s.site.yaw_deg, site.lat, site.lon, site.alt_amsl)
    err = float(np.linalg.norm(own.origin - p.origin))
    if err > PLACEMENT_TOLERANCE_M:
        raise SessionError(
            f"{apath / META_FILE}: [site] lat/lon/alt_amsl put array {p.array_id!r} at "
            f"({own.east_m:.3f}, {own.north_m:.3f}, {own.up_m:.3f}) m in the site frame, "
            f"the site's [[arrays]] placement says ({p.east_m:.3f}, {p.north_m:.3f}, "
            f"{p.up_m:.3f}) m ({err:.3f} m apart, tolerance {PLACEMENT_TOLERANCE_M} m)")
    dyaw = (s.site.yaw_deg - p.yaw_deg + 180.0) % 360.0 - 180.0
    if abs(dyaw) > YAW_TOLERANCE_DEG:
        raise SessionError(f"{apath / META_FILE}: [site] yaw_deg = {s.site.yaw_deg!r}, the "
                           f"site's [[arrays]] placement of {p.array_id!r} says "
                           f"yaw_deg = {p.yaw_deg!r}")


def read_site_session(site_dir: str | Path, *, load_audio: bool = True,
                      allow_short: bool = False) -> SiteSession:
    """Read and validate a site session directory (see the module docstring).

    Args:
        site_dir: the directory.
        load_audio, allow_short: passed to `adapters.session.read_session` for each array.

    Raises:
        SessionError: a part is missing or malformed, or the arrays disagree with the
            site's placements or clock; the message names the file and key.
    """
    d = Path(site_dir)
    mpath = d / META_FILE
    if not d.is_dir():
        raise SessionError(f"{d}: not a site session directory (no such directory)")
    if not mpath.is_file():
        raise SessionError(f"{mpath}: missing (a site session needs meta.toml)")
    meta = read_toml(mpath, SessionError)
    site = _site_table(meta, mpath)
    stream = meta.get("stream")
    if not isinstance(stream, dict) or "utc_start" not in stream:
        raise SessionError(f"{mpath}: [stream] is missing key 'utc_start'")
    try:
        utc_start = Utc.parse(str(stream["utc_start"]))
    except ValueError as exc:
        raise SessionError(f"{mpath}: [stream] utc_start: {exc}") from None
    placements, offsets = _placements(meta, mpath)
    arrays: dict[str, Session] = {}
    for p in placements:
        apath = site_array_dir(d, p.array_id)
        if not apath.is_dir():
            raise SessionError(f"{mpath}: [[arrays]] id = {p.array_id!r}: no session "
                               f"directory {apath}")
        s = read_session(apath, load_audio=load_audio, allow_short=allow_short)
        _check_placement(site, p, s, apath)
        want = utc_start + offsets.get(p.array_id, 0.0)
        got = s.utc0
        if abs(got.seconds_since(want)) > UTC_TOLERANCE_S:
            raise SessionError(
                f"{apath / META_FILE}: [stream] utc_start = {got.isoformat(9)}, the site's "
                f"utc_start {utc_start.isoformat(9)} plus clock_offset_s "
                f"{offsets.get(p.array_id, 0.0):g} says {want.isoformat(9)} (record the "
                f"offset in {mpath} [[arrays]] clock_offset_s)")
        arrays[p.array_id] = s
    tpath = d / TRUTH_FILE
    truth = read_truth(tpath) if tpath.exists() else None
    scene = meta.get("scene", {})
    return SiteSession(site=site, placements=placements, arrays=arrays, utc_start=utc_start,
                       truth=truth, clock_offsets_s=offsets,
                       scene=scene if isinstance(scene, dict) else {})
