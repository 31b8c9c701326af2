"""The live site: edge nodes report every array step, a fusion node makes one track per drone.

With [fusion] enabled (two or more placed [[arrays]]: gcs_plugin.app.config.FusionConfig)
`cuas run` has three roles:

- `edge`: the arrays' pipelines (gcs_plugin.app.live.ArrayRunner); each step becomes a
  `StepReport` (its site-frame `Measurement`s by gcs_plugin.loop.measurement
  .measurements_from_step: the dominant bearing, plus one bearing-only measurement per
  further source when [models] sources = "multi"; or a tick when it did not localize) put
  on `cuas/<site>/array/<array>/measurements` (`EdgeReporter`). No cue sinks.
- `fusion`: subscribes to the measurements of the configured arrays (`FusionSubscriber`);
  reports of other arrays, and payloads that do not decode (gcs_plugin.loop
  .measurement_wire), are dropped and counted, as adapters.zenoh_source does for audio;
  the rest go to the one `SiteFusion` (gcs_plugin.loop.site_fusion), whose fused tracks go
  to the cue sinks (MAVLink, SBS-1: one target per drone) and on
  `cuas/<site>/tracks/fused-<id>` (`FusedTrackPublisher`).
- `all`: both in one process; the edge's reports go to the same `FusionNode` in process (and
  on zenoh too).

Fused tracks are in the site frame (ENU m at [site] lat/lon/alt_amsl); the sinks know them
as the array FUSED_ARRAY_ID, whose Site is [site] with yaw 0 (`fused_site`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

import zenoh

from adapters.clock import Utc
from adapters.logs import log_event
from adapters.placement import ArrayPlacement
from adapters.session import Site
from adapters.zenoh_keys import arrays_prefix, measurements_key, tracks_key
from gcs_plugin.acoustic.uncertainty import UncertaintyModel, load_uncertainty
from gcs_plugin.app.config import SiteConfig
from gcs_plugin.artifacts import UNCERTAINTY_JSON
from gcs_plugin.cues.cue_sink import CueSink
from gcs_plugin.loop.fusion import FusionStep
from gcs_plugin.loop.measurement import measurements_from_step
from gcs_plugin.loop.measurement_wire import (
    REASONS,
    ReportError,
    StepReport,
    decode_report,
    encode_report,
)
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.loop.site_fusion import SiteFusion
from gcs_plugin.types import Track, TrackStatus

__all__ = ["FUSED_ARRAY_ID", "ROLES", "EdgeReporter", "FusedTrackPublisher", "FusionNode",
           "FusionSubscriber", "NoCueSink", "fused_site", "fused_track_message",
           "site_card", "site_range_used", "site_uncertainty"]

_log = logging.getLogger("cuas.site")

ROLES = ("all", "edge", "fusion")
FUSED_ARRAY_ID = "fused"
"""The name the cue sinks and the track keys give the fused tracks (`fused-<id>`); no
[[arrays]] id may be this while fusion is on."""
MAX_UNKNOWN_IDS = 16
"""Distinct unknown array ids remembered for the counters (the count itself is exact)."""


def fused_site(cfg: SiteConfig) -> Site:
    """The frame of the fused tracks as a Site: [site]'s position, yaw 0 (ENU)."""
    return replace(cfg.site, yaw_deg=0.0)


def site_card(cfg: SiteConfig) -> UncertaintyModel:
    """The localizer's uncertainty card ([fusion] uncertainty_path, else the shipped one)."""
    path = cfg.fusion.uncertainty_path or UNCERTAINTY_JSON
    return load_uncertainty(cfg.models.localizer, path)


def site_uncertainty(cfg: SiteConfig) -> UncertaintyModel:
    """The uncertainty model this site's measurements carry: the card with the site's
    sigma_u scale (FusionOptions.site_uncertainty, as `cuas replay SITE` applies it)."""
    return cfg.fusion.options().site_uncertainty(site_card(cfg))


def site_range_used(cfg: SiteConfig) -> bool:
    """Whether this site's measurements carry the localizers' ranges (FusionOptions'
    rule on the configured arrays: bearings only with two or more)."""
    return cfg.fusion.options().range_used(len(cfg.arrays))


def check_fusion_site(cfg: SiteConfig) -> None:
    """ValueError when the site cannot be fused (an array named FUSED_ARRAY_ID)."""
    if any(a.array_id == FUSED_ARRAY_ID for a in cfg.arrays):
        raise ValueError(f"{cfg.source}: [[arrays]] id {FUSED_ARRAY_ID!r} is the name of the "
                         "fused tracks: rename the array (or set [fusion] enabled = false)")


class NoCueSink(CueSink):
    """Takes tracks and sends nothing (an edge's arrays, whose cues the fusion node makes)."""

    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
        return


