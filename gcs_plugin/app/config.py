"""`site.toml`: the plugin's configuration, parsed once into validated frozen dataclasses.

Tables:

    [site]        name, lat, lon (deg WGS84), alt_amsl (m), yaw_deg
    [zenoh]       mode, listen, connect (endpoint lists), multicast_scouting,
                  allow_insecure_remote; [zenoh.tls] (mutual TLS) and [zenoh.access]
                  (who may put what): adapters.zenoh_config, gcs_plugin.app.exposure
    [[arrays]]    id; preset or mic_positions (or neither: geometry from the node's
                  `info` queryable); fs, full_scale_pa, sample_format; optional
                  placement in the site frame: east_m/north_m/up_m (m from the [site]
                  origin) or lat/lon/alt_amsl (WGS84), and yaw_deg (ArrayConfig.placement);
                  optional reflector_z_m + air_temp_c (the reflecting plane below the
                  array: range from the ground reflection with `classical+refl`;
                  gcs_plugin.acoustic.reflection_ranging)
    [models]      localizer (one of gcs_plugin.acoustic.registry.LOCALIZER_NAMES: "classical",
                  "classical+refl" (every array then needs reflector_z_m + air_temp_c),
                  "onnx"), localizer_path, policy (spec), actor_path, step_rate_hz,
                  sources ("single", default: one bearing per array step; "multi": also
                  the multi-source front-end's further bearings, several drones per array)
    [mavlink]     see gcs_plugin.cues.mavlink.config (absent: no MAVLink output)
    [sbs]         SBS-1 (BaseStation) TCP feed: enabled, host, port, rate_hz, max_clients
                  (absent, or enabled = false: no feed)
    [[cameras]]   see gcs_plugin.cues.mavlink.config
    [ingest]      bounds of what the zenoh source takes per array (IngestLimits):
                  queue_mib, hold_mib, max_chunk_s, max_jump_s (absent: the defaults)
    [fusion]      site fusion of several placed arrays (FusionConfig): enabled (default
                  true when >= 2 arrays give a placement), lag_s, min_crossing_deg,
                  use_range, uncertainty_path
    [status]      the runners' status topic (StatusConfig: gcs_plugin.app.status): enabled
                  (default true), rate_hz (default 1), bands (spectrogram bands, default 48)
    [view]        the operator's web page (`cuas view`, ViewConfig): listen ("host:port",
                  default "127.0.0.1:8080"), allow_remote (default false: a listen address
                  off loopback is refused)

Every error is a ValueError whose message names the key (`[arrays][1].fs`) and
the value expected. `EXAMPLE_TOML` is the commented example of `cuas config
example`; it binds loopback only.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adapters.arrays import ARRAY_PRESETS
from adapters.placement import ArrayPlacement, placement_from_geodetic
from adapters.session import SAMPLE_FORMATS, Site
from adapters.site_session import array_site
from adapters.types import ArrayGeometry
from adapters.wire import MAX_CHANNELS
from adapters.zenoh_config import MODES, ZenohAccess, ZenohSettings, ZenohTls
from adapters.zenoh_keys import check_key_name
from gcs_plugin.acoustic.reflection_ranging import ReflectorSite, speed_of_sound
from gcs_plugin.acoustic.registry import LOCALIZER_NAMES, REFLECTION_LOCALIZER, LocalizerSpec
from gcs_plugin.app.exposure import check_site_security
from gcs_plugin.cues.mavlink.config import (
    CameraConfig,
    MavlinkConfig,
    parse_cameras,
    parse_mavlink_config,
)
from gcs_plugin.loop.policy import STEP_RATE_HZ
from gcs_plugin.loop.site_fusion import DEFAULT_FUSION, FusionOptions

DEFAULT_MAX_MICS = 64
"""Mics per array unless [[arrays]] max_mics says otherwise (at most the wire format's
adapters.wire.MAX_CHANNELS = 256): the loop's per-step work grows with the M(M-1)/2 pairs."""
MAX_MIC_COORD_M = 10_000.0
"""|x|, |y|, |z| of a mic position, m (a distributed array spans metres to kilometres)."""
MAX_CONFIG_BYTES = 1 << 20
"""A site.toml larger than this is refused before parsing (1000 mic rows take ~40 kB)."""


@dataclass(frozen=True)
class ArrayConfig:
    """One configured array.

    Attributes:
        array_id: the array's name (key-expression chunk).
        geometry: configured geometry, or None (taken from the node's `info`).
        fs: expected sample rate, Hz (None: whatever the node says).
        full_scale_pa: pascals at digital full scale (classical localizer, recorder).
        sample_format: how the recorder stores its audio and the publisher sends it.
        site: where the array stands (the site's position unless the array gives its own).
        placement: where the array stands in the site frame (ENU m at [site]'s lat/lon/
            alt_amsl) and its yaw: from east_m/north_m/up_m, or from its own lat/lon/alt_amsl
            (adapters.placement.placement_from_geodetic), else the site origin; yaw_deg the
            array's own, else [site] yaw_deg.
        preset: the preset named by `preset`, or None (`cuas capture` takes its channel
            map and rate from it).
        channels: `channels = [...]`: 0-based device channel of each mic, in mic order
            (`cuas capture`; None: the preset's map, else the first M channels).
        reflector: the reflecting plane below the array and the air's speed of sound
            (range from the ground reflection, used by `classical+refl` only), or None.
        max_mics: the most mics this array may have (`max_mics`, default DEFAULT_MAX_MICS
            = 64, at most the wire format's 256 channels): a configured geometry with more
            is refused here; one from the node's `info` reply must be held to it too.
        placed: the table gave a position (east_m/north_m/up_m or lat/lon/alt_amsl), not
            just the site origin by default.
    """

    array_id: str
    geometry: ArrayGeometry | None
    fs: int | None
    full_scale_pa: float
    sample_format: str
    site: Site
    placement: ArrayPlacement
    placed: bool = False
    reflector: ReflectorSite | None = None
    preset: str | None = None
    channels: tuple[int, ...] | None = None
    max_mics: int = DEFAULT_MAX_MICS


