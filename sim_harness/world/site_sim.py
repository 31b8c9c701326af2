"""Simulate a site: several placed arrays hearing the same drone on one UTC clock.

`simulate_site(cfg, layout)` flies `cfg`'s drone (its trajectory is in the site frame, the
frame the MMAUD flights were recorded in) and simulates, for each array of the `Layout`,
the session that array hears (`simulate_session(..., placement=, array_index=)`): the
propagation delay, 1/r level and air absorption from its own distance, its own roof
reflection (the scene's ground plane, `ground_z_m` below the site origin, is
`ground_z_m - up_m` below the array), its own ambient, wind and mic mismatch draws, while
the drone's signal (and the carpark's machinery, which stands where the seed puts it in
the site frame) is the same for every array. Array 0 keeps the single-array noise streams,
so the first array of a layout standing at the origin with yaw 0 hears exactly the
single-array session of the same config.

Every array's sample 0 is the same physical instant, the site's `utc_start`. A
`clock_offsets` entry (`{"b": 0.020}`, s) records that array's clock as that much off:
its meta.toml `[stream] utc_start` is the site's plus the offset (a clock 20 ms fast
stamps its first sample 20 ms late) and the site meta.toml [[arrays]] row records
`clock_offset_s`; its audio is unchanged. A fusion that trusts the stamps sees that
array's bearings 20 ms late.

`write_simulated_site(cfg, layout, out_dir)` writes the site session directory
(adapters.site_session) one array at a time (one array's audio in memory at a time);
`simulate_site` returns it in memory (for short sessions and tests).

A config of several drones (`SimConfig.extra_drones`) is heard by every array alike: each
drone's flight is in the site frame, the site truth.csv has its `drone` column and [scene]
its `drones` list.

Glossary: A arrays, K truth rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from adapters.clock import DEFAULT_SESSION_UTC_START, Utc
from adapters.placement import ArrayPlacement
from adapters.session import Session, Site, Truth, write_session
from adapters.site_session import SiteSession, array_site, site_array_dir, write_site_meta
from sim_harness.world.layouts import Layout
from sim_harness.world.simulate import SimConfig, simulate_session

__all__ = ["simulate_site", "site_origin", "write_simulated_site"]

_SITE_SCENE_KEYS = ("name", "drone", "trajectory", "seed", "start_s", "duration_s",
                    "range_scale", "rotate_deg", "absent", "speed_of_sound_m_s",
                    "tool_version", "sim_version", "scene_overrides", "drone_overrides",
                    "drones")


def site_origin(cfg: SimConfig, layout: Layout) -> Site:
    """The site origin: the layout's, else the scene's site (as an ENU origin, yaw 0)."""
    s = layout.site if layout.site is not None else cfg.resolved_scene().site
    return Site(name=s.name, lat=s.lat, lon=s.lon, alt_amsl=s.alt_amsl, yaw_deg=0.0)


def _check_offsets(layout: Layout, clock_offsets: Mapping[str, float]) -> dict[str, float]:
    ids = [p.array_id for p in layout.placements]
    bad = sorted(set(clock_offsets) - set(ids))
    if bad:
        raise ValueError(f"clock offset for {bad[0]!r}: layout {layout.name!r} has arrays "
                         f"{', '.join(ids)}")
    out = {str(k): float(v) for k, v in clock_offsets.items()}
    for k, v in out.items():
        if not abs(v) <= 3600.0:
            raise ValueError(f"clock offset of {k!r} = {v} s: expected seconds in [-3600, 3600]")
    return out


def _arrays(cfg: SimConfig, layout: Layout, site: Site, utc_start: Utc,
            offsets: Mapping[str, float], progress: bool
            ) -> Iterator[tuple[ArrayPlacement, Session]]:
    """Each array's placement and session, simulated one at a time."""
    for i, la in enumerate(layout.arrays):
        p = la.placement
        acfg = dataclasses.replace(cfg, array=la.preset, array_id=p.array_id)
        s = simulate_session(acfg, progress=progress, placement=p,
                             array_index=None if i == 0 else i)
        yield p, dataclasses.replace(s, site=array_site(site, p),
                                     utc_start=utc_start + offsets.get(p.array_id, 0.0))


def _site_truth(p: ArrayPlacement, s: Session) -> Truth | None:
    if s.truth is None:
        return None
    return Truth(t=s.truth.t.copy(), pos=p.to_site(s.truth.pos), present=s.truth.present.copy(),
                 drone=None if s.truth.drone is None else s.truth.drone.copy())


def _site_scene(layout: Layout, first: Session) -> dict[str, Any]:
    scene = {k: first.scene[k] for k in _SITE_SCENE_KEYS if k in first.scene}
    if "site_ground_z_m" in first.scene:
        scene["ground_z_m"] = first.scene["site_ground_z_m"]
    scene["layout"] = layout.name
    scene["array_presets"] = [a.preset for a in layout.arrays]
    return scene


def simulate_site(cfg: SimConfig, layout: Layout, *,
                  clock_offsets: Mapping[str, float] | None = None,
                  utc_start: Utc | None = None, progress: bool = False) -> SiteSession:
    """Simulate every array of `layout` hearing `cfg`'s drone (see the module docstring).

    Args:
        cfg: the drone, flight, scene and seed (its `array`/`array_id` are replaced by
            each array's preset and id).
        layout: the arrays and their placements.
        clock_offsets: array id -> clock offset, s (recorded, audio unchanged).
        utc_start: UTC of every array's sample 0 (default 2025-01-01T00:00:00Z).
        progress: tqdm progress bars on stderr.

    Raises:
        ValueError naming a bad config value, an unknown array id of `clock_offsets`.
    """
    offsets = _check_offsets(layout, clock_offsets or {})
    site = site_origin(cfg, layout)
    t0 = DEFAULT_SESSION_UTC_START if utc_start is None else utc_start
    arrays = {p.array_id: s for p, s in _arrays(cfg, layout, site, t0, offsets, progress)}
    first = layout.placements[0]
    return SiteSession(site=site, placements=layout.placements, arrays=arrays, utc_start=t0,
                       truth=_site_truth(first, arrays[first.array_id]),
                       clock_offsets_s=offsets, scene=_site_scene(layout, arrays[first.array_id]))


def write_simulated_site(cfg: SimConfig, layout: Layout, out_dir: str | Path, *,
                         clock_offsets: Mapping[str, float] | None = None,
                         utc_start: Utc | None = None, progress: bool = False) -> Path:
    """`simulate_site` written straight to the site session directory `out_dir`, holding
    one array's audio at a time. Returns the directory."""
    offsets = _check_offsets(layout, clock_offsets or {})
    site = site_origin(cfg, layout)
    t0 = DEFAULT_SESSION_UTC_START if utc_start is None else utc_start
    out = Path(out_dir)
    truth, scene = None, {}
    for i, (p, s) in enumerate(_arrays(cfg, layout, site, t0, offsets, progress)):
        if i == 0:
            truth, scene = _site_truth(p, s), _site_scene(layout, s)
        write_session(s, site_array_dir(out, p.array_id))
    return write_site_meta(out, site, layout.placements, t0, truth, offsets, scene)