def fused_track_message(site: str, track: Track, quality: str | None) -> dict[str, Any]:
    """The JSON-ready message of one fused track: the fields of a per-array track message
    (gcs_plugin.cues.track_publisher, so `track_from_message` reads it) that a fused track
    has, `array` = FUSED_ARRAY_ID, t_k = the track's time, and `quality` (how it was born:
    gcs_plugin.loop.fusion QUALITY_*)."""
    utc = track.require_utc()
    fin = bool(all(map(_finite, track.x)))
    return {"site": site, "array": FUSED_ARRAY_ID, "track_id": int(track.track_id),
            "key": tracks_key(site, f"{FUSED_ARRAY_ID}-{track.track_id}"),
            "t_k": float(track.t), "t": float(track.t),
            "x": [float(v) for v in track.x] if fin else None,
            "P": track.P.tolist() if fin and bool(all(map(_finite, track.P.ravel())))
            else None,
            "status": track.status.value,
            "xi": _num(track.xi), "xi_bar": _num(track.xi_bar),
            "quality": quality, "utc_k_ns": utc.ns, "utc_ns": utc.ns,
            "wall_time_ns": time.time_ns()}


def _finite(v: float) -> bool:
    return bool(v == v and abs(v) != float("inf"))


def _num(v: float) -> float | None:
    return float(v) if _finite(v) else None


class FusedTrackPublisher:
    """Puts fused track messages on `cuas/<site>/tracks/fused-<id>` (one publisher per key)."""

    def __init__(self, session: zenoh.Session, site: str) -> None:
        self._session = session
        self.site = site
        self._pubs: dict[str, Any] = {}

    def publish(self, track: Track, quality: str | None) -> dict[str, Any]:
        msg = fused_track_message(self.site, track, quality)
        pub = self._pubs.get(msg["key"])
        if pub is None:
            pub = self._pubs[msg["key"]] = self._session.declare_publisher(msg["key"],
                                                                           express=True)
        pub.put(json.dumps(msg, allow_nan=False))
        if track.status == TrackStatus.DELETED:  # the track's last message
            with contextlib.suppress(zenoh.ZError):
                self._pubs.pop(msg["key"]).undeclare()
        return msg

    def close(self) -> None:
        for p in self._pubs.values():
            with contextlib.suppress(zenoh.ZError):
                p.undeclare()
        self._pubs.clear()


class FusionNode:
    """The one SiteFusion of a site, fed with StepReports, its scans sent to the sinks.

    Thread-safe: reports may come from several array threads or zenoh callbacks.

    Args:
        cfg: the site (its placements for the fused arrays, [fusion], the models).
        sink: the cue sinks (the fused tracks under FUSED_ARRAY_ID).
        publisher: where the fused track messages go (None: nowhere).
        array_ids: the arrays fused (default every configured one).
        utc_clock: "now" for the sinks (default the system clock).
        on_scan: optional callback per released scan (tests).
    """

    def __init__(self, cfg: SiteConfig, sink: CueSink,
                 publisher: FusedTrackPublisher | None = None,
                 array_ids: list[str] | None = None,
                 utc_clock: Callable[[], Utc] = Utc.now,
                 on_scan: Callable[[FusionStep], None] | None = None) -> None:
        check_fusion_site(cfg)
        ids = array_ids or [a.array_id for a in cfg.arrays]
        placements: Mapping[str, ArrayPlacement] = {i: cfg.array(i).placement for i in ids}
        # the range rule on the whole site, as its edges apply it (a node may fuse a subset)
        opts = dataclasses.replace(cfg.fusion.options(), use_range=site_range_used(cfg))
        self.fusion = SiteFusion.from_options(placements, site_card(cfg), opts,
                                              step_s=1.0 / cfg.models.step_rate_hz)
        self.sink = sink
        self.publisher = publisher
        self._utc_clock = utc_clock
        self._on_scan = on_scan
        self._lock = threading.Lock()
        self._simulated: dict[str, bool] = {}
        self._told: bool | None = None
        self.counters: dict[str, int] = {"measurements_in": 0, "extra_measurements_in": 0,
                                         "ticks_in": 0, "scans": 0, "fused_published": 0}
        self._track_ids: set[int] = set()
        self._confirmed_ids: set[int] = set()

    def on_report(self, report: StepReport) -> None:
        """Feed one report (its array must be one of the fused arrays)."""
        with self._lock:
            if report.simulated is not None:
                self._simulated[report.array_id] = report.simulated
                sim = any(self._simulated.values())
                if sim != self._told:
                    self._told = sim
                    self.sink.on_stream(FUSED_ARRAY_ID, sim)
            if report.measurement is not None:
                self.counters["measurements_in"] += 1
                self.counters["extra_measurements_in"] += len(report.extra)
                # the dominant bearing and the further sources, held together (none late)
                scans = self.fusion.push_measurements(report.measurements)
            else:
                self.counters["ticks_in"] += 1
                scans = self.fusion.tick(report.array_id, report.utc)
            self._emit(scans)

    def knows(self, array_id: str) -> bool:
        return array_id in self.fusion.placements

    def flush(self) -> None:
        """End of stream: release every held scan."""
        with self._lock:
            self._emit(self.fusion.flush())

    def _emit(self, scans: list[FusionStep]) -> None:
        for scan in scans:
            self.counters["scans"] += 1
            for tr in scan.tracks:
                self._track_ids.add(tr.track_id)
                if tr.status == TrackStatus.CONFIRMED:
                    self._confirmed_ids.add(tr.track_id)
                if self.publisher is not None:
                    self.publisher.publish(tr, self.fusion.tracker.quality(tr.track_id))
                    self.counters["fused_published"] += 1
                self.sink.on_track(FUSED_ARRAY_ID, tr, self._utc_clock())
            if self._on_scan is not None:
                self._on_scan(scan)

    def stats(self) -> dict[str, Any]:
        """The fusion counters of the final JSON line."""
        with self._lock:
            return dict(self.counters) | {
                "arrays": list(self.fusion.arrays), "late_dropped": self.fusion.dropped_late,
                "tracks": len(self._track_ids), "confirmed_tracks": len(self._confirmed_ids),
                "live_tracks": len(self.fusion.tracker.tracks_at(Utc.now()))}