@dataclass(frozen=True)
class ModelsConfig:
    """What runs the loop.

    Attributes:
        localizer: one of LOCALIZER_NAMES (gcs_plugin.acoustic.registry.make_localizer).
        localizer_path: ONNX model or classical calibration file (None: the shipped default).
        policy: a `make_policy` spec ("fixed:0.5", "adaptive", ...).
        actor_path: actor ONNX for learned policies (None: the shipped default).
        step_rate_hz: decision rate, Hz.
        sources: "single" (the localizer's one bearing per step) or "multi" (the pipeline's
            multi-source front-end too: StepResult.sources, on a fused site one further
            bearing-only measurement each; gcs_plugin.loop.pipeline.make_pipeline).
    """

    localizer: str = "classical"
    localizer_path: Path | None = None
    policy: str = "fixed:0.5"
    actor_path: Path | None = None
    step_rate_hz: float = STEP_RATE_HZ
    sources: str = "single"

    def localizer_spec(self, reflector: ReflectorSite | None) -> LocalizerSpec:
        """The localizer of an array under this table (`reflector`: the array's reflecting
        plane, used by `classical+refl` only): LocalizerSpec.parse of localizer +
        localizer_path."""
        return LocalizerSpec.parse(self.localizer, self.localizer_path,
                                   site_reflector=reflector)


@dataclass(frozen=True)
class SbsConfig:
    """The SBS-1 (BaseStation) TCP feed of `cuas run` (gcs_plugin.cues.sbs.SbsCueSink).

    Attributes:
        enabled: serve the feed (a [sbs] table without `enabled` means true).
        host: address to listen on (default loopback only).
        port: TCP port (default 30003, what QGroundControl's ADSB server setting uses).
        rate_hz: MSG,3 + MSG,4 lines per confirmed track per second.
        max_clients: clients served at once (1..1024, default gcs_plugin.cues.sbs
            DEFAULT_MAX_CLIENTS = 32); more are refused and counted (clients_refused).
    """

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = 30003
    rate_hz: float = 2.0
    max_clients: int = 32