class EdgeReporter:
    """An edge's step publisher (ArrayRunner's `publisher`): every step as a StepReport on
    its array's measurements key, and to an in-process FusionNode when given (`--role all`).

    Args:
        session: zenoh session (caller owns it), or None (no zenoh output).
        cfg: the site (placements, [fusion] use_range, the localizer's uncertainty).
        node: the in-process fusion node, or None (`--role edge`).
        simulated: array id -> whether its stream is simulated (None: not known yet).
    """

    def __init__(self, session: zenoh.Session | None, cfg: SiteConfig,
                 node: FusionNode | None = None,
                 simulated: Callable[[str], bool | None] | None = None) -> None:
        self._session = session
        self.site = cfg.site.name
        self.placements = cfg.placements
        self.uncertainty = site_uncertainty(cfg)
        self.use_range = site_range_used(cfg)
        self.node = node
        self._simulated = simulated
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.sent = 0

    def report(self, array_id: str, step: StepResult) -> StepReport:
        """The StepReport of one step of `array_id`: its dominant measurement and one per
        further source the pipeline found (StepResult.sources; none without the multi-source
        front-end)."""
        ms = measurements_from_step(step, self.placements[array_id], self.uncertainty,
                                    use_range=self.use_range)
        sim = self._simulated(array_id) if self._simulated is not None else None
        return StepReport(array_id, step.t_k, step.utc_k, ms[0] if ms else None, sim,
                          tuple(ms[1:]))

    def publish(self, array_id: str, step: StepResult) -> dict[str, Any]:
        """Report one step (zenoh and/or the in-process node); returns the report as a dict."""
        rep = self.report(array_id, step)
        payload = encode_report(rep)
        if self._session is not None:
            key = measurements_key(self.site, array_id)
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._pubs[key] = self._session.declare_publisher(key, express=True)
            pub.put(payload)
            self.sent += 1
        if self.node is not None:
            self.node.on_report(rep)
        return json.loads(payload)

    def close(self) -> None:
        with self._lock:
            for p in self._pubs.values():
                with contextlib.suppress(zenoh.ZError):
                    p.undeclare()
            self._pubs.clear()


class FusionSubscriber:
    """`--role fusion`: the measurements of every array of the site, decoded into a FusionNode.

    A report from an array the node does not fuse is refused and counted (`unknown_array`,
    with up to MAX_UNKNOWN_IDS of the ids); one that does not decode is counted by its
    ReportError reason (`rejected`).
    """

    def __init__(self, session: zenoh.Session, site: str, node: FusionNode) -> None:
        self.node = node
        self._prefix = arrays_prefix(site)
        self._lock = threading.Lock()
        self.rejected = dict.fromkeys(REASONS, 0)
        self.unknown_array = 0
        self.unknown_ids: set[str] = set()
        self.received = 0
        self._sub = session.declare_subscriber(measurements_key(site, "*"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        aid = key[len(self._prefix):].split("/", 1)[0] if key.startswith(self._prefix) else ""
        with self._lock:
            self.received += 1
            if not self.node.knows(aid):
                self.unknown_array += 1
                if len(self.unknown_ids) < MAX_UNKNOWN_IDS:
                    self.unknown_ids.add(aid)
                return
        try:
            report = decode_report(sample.payload.to_bytes(), aid)
        except ReportError as exc:
            with self._lock:
                self.rejected[exc.reason] += 1
            log_event(_log, "report_rejected", logging.DEBUG, array=aid, reason=exc.reason,
                      error=str(exc))
            return
        self.node.on_report(report)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"received": self.received, "rejected": dict(self.rejected),
                    "unknown_array": self.unknown_array,
                    "unknown_array_ids": sorted(self.unknown_ids)}

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()