@dataclass(frozen=True)
class IngestLimits:
    """What the zenoh source takes per array ([ingest]; adapters.zenoh_source.ZenohSource).

    Attributes:
        queue_mib: per-array queue bound in MiB of payload (default 8; past it a chunk is
            dropped before it is copied, counted queue_bytes_dropped).
        hold_mib: MiB of payloads held while the array's geometry is unknown (default 4;
            counted hold_bytes_dropped).
        max_chunk_s: longest chunk taken, s (default 1; longer ones counted too_big /
            rejected "frames" before any allocation).
        max_jump_s: a forward jump beyond this starts a new stream, s (default 3; one reset,
            not one coasted step per missing 0.1 s).
    """

    queue_mib: float = 8.0
    hold_mib: float = 4.0
    max_chunk_s: float = 1.0
    max_jump_s: float = 3.0

    def source_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ZenohSource for these limits."""
        return {"queue_bytes": int(self.queue_mib * (1 << 20)),
                "hold_bytes": int(self.hold_mib * (1 << 20)),
                "max_chunk_s": self.max_chunk_s, "max_jump_s": self.max_jump_s}


@dataclass(frozen=True)
class FusionConfig:
    """Site fusion of several placed arrays ([fusion]; gcs_plugin.loop.site_fusion).

    Attributes:
        enabled: fuse the arrays into one track per drone (default: true when at least two
            [[arrays]] give a placement); false: every array's own pipeline and tracks, as
            with one array.
        lag_s: how late (UTC) an array's measurement may reach the fusion and still be
            applied in order, s (FusionTracker lag_s; the fused track is that much behind).
        min_crossing_deg: smallest angle between two arrays' bearings a track is born from.
        use_range: use the localizers' ranges as well as their bearings; None (default):
            FusionOptions' rule (bearings only with two or more arrays).
        sigma_u_scale: the bearings' sigma_u scale (None: SIGMA_U_SCALE of the localizer).
        uncertainty_path: the localizer's uncertainty card, relative to the site.toml's
            directory (None: the shipped models/artifacts/uncertainty.json).

    The defaults are gcs_plugin.loop.site_fusion.DEFAULT_FUSION's, the options `cuas replay
    SITE` and `cuas eval` use, so a live site fuses as its replay does.
    """

    enabled: bool = False
    lag_s: float = DEFAULT_FUSION.lag_s
    min_crossing_deg: float = DEFAULT_FUSION.min_crossing_deg
    use_range: bool | None = DEFAULT_FUSION.use_range
    sigma_u_scale: float | None = DEFAULT_FUSION.sigma_u_scale
    uncertainty_path: Path | None = None

    def options(self) -> FusionOptions:
        """These settings as the FusionOptions SiteFusion.from_options takes."""
        return FusionOptions(lag_s=self.lag_s, use_range=self.use_range,
                             min_crossing_deg=self.min_crossing_deg, xi_min=DEFAULT_FUSION.xi_min,
                             sigma_u_scale=self.sigma_u_scale)


@dataclass(frozen=True)
class StatusConfig:
    """The runners' status topic ([status]; gcs_plugin.app.status).

    Attributes:
        enabled: publish it (false: no status messages at all).
        rate_hz: messages per array per second (0.1..10).
        bands: spectrogram bands per column (8..128).
    """

    enabled: bool = True
    rate_hz: float = 1.0
    bands: int = 48


@dataclass(frozen=True)
class ViewConfig:
    """The operator's web page ([view]; `cuas view`, gcs_plugin.app.view).

    Attributes:
        listen: "host:port" the page is served on (default loopback port 8080).
        allow_remote: accept a listen host off loopback (the page has no authentication).
    """

    listen: str = "127.0.0.1:8080"
    allow_remote: bool = False


@dataclass(frozen=True)
class SiteConfig:
    """The whole site.toml.

    Attributes:
        site: the site (name = key-expression chunk of every zenoh key).
        zenoh: how the plugin opens its zenoh session.
        arrays: configured arrays (ids unique).
        models: localizer and policy.
        mavlink: MAVLink output, None when [mavlink] is absent.
        cameras: pan-tilt cameras to cue.
        sbs: the SBS-1 feed, None when [sbs] is absent.
        source: the file it came from ("" if parsed from a dict).
        tracks_csv: [log] tracks_csv: `cuas run` writes every step there as tracks.csv
            (relative paths are relative to the working directory; None: no file).
        ingest: [ingest] bounds of the zenoh source (IngestLimits).
        fusion: [fusion] (FusionConfig; enabled by default with >= 2 placed arrays).
        status: [status] (StatusConfig). view: [view] (ViewConfig).
    """

    site: Site
    zenoh: ZenohSettings
    arrays: tuple[ArrayConfig, ...]
    models: ModelsConfig
    mavlink: MavlinkConfig | None = None
    cameras: tuple[CameraConfig, ...] = ()
    sbs: SbsConfig | None = None
    source: str = ""
    tracks_csv: Path | None = None
    ingest: IngestLimits = field(default_factory=IngestLimits)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    status: StatusConfig = field(default_factory=StatusConfig)
    view: ViewConfig = field(default_factory=ViewConfig)

    @property
    def placements(self) -> dict[str, ArrayPlacement]:
        """array id -> its placement in the site frame, every configured array."""
        return {a.array_id: a.placement for a in self.arrays}

    def source_kwargs(self) -> dict[str, Any]:
        """ZenohSource keyword arguments: the [ingest] limits, and as the most channels an
        `info` geometry may have, the largest max_mics of the configured arrays."""
        return self.ingest.source_kwargs() | {
            "max_channels": max(a.max_mics for a in self.arrays)}

    def array(self, array_id: str) -> ArrayConfig:
        """The array named `array_id`; ValueError listing the configured ones."""
        for a in self.arrays:
            if a.array_id == array_id:
                return a
        raise ValueError(f"array {array_id!r} is not configured (arrays: "
                         f"{', '.join(a.array_id for a in self.arrays)})")


def _get(table: dict[str, Any], key: str, where: str, kinds: tuple[type, ...], expected: str,
         default: Any = ..., ) -> Any:
    if key not in table:
        if default is ...:
            raise ValueError(f"{where}.{key}: missing (expected {expected})")
        return default
    v = table[key]
    if isinstance(v, bool) and bool not in kinds:
        raise ValueError(f"{where}.{key} = {_short(v)}: expected {expected}")
    if not isinstance(v, kinds):
        raise ValueError(f"{where}.{key} = {_short(v)}: expected {expected}")
    return v


def _short(v: Any) -> str:
    """repr of a config value, at most 60 characters (a 400-digit number stays one line)."""
    r = repr(v)
    return r if len(r) <= 60 else f"{r[:28]}...{r[-12:]} ({len(r)} characters)"


def _float(table: dict[str, Any], key: str, where: str, lo: float, hi: float,
           default: Any = ...) -> float:
    v = _get(table, key, where, (int, float), f"a number in [{lo}, {hi}]", default)
    if not (lo <= v <= hi and math.isfinite(v)):  # compare first: a huge int is no float
        raise ValueError(f"{where}.{key} = {_short(v)}: expected a number in [{lo}, {hi}]")
    return float(v)


def _unknown(table: dict[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise ValueError(f"{where}: unknown key(s) {extra} (expected some of {sorted(allowed)})")


def _table(doc: dict[str, Any], key: str, required: bool) -> dict[str, Any]:
    if key not in doc:
        if required:
            raise ValueError(f"[{key}]: missing table")
        return {}
    t = doc[key]
    if not isinstance(t, dict):
        raise ValueError(f"[{key}] must be a table, got {_short(t)}")
    return t


def _parse_site(t: dict[str, Any], where: str = "[site]") -> Site:
    _unknown(t, {"name", "lat", "lon", "alt_amsl", "yaw_deg"}, where)
    name = _get(t, "name", where, (str,), "a name without / * $ ? # or spaces")
    try:
        check_key_name("site", name)
    except ValueError as exc:
        raise ValueError(f"{where}.name: {exc}") from None
    return Site(name=name, lat=_float(t, "lat", where, -90, 90),
                lon=_float(t, "lon", where, -180, 180),
                alt_amsl=_float(t, "alt_amsl", where, -500, 9000),
                yaw_deg=_float(t, "yaw_deg", where, -360, 360, 0.0))


def _endpoints(t: dict[str, Any], key: str, where: str) -> tuple[str, ...]:
    v = _get(t, key, where, (list,), "a list of endpoints like \"tcp/127.0.0.1:7447\"", [])
    if not all(isinstance(e, str) for e in v):
        raise ValueError(f"{where}.{key} = {_short(v)}: expected a list of endpoint strings")
    return tuple(v)


def _parse_zenoh_tls(t: Any, base: Path, where: str = "[zenoh.tls]") -> ZenohTls:
    if not isinstance(t, dict):
        raise ValueError(f"{where} must be a table, got {_short(t)}")
    _unknown(t, {"root_ca_certificate", "certificate", "private_key",
                 "verify_name_on_connect"}, where)
    paths = {k: base / _get(t, k, where, (str,), "a PEM file path (`cuas certs`)")
             for k in ("root_ca_certificate", "certificate", "private_key")}
    return ZenohTls(**paths, verify_name_on_connect=_get(
        t, "verify_name_on_connect", where, (bool,), "true or false", True))


def _parse_zenoh_access(t: Any, site: str, where: str = "[zenoh.access]") -> ZenohAccess:
    if not isinstance(t, dict):
        raise ValueError(f"{where} must be a table, got {_short(t)}")
    _unknown(t, {"plugin", "nodes"}, where)
    plugin = _get(t, "plugin", where, (str,), "the common name of the plugin's certificate")
    nodes = _get(t, "nodes", where, (dict,), "a table array id = \"certificate name\"")
    if not nodes or not all(isinstance(v, str) for v in nodes.values()):
        raise ValueError(f"{where}.nodes = {nodes!r}: expected a table array id = "
                         "\"certificate common name\" (one per array)")
    return ZenohAccess(site=site, nodes=tuple(nodes.items()), plugin=plugin)


def _parse_zenoh(t: dict[str, Any], site: str = "", base: Path = Path("."),
                 where: str = "[zenoh]") -> ZenohSettings:
    _unknown(t, {"mode", "listen", "connect", "multicast_scouting", "allow_insecure_remote",
                 "tls", "access"}, where)
    mode = _get(t, "mode", where, (str,), f"one of {MODES}", "peer")
    tls = None if "tls" not in t else _parse_zenoh_tls(t["tls"], base)
    access = None if "access" not in t else _parse_zenoh_access(t["access"], site)
    try:
        return ZenohSettings(mode=mode, listen=_endpoints(t, "listen", where),
                             connect=_endpoints(t, "connect", where),
                             multicast_scouting=_get(t, "multicast_scouting", where, (bool,),
                                                     "true or false", False),
                             tls=tls, access=access,
                             allow_insecure_remote=_get(t, "allow_insecure_remote", where,
                                                        (bool,), "true or false", False))
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _preset(name: str, where: str) -> np.ndarray:
    if name not in ARRAY_PRESETS:
        raise ValueError(f"{where}.preset = {_short(name)}: expected one of "
                         f"{sorted(ARRAY_PRESETS)}")
    return np.array(ARRAY_PRESETS[name], dtype=np.float64)


_ARRAY_KEYS = {"id", "preset", "mic_positions", "fs", "full_scale_pa", "sample_format",
               "lat", "lon", "alt_amsl", "yaw_deg", "east_m", "north_m", "up_m",
               "reflector_z_m", "air_temp_c", "channels", "max_mics"}
_SITE_FRAME_KEYS = ("east_m", "north_m", "up_m")
_GEODETIC_KEYS = ("lat", "lon", "alt_amsl")
MAX_PLACEMENT_M = 100_000.0
"""|east_m|, |north_m|, |up_m| of an array placement, m (a site is metres to kilometres)."""


def _parse_placement(t: dict[str, Any], where: str, aid: str, site: Site
                     ) -> tuple[Site, ArrayPlacement, bool]:
    """(the array's Site, its placement in the site frame, whether a position was given)."""
    frame = [k for k in _SITE_FRAME_KEYS if k in t]
    geo = [k for k in _GEODETIC_KEYS if k in t]
    if frame and geo:
        raise ValueError(f"{where}: give the placement either as {'/'.join(_SITE_FRAME_KEYS)} "
                         f"or as {'/'.join(_GEODETIC_KEYS)}, not both (got {frame + geo})")
    own = {k: t[k] for k in (*_GEODETIC_KEYS, "yaw_deg") if k in t}
    if own:
        merged = {"name": site.name, "lat": site.lat, "lon": site.lon,
                  "alt_amsl": site.alt_amsl, "yaw_deg": site.yaw_deg} | own
        own_site = _parse_site(merged, where)
    else:
        own_site = site
    if frame:
        placement = ArrayPlacement(
            aid, *(_float(t, k, where, -MAX_PLACEMENT_M, MAX_PLACEMENT_M, 0.0)
                   for k in _SITE_FRAME_KEYS), yaw_deg=own_site.yaw_deg)
        s = array_site(site, placement)
        own_site = Site(name=site.name, lat=s.lat, lon=s.lon, alt_amsl=s.alt_amsl,
                        yaw_deg=placement.yaw_deg)
    elif geo:
        placement = placement_from_geodetic(aid, own_site.lat, own_site.lon, own_site.alt_amsl,
                                            own_site.yaw_deg, site.lat, site.lon, site.alt_amsl)
    else:
        placement = ArrayPlacement(aid, yaw_deg=own_site.yaw_deg)
    return own_site, placement, bool(frame or geo)


def _parse_array(t: Any, where: str, site: Site) -> ArrayConfig:
    if not isinstance(t, dict):
        raise ValueError(f"{where} must be a table, got {_short(t)}")
    _unknown(t, _ARRAY_KEYS, where)
    aid = _get(t, "id", where, (str,), "an array name without / * $ ? # or spaces")
    try:
        check_key_name("array", aid)
    except ValueError as exc:
        raise ValueError(f"{where}.id: {exc}") from None
    fs_v = _get(t, "fs", where, (int,), "a sample rate in Hz (integer, 1..1000000)", None)
    if fs_v is not None and not 1 <= fs_v <= 1_000_000:
        raise ValueError(f"{where}.fs = {_short(fs_v)}: expected a sample rate in Hz (1..1000000)")
    if "preset" in t and "mic_positions" in t:
        raise ValueError(f"{where}: give either preset or mic_positions, not both")
    max_mics = _get(t, "max_mics", where, (int,), f"an integer 3..{MAX_CHANNELS}",
                    DEFAULT_MAX_MICS)
    if not 3 <= max_mics <= MAX_CHANNELS:
        raise ValueError(f"{where}.max_mics = {_short(max_mics)}: expected an integer "
                         f"3..{MAX_CHANNELS} (the wire format's channel limit)")
    pos: np.ndarray | None = None
    if "preset" in t:
        pos = _preset(_get(t, "preset", where, (str,), "a preset name"), where)
    elif "mic_positions" in t:
        raw = _get(t, "mic_positions", where, (list,), "a list of [x, y, z] in metres")
        if len(raw) > max_mics:
            raise ValueError(f"{where}.mic_positions: {len(raw)} mics, at most max_mics = "
                             f"{max_mics} (default {DEFAULT_MAX_MICS}, limit {MAX_CHANNELS})")
        try:
            pos = np.array(raw, dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            raise ValueError(f"{where}.mic_positions: expected a list of [x, y, z] in metres"
                             ) from None
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 3 or not np.all(np.isfinite(pos)):
            raise ValueError(f"{where}.mic_positions: expected at least 3 finite [x, y, z] rows "
                             f"in metres, got shape {pos.shape}")
        if np.abs(pos).max() > MAX_MIC_COORD_M:
            raise ValueError(f"{where}.mic_positions: a coordinate of {np.abs(pos).max():.6g} m, "
                             f"expected |x|, |y|, |z| <= {MAX_MIC_COORD_M:g} m")
        if len(np.unique(pos, axis=0)) != len(pos):
            raise ValueError(f"{where}.mic_positions: two microphones share a position")
    if pos is not None and len(pos) > max_mics:  # a preset with more mics than the cap
        raise ValueError(f"{where}.preset: {len(pos)} mics, at most max_mics = {max_mics}")
    geometry = None
    if pos is not None:
        geometry = ArrayGeometry(pos, 48000 if fs_v is None else fs_v, aid)
        fs_v = geometry.fs
    fmt = _get(t, "sample_format", where, (str,), f"one of {sorted(SAMPLE_FORMATS)}", "int16")
    if fmt not in SAMPLE_FORMATS:
        raise ValueError(f"{where}.sample_format = {_short(fmt)}: expected one of "
                         f"{sorted(SAMPLE_FORMATS)}")
    site, placement, placed = _parse_placement(t, where, aid, site)
    reflector = None
    if ("reflector_z_m" in t) != ("air_temp_c" in t):
        raise ValueError(f"{where}: reflector_z_m and air_temp_c go together (the reflection "
                         "delay is read with the speed of sound)")
    if "reflector_z_m" in t:
        reflector = ReflectorSite(_float(t, "reflector_z_m", where, -100.0, -0.05),
                                  speed_of_sound(_float(t, "air_temp_c", where, -60.0, 60.0)))
    chans = _get(t, "channels", where, (list,), "a list of 0-based device channels", None)
    if chans is not None:
        if (not chans or len(chans) > max_mics
                or not all(isinstance(c, int) and not isinstance(c, bool)
                           and 0 <= c < MAX_CHANNELS for c in chans)
                or len(set(chans)) != len(chans)):
            raise ValueError(f"{where}.channels = {_short(chans)}: expected at most {max_mics} "
                             f"distinct 0-based device channels (0..{MAX_CHANNELS - 1}) like "
                             "[1, 2, 3, 4]")
        if geometry is not None and len(chans) != geometry.n_mics:
            raise ValueError(f"{where}.channels = {_short(chans)}: {len(chans)} channels for "
                             f"{geometry.n_mics} mics")
    return ArrayConfig(array_id=aid, geometry=geometry, fs=fs_v,
                       full_scale_pa=_float(t, "full_scale_pa", where, 1e-6, 1e9, 20.0),
                       sample_format=fmt, site=site, placement=placement, placed=placed,
                       reflector=reflector,
                       preset=t.get("preset"),
                       channels=None if chans is None else tuple(chans), max_mics=max_mics)


def _parse_models(t: dict[str, Any], where: str = "[models]") -> ModelsConfig:
    _unknown(t, {"localizer", "localizer_path", "policy", "actor_path", "step_rate_hz",
                 "sources"}, where)
    loc = _get(t, "localizer", where, (str,), f"one of {LOCALIZER_NAMES}", "classical")
    if loc not in LOCALIZER_NAMES:
        raise ValueError(f"{where}.localizer = {_short(loc)}: expected one of {LOCALIZER_NAMES}")
    lp = _get(t, "localizer_path", where, (str,), "a file path", None)
    ap = _get(t, "actor_path", where, (str,), "a file path", None)
    policy = _get(t, "policy", where, (str,), "a policy spec like \"fixed:0.5\" or \"adaptive\"",
                  "fixed:0.5")
    if not policy.strip():
        raise ValueError(f"{where}.policy = {_short(policy)}: expected a policy spec like "
                         "\"fixed:0.5\"")
    sources = _get(t, "sources", where, (str,), "\"single\" or \"multi\"", "single")
    if sources not in ("single", "multi"):
        raise ValueError(f"{where}.sources = {_short(sources)}: expected \"single\" or "
                         "\"multi\"")
    return ModelsConfig(localizer=loc, localizer_path=None if lp is None else Path(lp),
                        policy=policy, actor_path=None if ap is None else Path(ap),
                        step_rate_hz=_float(t, "step_rate_hz", where, 0.1, 100.0,
                                            STEP_RATE_HZ), sources=sources)


def _parse_ingest(t: dict[str, Any], where: str = "[ingest]") -> IngestLimits:
    _unknown(t, {"queue_mib", "hold_mib", "max_chunk_s", "max_jump_s"}, where)
    d = IngestLimits()
    return IngestLimits(queue_mib=_float(t, "queue_mib", where, 0.1, 4096.0, d.queue_mib),
                        hold_mib=_float(t, "hold_mib", where, 0.1, 4096.0, d.hold_mib),
                        max_chunk_s=_float(t, "max_chunk_s", where, 0.01, 10.0, d.max_chunk_s),
                        max_jump_s=_float(t, "max_jump_s", where, 0.1, 600.0, d.max_jump_s))


def _parse_fusion(t: dict[str, Any], n_placed: int, base: Path,
                  where: str = "[fusion]") -> FusionConfig:
    _unknown(t, {"enabled", "lag_s", "min_crossing_deg", "use_range", "sigma_u_scale",
                 "uncertainty_path"}, where)
    d = FusionConfig()
    up = _get(t, "uncertainty_path", where, (str,), "a file path (an uncertainty card)", None)
    if up is not None and not up:
        raise ValueError(f"{where}.uncertainty_path = {_short(up)}: expected a file path")
    return FusionConfig(
        enabled=_get(t, "enabled", where, (bool,), "true or false", n_placed >= 2),
        lag_s=_float(t, "lag_s", where, 0.0, 10.0, d.lag_s),
        min_crossing_deg=_float(t, "min_crossing_deg", where, 0.1, 89.9, d.min_crossing_deg),
        use_range=_get(t, "use_range", where, (bool,), "true or false", d.use_range),
        sigma_u_scale=(None if t.get("sigma_u_scale") is None
                       else _float(t, "sigma_u_scale", where, 0.01, 100.0, 1.0)),
        uncertainty_path=None if up is None else base / up)


def _parse_sbs(t: dict[str, Any], where: str = "[sbs]") -> SbsConfig:
    _unknown(t, {"enabled", "host", "port", "rate_hz", "max_clients"}, where)
    host = _get(t, "host", where, (str,), "an IPv4 address or host name like \"127.0.0.1\"",
                "127.0.0.1")
    if not host.strip():
        raise ValueError(f"{where}.host = {_short(host)}: expected an address like \"127.0.0.1\"")
    port = _get(t, "port", where, (int,), "a TCP port (integer, 0..65535)", 30003)
    if not 0 <= port <= 65535:
        raise ValueError(f"{where}.port = {_short(port)}: expected a TCP port (0..65535)")
    max_clients = _get(t, "max_clients", where, (int,), "an integer 1..1024", 32)
    if isinstance(max_clients, bool) or not 1 <= max_clients <= 1024:
        raise ValueError(f"{where}.max_clients = {_short(max_clients)}: expected an integer "
                         "1..1024")
    return SbsConfig(enabled=_get(t, "enabled", where, (bool,), "true or false", True),
                     host=host, port=int(port),
                     rate_hz=_float(t, "rate_hz", where, 0.01, 100.0, 2.0),
                     max_clients=int(max_clients))


def _parse_status(t: dict[str, Any], where: str = "[status]") -> StatusConfig:
    _unknown(t, {"enabled", "rate_hz", "bands"}, where)
    bands = _get(t, "bands", where, (int,), "an integer 8..128", 48)
    if isinstance(bands, bool) or not 8 <= bands <= 128:
        raise ValueError(f"{where}.bands = {_short(bands)}: expected an integer 8..128")
    return StatusConfig(enabled=_get(t, "enabled", where, (bool,), "true or false", True),
                        rate_hz=_float(t, "rate_hz", where, 0.1, 10.0, 1.0), bands=int(bands))


def _parse_view(t: dict[str, Any], where: str = "[view]") -> ViewConfig:
    _unknown(t, {"listen", "allow_remote"}, where)
    listen = _get(t, "listen", where, (str,), "\"host:port\" like \"127.0.0.1:8080\"",
                  "127.0.0.1:8080")
    host, _, port = listen.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{where}.listen = {_short(listen)}: expected \"host:port\" like "
                         "\"127.0.0.1:8080\"")
    return ViewConfig(listen=listen, allow_remote=_get(t, "allow_remote", where, (bool,),
                                                       "true or false", False))


def _parse_log_tracks_csv(t: dict[str, Any], where: str = "[log]") -> Path | None:
    """[log] tracks_csv (a path string) -> Path or None."""
    _unknown(t, {"tracks_csv"}, where)
    v = t.get("tracks_csv")
    if v is None:
        return None
    if not isinstance(v, str) or not v:
        raise ValueError(f"{where}.tracks_csv must be a file path string, got {_short(v)}")
    return Path(v)


def parse_config(doc: dict[str, Any], source: str = "") -> SiteConfig:
    """Validate a parsed site.toml document.

    Raises:
        ValueError: naming the key and the expected value (prefixed by `source`).
    """
    try:
        _unknown(doc, {"site", "zenoh", "arrays", "models", "mavlink", "cameras", "sbs", "log",
                       "ingest", "fusion", "status", "view"}, "site.toml")
        site = _parse_site(_table(doc, "site", True))
        zenoh = _parse_zenoh(_table(doc, "zenoh", False), site.name,
                             Path(source).parent if source else Path("."))
        raw_arrays = doc.get("arrays")
        if not isinstance(raw_arrays, list) or not raw_arrays:
            raise ValueError("[[arrays]]: expected at least one [[arrays]] table")
        arrays = tuple(_parse_array(a, f"[arrays][{i}]", site) for i, a in enumerate(raw_arrays))
        ids = [a.array_id for a in arrays]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"[[arrays]]: ids must be unique, repeated: {dup}")
        models = _parse_models(_table(doc, "models", False))
        bare = [i for i, a in enumerate(arrays) if a.reflector is None]
        if models.localizer == REFLECTION_LOCALIZER and bare:
            raise ValueError(f"[models].localizer = {REFLECTION_LOCALIZER!r} needs "
                             f"reflector_z_m + air_temp_c in every [[arrays]] table; "
                             f"[arrays][{bare[0]}] ({arrays[bare[0]].array_id!r}) has none "
                             "(`cuas survey` finds them; or use \"classical\")")
        mav = parse_mavlink_config(doc["mavlink"]) if "mavlink" in doc else None
        cams = parse_cameras(doc["cameras"]) if "cameras" in doc else ()
        sbs = _parse_sbs(_table(doc, "sbs", True)) if "sbs" in doc else None
        tracks_csv = _parse_log_tracks_csv(_table(doc, "log", False))
        ingest = _parse_ingest(_table(doc, "ingest", False))
        fusion = _parse_fusion(_table(doc, "fusion", False), sum(a.placed for a in arrays),
                               Path(source).parent if source else Path("."))
        status = _parse_status(_table(doc, "status", False))
        view = _parse_view(_table(doc, "view", False))
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}" if source else str(exc)) from None
    cfg = SiteConfig(site=site, zenoh=zenoh, arrays=arrays, models=models, mavlink=mav,
                     cameras=cams, sbs=sbs, source=source, tracks_csv=tracks_csv,
                     ingest=ingest, fusion=fusion, status=status, view=view)
    try:
        check_site_security(cfg)  # app.exposure: unauthenticated listeners, [zenoh.access]
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}" if source else str(exc)) from None
    return cfg


def load_config(path: str | Path) -> SiteConfig:
    """Read and validate a site.toml file.

    Raises:
        FileNotFoundError: no such file. ValueError: invalid TOML (also: larger than
        MAX_CONFIG_BYTES, or nested deeper than the parser's recursion allows) or a bad key
        (named), always one line.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: config file not found (write one with `cuas config "
                                "example > site.toml`)")
    size = p.stat().st_size
    if size > MAX_CONFIG_BYTES:
        raise ValueError(f"{p}: {size} bytes, a site.toml may have at most {MAX_CONFIG_BYTES}")
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not valid TOML ({exc})") from None
    except RecursionError:  # tomllib recurses per nesting level of arrays/inline tables
        raise ValueError(f"{p}: not valid TOML (a value nested too deeply)") from None
    return parse_config(doc, str(p))


EXAMPLE_TOML = """\
# site.toml - configuration of the acoustic counter-UAV cueing plugin (`cuas run`).
# Works as is on one machine: everything binds 127.0.0.1 and multicast scouting is off.
# Try it:  cuas sim --duration 30 --out sessions/quick         (a session of array rig1)
#          cuas run --config site.toml                         (terminal 1)
#          cuas publish sessions/quick --config site.toml      (terminal 2)

[site]
name = "lab"              # key-expression name: cuas/lab/...
lat = 47.3977             # deg WGS84 of the array reference point
lon = 8.5456
alt_amsl = 488.0          # m above mean sea level
yaw_deg = 0.0             # compass bearing of the array frame's +y axis (0 = ENU)

[zenoh]
mode = "peer"
# Where `cuas run` / `cuas record` listen. Mic nodes (`cuas publish`) connect here.
# 127.0.0.1 keeps everything on this machine. Across a network use mutual TLS: tls/
# endpoints and the [zenoh.tls] + [zenoh.access] tables below (docs/live.md, Security).
listen = ["tcp/127.0.0.1:7447"]
connect = []              # e.g. ["tls/192.168.1.20:7447"] for mic nodes that listen
multicast_scouting = false  # true answers scouts on every interface (refused unless allowed)
allow_insecure_remote = false  # true accepts listeners off loopback without TLS: zenoh
                          # tcp/, multicast scouting, [sbs] and [mavlink] udpin/tcpin
# Mutual TLS (make the files with `cuas certs init --out certs` and
# `cuas certs node plugin --out certs --san 192.168.1.10`); then every endpoint is tls/...:
# [zenoh.tls]
# root_ca_certificate = "certs/ca.pem"   # paths relative to this file's directory
# certificate = "certs/plugin.pem"       # this machine's certificate (a mic node: its own)
# private_key = "certs/plugin.key"
# Access control by certificate name (needs [zenoh.tls]): only the node named for an
# array may publish it, only the plugin may put cuas/<site>/tracks/**:
# [zenoh.access]
# plugin = "plugin"
# nodes = { rig1 = "node-rig1" }         # array id = its mic node's certificate name

[[arrays]]
id = "rig1"               # cuas/lab/array/rig1/{audio,info,alive}; `cuas sim` names its array
                          # rig1 too (--array-id); with one array `cuas publish` needs no --array
preset = "mmaud-rig"      # or mic_positions = [[x, y, z], ...] in metres (array frame);
                          # omit both to take the geometry from the node's `info` reply
fs = 48000                # Hz; chunks at another rate are rejected
full_scale_pa = 20.0      # pascals at digital full scale
sample_format = "int16"   # what `cuas record` writes and `cuas publish` sends
# lat/lon/alt_amsl/yaw_deg here place this array apart from [site]; or east_m/north_m/up_m
# (m from the [site] origin, ENU) and yaw_deg. With two or more placed arrays `cuas run`
# fuses them into one track per drone ([fusion] below, docs/site.md)
# reflector_z_m = -1.5    # the roof/ground 1.5 m below the array (`cuas survey` finds it)
# air_temp_c = 30.0       # (both or neither; used by localizer = "classical+refl" only)

[models]
localizer = "classical"   # range from the level; "classical+refl": range from the ground
                          # reflection too (needs reflector_z_m + air_temp_c above);
                          # "onnx": the learned model (models/artifacts/localizer.onnx)
policy = "fixed:0.5"      # or "adaptive" (ONNX actor), "heuristic", "grid:0.5"
step_rate_hz = 10.0
# sources = "multi"       # several drones: each array also reports the further bearings
                          # of its multi-source front-end (default "single": one per step)

# MAVLink output to a GCS (QGroundControl / Mission Planner listen on UDP 14550).
# Remove this table to run without MAVLink (tracks still go to zenoh and the log).
[mavlink]
url = "udpout:127.0.0.1:14550"
source_system = 200
source_component = 191

# SBS-1 (BaseStation) feed: QGroundControl shows the targets with no vehicle connected
# (Application Settings -> ADSB Server: host 127.0.0.1, port 30003). MSG,1/3/4 lines per
# confirmed track, altitude in feet AMSL. Listens on 127.0.0.1 only unless host says otherwise.
[sbs]
enabled = false           # true: serve the feed while `cuas run` runs
host = "127.0.0.1"
port = 30003
rate_hz = 2.0             # MSG,3 + MSG,4 per confirmed track per second
max_clients = 32          # clients served at once; more are refused (counted)

# What the zenoh source takes per array (optional; these are the defaults). Chunks past a
# bound are dropped before they are copied and counted (see docs/live.md, Security).
# [ingest]
# queue_mib = 8.0         # per-array queue, MiB of payload
# hold_mib = 4.0          # payloads held while the array's geometry is unknown, MiB
# max_chunk_s = 1.0       # longest chunk taken, s
# max_jump_s = 3.0        # a forward jump beyond this starts a new stream, s

# Site fusion (optional; enabled by default when two or more [[arrays]] give a placement).
# [fusion]
# enabled = true
# lag_s = 0.5             # how late an array's measurement may arrive and still count, s
# min_crossing_deg = 10.0 # a track is born from two bearings crossing at least this much
# use_range = false       # fuse the localizers' ranges too (default: only with one array)
# sigma_u_scale = 0.6     # the bearings' sigma scale (default: chosen per localizer)

# The runners' status topic (cuas/<site>/array/<array>/status: counters, level, cues,
# W and alpha, a few spectrogram columns) and the operator's page `cuas view` (docs/view.md).
# [status]
# enabled = true
# rate_hz = 1.0           # messages per array per second
# bands = 48              # spectrogram bands per column
# [view]
# listen = "127.0.0.1:8080"  # off loopback needs allow_remote = true (no authentication)
# allow_remote = false

# Pan-tilt cameras to cue (optional, repeatable).
# [[cameras]]
# name = "ptz1"
# lat = 47.3978
# lon = 8.5457
# alt_amsl = 490.0
"""
