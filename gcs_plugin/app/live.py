"""`cuas run --config site.toml [--duration S]`: the live plugin.

One closed loop (gcs_plugin.loop.pipeline.Pipeline) per configured array, fed by
adapters.zenoh_source on that array's own worker thread. A step starts as
soon as its probe's samples have arrived and localizes as soon as the samples
up to t_k + W_k/2 have (the pipeline runs every step a chunk completes); a
window with missing samples is not localized (the tracker coasts) and is
counted. Every step's track goes out as JSON on `cuas/<site>/tracks/<array>-<id>`
(gcs_plugin.cues.track_publisher) and to the cue sinks: a LoggingCueSink, plus
MavlinkCueSink when [mavlink] is configured.

Added latency, per step: from the moment the last chunk the step needed became
available (its arrival, or later if it waited for a reordered predecessor) to
the moment its track message was put on zenoh.

Time: each array's pipeline takes its stream's UTC clock from the chunks'
capture_time_ns (the first chunk of a stream, again after a stream reset), so
every step and track carries its UTC; the sinks get now = `Utc.now()` (the
system clock), so an ADSB_VEHICLE's tslc = floor(now - track UTC) is the real
age of the estimate (0 or 1 s), and the gimbal leads by the real latency.

Simulated input: when an array's mic node says in its `info` reply that its
audio is simulated, the sinks are told (`CueSink.on_stream`) and mark its
targets (ADSB_FLAGS_SIMULATED, SBS-1 callsign SIM####); [mavlink] simulated =
true forces it for every array.

`--tracks-csv PATH` (or [log] tracks_csv in site.toml) writes every step as a
row of the same tracks.csv a replay writes (gcs_plugin.cues.tracks_csv; truth
columns empty), flushed per row; with several arrays, one file per array,
PATH with `-<array>` before its suffix.

A site of several placed arrays ([fusion] enabled: gcs_plugin.app.config.FusionConfig) is
fused instead (gcs_plugin.app.site_live): every array's steps go out as measurements on
`cuas/<site>/array/<array>/measurements` and one SiteFusion makes one track per drone,
on `cuas/<site>/tracks/fused-<id>` and to the sinks; `--role edge` runs only the arrays
(no cue sinks), `--role fusion` only the fusion of the measurements it receives, `--role
all` (the default) both. The stop line then has a "fusion" object (measurements_in,
ticks_in, late_dropped, scans, tracks, confirmed_tracks, and the fusion node's received /
rejected / unknown_array counts).

Status: every array's counters, level, newest cues, W and alpha, track status, latency and a
few spectrogram columns go out at [status] rate_hz on `cuas/<site>/array/<array>/status`
(gcs_plugin.app.status; [status] enabled = false: none), for `cuas view`.

On SIGINT/SIGTERM or after `--duration`, the runner stops cleanly and prints
ONE JSON line with every counter (per array and totals, and "cues": what the
sinks sent: MAVLink messages by type, signing rejections, gimbal refusals, SBS-1
clients and lines) on stdout. Logs are
`key=value` lines on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from adapters.clock import Utc
from adapters.logs import log_event
from adapters.types import ArrayGeometry, AudioChunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_keys import worker_key
from adapters.zenoh_source import Delivery, SourceArray, ZenohSource
from gcs_plugin.acoustic.reflection_ranging import ReflectorSite
from gcs_plugin.app.config import ArrayConfig, ModelsConfig, SiteConfig, load_config
from gcs_plugin.app.signals import stop_on_signals
from gcs_plugin.app.site_live import (
    FUSED_ARRAY_ID,
    ROLES,
    EdgeReporter,
    FusedTrackPublisher,
    FusionNode,
    FusionSubscriber,
    NoCueSink,
    check_fusion_site,
    fused_site,
)
from gcs_plugin.app.status import ArrayStatus, StatusPublisher
from gcs_plugin.cues.cue_select import CueSelection, CueSelectSubscriber
from gcs_plugin.cues.cue_sink import CueSink, LoggingCueSink, MultiCueSink
from gcs_plugin.cues.mavlink.config import MavlinkConfig
from gcs_plugin.cues.mavlink.link import Transport
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.sbs import SbsCueSink
from gcs_plugin.cues.target_ids import TargetIdentities
from gcs_plugin.cues.track_publisher import TrackListener, TrackPublisher, track_from_message
from gcs_plugin.cues.tracks_csv import TracksCsvWriter
from gcs_plugin.loop.latency_stats import LatencyHistogram
from gcs_plugin.loop.pipeline import Pipeline, StepResult, make_pipeline
from gcs_plugin.loop.policies import PolicyContext
from gcs_plugin.types import Track, TrackStatus

_log = logging.getLogger("cuas.live")

ARRAYS_PER_PROCESS = 8
"""`--workers auto`: arrays one runner process takes before the arrays are spread over
worker processes (one GIL: 16 arrays in one process fell behind real time on the 2-core
machine, 4 did not; docs/performance.md)."""


def default_workers(n_arrays: int, fused: bool, cores: int | None = None) -> int:
    """`--workers auto`: 1 for a fused site (its arrays run as --role edge processes) or up to
    ARRAYS_PER_PROCESS arrays; else ceil(n / ARRAYS_PER_PROCESS) processes, at most one per
    core this process may run on (`os.sched_getaffinity`) and one per array."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
            else (os.cpu_count() or 1)
    if fused or n_arrays <= ARRAYS_PER_PROCESS:
        return 1
    return max(1, min(int(cores), n_arrays, -(-n_arrays // ARRAYS_PER_PROCESS)))


def balance_arrays(arrays: list[ArrayConfig], k: int) -> list[list[ArrayConfig]]:
    """Deal arrays over k workers by their loop cost, the pair count M (M - 1) / 2 (a
    geometry the mic node announces later counts as 4 mics): largest first, each to the
    least loaded worker (ties: the lower index), so equal arrays go round-robin."""
    if k < 1:
        raise ValueError(f"need at least one worker, got {k}")
    load = [0] * k
    out: list[list[ArrayConfig]] = [[] for _ in range(k)]

    def cost(a: ArrayConfig) -> int:
        m = a.geometry.n_mics if a.geometry is not None else 4
        return m * (m - 1) // 2

    for a in sorted(arrays, key=cost, reverse=True):  # stable: config order among equals
        w = load.index(min(load))
        out[w].append(a)
        load[w] += cost(a)
    return out


def workers_arg(text: str) -> int | str:
    """argparse type of --workers: a positive int or 'auto'."""
    if text == "auto":
        return text
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of processes or 'auto', "
                                         f"got {text!r}") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"expected a positive number of processes, got {k}")
    return k


STOP_DRAIN_S = 2.0
"""On stop, the arrays' workers first process the chunks already queued, for at most this
long (s; ZenohSource.close drain_s); what is still queued after it is counted
unprocessed_at_stop."""

MAX_GAP_S = 3.0
"""A forward jump longer than this is a new stream (the source's max_jump_s, counted `jumps`):
the loop resets once instead of coasting through it one step per 0.1 s; shorter gaps coast."""


def build_pipeline(geometry: ArrayGeometry, models: ModelsConfig, full_scale_pa: float,
                   clock: Callable[[], float] = time.perf_counter,
                   reflector: ReflectorSite | None = None) -> Pipeline:
    """The loop of one array from the [models] table, built as `cuas replay` builds it
    (`reflector`: the array's reflecting plane, used by `classical+refl` only; `classical`
    and `onnx` never use it, and parse_config refuses `classical+refl` for an array
    without one)."""
    return make_pipeline(geometry, models.localizer_spec(reflector), models.policy,
                         full_scale_pa=full_scale_pa,
                         policy_context=PolicyContext(policy_model=models.actor_path),
                         step_rate_hz=models.step_rate_hz, clock=clock,
                         sources=models.sources)


class LockedSink(CueSink):
    """Serialises calls into a sink shared by several array threads."""

    def __init__(self, sink: CueSink) -> None:
        self._sink = sink
        self._lock = threading.Lock()

    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
        with self._lock:
            self._sink.on_track(array_id, track, now)

    def tick(self, now: Utc) -> None:
        with self._lock:
            self._sink.tick(now)

    def on_stream(self, array_id: str, simulated: bool) -> None:
        with self._lock:
            self._sink.on_stream(array_id, simulated)

    def select(self, choice: CueSelection | None) -> None:
        with self._lock:
            self._sink.select(choice)

    def counters(self) -> dict[str, Any]:
        with self._lock:
            return self._sink.counters()

    def close(self) -> None:
        with self._lock:
            self._sink.close()


@dataclass
class ArrayCounters:
    """Runner counters of one array (mutated by its worker thread only).

    latency: added latency of the steps (last needed chunk available -> track published),
        a fixed-size histogram (gcs_plugin.loop.latency_stats).
    overhead: the part of it that is not the step's compute L_i (queueing, decode, publish).
    """

    steps: int = 0
    localized: int = 0
    gap_steps: int = 0
    confirmed_steps: int = 0
    published: int = 0
    pipeline_errors: int = 0
    stream_resets: int = 0
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    overhead: LatencyHistogram = field(default_factory=LatencyHistogram)

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: v for k, v in self.__dict__.items()
                             if k not in ("latency", "overhead")}
        d["latency_ms"] = self.latency.summary_ms()
        d["overhead_ms"] = self.overhead.summary_ms()
        return d


def merged(hists: list[LatencyHistogram]) -> LatencyHistogram:
    """One histogram of several."""
    out = LatencyHistogram()
    for h in hists:
        out.merge(h)
    return out


class ArrayRunner:
    """Feeds one array's deliveries into its pipeline and publishes every step.

    Args:
        config: the array's configuration. models: the loop's models.
        publisher: where track messages go. sink: cue sink (thread-safe).
        clock: the source's clock (s), for the added latency.
        on_step: optional callback(array_id, step, message) after publication (tests).
        tracks_csv: write every step to this tracks.csv (None: no file).
        utc_clock: "now" for the sinks (default the system clock).
        max_gap_s: a gap longer than this resets the loop ([ingest] max_jump_s).
    """

    def __init__(self, config: ArrayConfig, models: ModelsConfig, publisher: TrackPublisher,
                 sink: CueSink, clock: Callable[[], float] = time.perf_counter,
                 on_step: Callable[[str, StepResult, dict[str, Any]], None] | None = None,
                 tracks_csv: Path | None = None,
                 utc_clock: Callable[[], Utc] = Utc.now, max_gap_s: float = MAX_GAP_S) -> None:
        self.max_gap_s = float(max_gap_s)
        self.config = config
        self.models = models
        self.publisher = publisher
        self.sink = sink
        self.clock = clock
        self.on_step = on_step
        self.pipeline: Pipeline | None = None
        if config.geometry is not None:
            self.pipeline = self._build(config.geometry)
        self.counters = ArrayCounters()
        self._fed = False
        self._utc_clock = utc_clock
        self._simulated: bool | None = None
        self.tracks_csv = TracksCsvWriter(tracks_csv, flush_each_row=True) \
            if tracks_csv is not None else None
        self.status: ArrayStatus | None = None
        """What the status topic reports of this array (LiveRunner sets it; None: off)."""

    def set_simulated(self, simulated: bool | None) -> None:
        """The stream's `info` said whether it is simulated: tell the sink when it changes."""
        if simulated is not None and simulated != self._simulated:
            self._simulated = simulated
            self.sink.on_stream(self.config.array_id, simulated)
            log_event(_log, "stream_info", array=self.config.array_id, simulated=simulated)

    def close(self) -> None:
        """Close the tracks.csv. Idempotent."""
        if self.tracks_csv is not None:
            self.tracks_csv.close()

    def _build(self, geometry: ArrayGeometry) -> Pipeline:
        """Build the loop, after warming a throw-away copy up on W_max of silence (so the
        first live steps do not pay for first-call costs)."""
        warm = build_pipeline(geometry, self.models, self.config.full_scale_pa,
                              reflector=self.config.reflector)
        n = int(warm.w_max * geometry.fs) + warm.n_probe
        warm.push(AudioChunk(geometry.array_id, 0, 0, 0, geometry.fs,
                             np.zeros((geometry.n_mics, n), dtype=np.float32)))
        return build_pipeline(geometry, self.models, self.config.full_scale_pa,
                              reflector=self.config.reflector)

    def on_delivery(self, geometry: ArrayGeometry, d: Delivery) -> None:
        """Source handler: push the chunk, publish what it completed."""
        aid = self.config.array_id
        if self.pipeline is None:
            self.pipeline = self._build(geometry)
        elif self._fed and (d.new_stream or d.gap_frames > self.max_gap_s * geometry.fs):
            self.pipeline.reset()
            self.counters.stream_resets += 1
            log_event(_log, "stream_reset", array=aid, first_sample=d.chunk.first_sample,
                      gap_frames=d.gap_frames)
        self._fed = True
        if self.status is not None:
            self.status.on_chunk(d.chunk)
        try:
            steps = self.pipeline.push(d.chunk)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self.counters.pipeline_errors += 1
            log_event(_log, "pipeline_error", logging.ERROR, array=aid,
                      first_sample=d.chunk.first_sample, error=str(exc))
            self.pipeline.reset()
            return
        for s in steps:
            msg = self.publisher.publish(aid, s)
            lat = self.clock() - d.available_s
            self.counters.latency.add(lat)
            self.counters.overhead.add(max(lat - s.estimate.L_i, 0.0))
            self.counters.published += 1
            self.counters.steps += 1
            self.counters.localized += int(s.localized)
            self.counters.gap_steps += int(s.gap)
            self.counters.confirmed_steps += int(s.track.status == TrackStatus.CONFIRMED)
            if self.tracks_csv is not None:
                self.tracks_csv.write(s)
            if self.status is not None:
                self.status.on_step(s)
            self.sink.on_track(aid, s.track, self._utc_clock())
            if self.on_step is not None:
                self.on_step(aid, s, msg)


def build_sinks(cfg: SiteConfig, tlog: Path | None = None,
                mavlink_transport: Transport | None = None) -> list[CueSink]:
    """The cue sinks of a site: LoggingCueSink, plus MavlinkCueSink when [mavlink] is
    configured and SbsCueSink when [sbs] is enabled (both share one ICAO/callsign allocation).

    `mavlink_transport`: send the MAVLink cues there instead of to [mavlink].url (the
    MAVProxy module passes MAVProxy's outputs); the MAVLink sink is then made even without
    a [mavlink] table (defaults of MavlinkConfig).

    Raises:
        ValueError: the SBS-1 feed cannot listen on its host:port (named).
    """
    sinks: list[CueSink] = [LoggingCueSink()]
    sites = {a.array_id: a.site for a in cfg.arrays}
    if cfg.fusion.enabled:  # the fused tracks, site frame
        sites[FUSED_ARRAY_ID] = fused_site(cfg)
    mav = cfg.mavlink
    if mav is None and mavlink_transport is not None:
        mav = MavlinkConfig()
    identities = None
    if mav is not None:
        identities = TargetIdentities(mav.icao_base, mav.icao_count, mav.callsign_prefix)
    try:
        if cfg.sbs is not None and cfg.sbs.enabled:
            sbs = SbsCueSink(sites, host=cfg.sbs.host, port=cfg.sbs.port,
                             rate_hz=cfg.sbs.rate_hz, identities=identities,
                             simulated=mav is not None and mav.simulated,
                             max_clients=cfg.sbs.max_clients)
            sinks.append(sbs)
            log_event(_log, "sbs_listen", host=cfg.sbs.host, port=sbs.port)
        if mav is not None:
            sinks.append(MavlinkCueSink(mav, sites, cameras=cfg.cameras, tlog_path=tlog,
                                        transport=mavlink_transport, identities=identities))
    except Exception:
        for s in sinks:
            s.close()
        raise
    return sinks


def make_sinks(cfg: SiteConfig, tlog: Path | None = None) -> CueSink:
    """`build_sinks(cfg, tlog)` as one locked sink (shared by the array threads)."""
    return LockedSink(MultiCueSink(build_sinks(cfg, tlog)))


class LiveRunner:
    """The whole live plugin on one zenoh session.

    Args:
        config: the site. zenoh: session settings (default: config.zenoh).
        sink: cue sink (default `make_sinks(config)`).
        on_step: optional per-step callback (tests).
        tracks_csv: live tracks.csv path (default config.tracks_csv; see tracks_csv_path).
        site_array_ids: every array of the site (a worker runs some of them; the file
            names follow the whole site's count).
        role: with [fusion] enabled, "all" (the arrays and their fusion) or "edge" (the
            arrays only: measurements out, no cue sinks); ignored without fusion.
    """

    def __init__(self, config: SiteConfig, zenoh: ZenohSettings | None = None,
                 sink: CueSink | None = None,
                 on_step: Callable[[str, StepResult, dict[str, Any]], None] | None = None,
                 tlog: Path | None = None, ready_event: str = "ready",
                 tracks_csv: Path | None = None,
                 site_array_ids: list[str] | None = None, role: str = "all") -> None:
        self.config = config
        self.ready_event = ready_event
        self.zenoh_settings = zenoh or config.zenoh
        fused = config.fusion.enabled
        if fused:
            check_fusion_site(config)
        self.session = open_session(self.zenoh_settings)
        try:
            if sink is not None:
                self.sink = sink
            elif fused and role == "edge":
                self.sink = NoCueSink()
            else:
                self.sink = make_sinks(config, tlog)
        except Exception:
            self.session.close()
            raise
        self.publisher = TrackPublisher(self.session, config.site.name)
        self.node: FusionNode | None = None
        self.fused_publisher: FusedTrackPublisher | None = None
        self.reporter: EdgeReporter | None = None
        step_publisher: TrackPublisher | EdgeReporter = self.publisher
        array_sink = self.sink
        if fused:  # the arrays report measurements; only the fusion makes cues
            if role == "all":
                self.fused_publisher = FusedTrackPublisher(self.session, config.site.name)
                self.node = FusionNode(config, self.sink, self.fused_publisher)
            self.reporter = EdgeReporter(self.session, config, self.node,
                                         simulated=lambda aid: self.source.simulated(aid))
            step_publisher, array_sink = self.reporter, NoCueSink()
        clock = time.perf_counter
        csv_path = tracks_csv if tracks_csv is not None else config.tracks_csv
        ids = site_array_ids or [a.array_id for a in config.arrays]
        self.runners = {a.array_id: ArrayRunner(a, config.models, step_publisher,  # type: ignore[arg-type]
                                                array_sink, clock, on_step,
                                                tracks_csv_path(csv_path, a.array_id, ids),
                                                max_gap_s=config.ingest.max_jump_s)
                        for a in config.arrays}
        self.source = ZenohSource(
            self.session, config.site.name,
            [SourceArray(a.array_id, a.geometry) for a in config.arrays],
            self._handle, clock=clock, **config.source_kwargs())
        self.status: StatusPublisher | None = None
        if config.status.enabled:  # the status topic (gcs_plugin.app.status, [status])
            self.status = StatusPublisher(self.session, config.site.name,
                                          config.status.rate_hz)
            for r in self.runners.values():
                r.status = ArrayStatus(r.config.array_id, config.status.bands)
        # the operator's choice of the cameras' track (gcs_plugin.cues.cue_select)
        self.cue_select = CueSelectSubscriber(self.session, config.site.name, self.sink.select)
        self.started_s = 0.0
        self._closed = False

    def _handle(self, geometry: ArrayGeometry, d: Delivery) -> None:
        runner = self.runners[geometry.array_id]
        runner.set_simulated(self.source.simulated(geometry.array_id))
        runner.on_delivery(geometry, d)

    def start(self) -> None:
        self.started_s = time.monotonic()
        self.source.start()
        if self.ready_event == "worker_ready":  # tell the parent (run_workers) we subscribe
            self._token = self.session.liveliness().declare_token(
                worker_key(self.config.site.name, self.config.arrays[0].array_id))
        log_event(_log, self.ready_event, site=self.config.site.name,
                  arrays=",".join(self.runners), listen=list(self.zenoh_settings.listen),
                  connect=list(self.zenoh_settings.connect))

    def tick(self) -> None:
        self.sink.tick(Utc.now())
        if self.status is not None and self.status.due(time.monotonic()):
            self.publish_status()

    def publish_status(self) -> None:
        """Put every array's status message on zenoh (gcs_plugin.app.status)."""
        assert self.status is not None
        src = self.source.counters()
        for aid, r in self.runners.items():
            if r.status is not None:
                counters = src.get(aid, {}) | r.counters.as_dict()
                self.status.publish(r.status.message(self.config.site.name, counters,
                                                     r.counters.latency))

    def counters(self) -> dict[str, Any]:
        """Every counter: per array (source + runner) and totals of the integer ones."""
        src = self.source.counters()
        arrays: dict[str, Any] = {}
        totals: dict[str, int] = {}
        for aid, r in self.runners.items():
            d = src[aid] | r.counters.as_dict()
            arrays[aid] = d
            for k, v in d.items():
                if isinstance(v, int) and not isinstance(v, bool):
                    totals[k] = totals.get(k, 0) + v
            for reason, n in d["rejected"].items():
                totals[f"rejected_{reason}"] = totals.get(f"rejected_{reason}", 0) + n
        totals_d: dict[str, Any] = dict(totals)
        site = self.source.site_counters()
        totals_d["unknown_array"] = site["unknown_array"]
        totals_d["unknown_array_ids"] = site["unknown_array_ids"]
        totals_d["latency_ms"] = merged([r.counters.latency for r in self.runners.values()]
                                        ).summary_ms()
        totals_d["overhead_ms"] = merged([r.counters.overhead for r in self.runners.values()]
                                         ).summary_ms()
        out = {"arrays": arrays, "totals": totals_d, "cues": self.sink.counters(),
               "cue_select": self.cue_select.counters()}
        if self.reporter is not None:
            out["fusion"] = ({} if self.node is None else self.node.stats()) | {
                "reports_sent": self.reporter.sent}
        return out

    def close(self) -> dict[str, Any]:
        """Stop the source (the chunks already queued are processed first, for at most
        STOP_DRAIN_S; then joins the workers), close sinks and the session; final counters."""
        if self._closed:
            return self.counters()
        self._closed = True
        self.source.close(drain_s=STOP_DRAIN_S)
        for r in self.runners.values():
            r.close()
        if self.node is not None:
            self.node.flush()
        out = self.counters()
        if self.reporter is not None:
            self.reporter.close()
        if self.fused_publisher is not None:
            self.fused_publisher.close()
        if self.status is not None:
            self.status.close()
        self.cue_select.close()
        self.publisher.close()
        self.sink.close()
        self.session.close()
        return out


class FusionRunner:
    """`--role fusion`: the site's fusion node on one zenoh session, fed by the edges'
    measurements (gcs_plugin.app.site_live.FusionSubscriber), fused tracks to the sinks and
    on `cuas/<site>/tracks/fused-<id>`.

    Args:
        config: the site ([fusion] enabled; its arrays are the ones fused).
        zenoh: session settings (default config.zenoh). sink: default `make_sinks(config)`.
    """

    def __init__(self, config: SiteConfig, zenoh: ZenohSettings | None = None,
                 sink: CueSink | None = None, tlog: Path | None = None) -> None:
        if not config.fusion.enabled:
            raise ValueError(f"{config.source}: --role fusion needs [fusion] enabled (two or "
                             "more [[arrays]] with a placement, or [fusion] enabled = true)")
        self.config = config
        self.zenoh_settings = zenoh or config.zenoh
        check_fusion_site(config)
        self.session = open_session(self.zenoh_settings)
        try:
            self.sink = sink if sink is not None else make_sinks(config, tlog)
        except Exception:
            self.session.close()
            raise
        self.publisher = FusedTrackPublisher(self.session, config.site.name)
        self.node = FusionNode(config, self.sink, self.publisher)
        self.cue_select = CueSelectSubscriber(self.session, config.site.name, self.sink.select)
        self.subscriber: FusionSubscriber | None = None
        self.runners: dict[str, ArrayRunner] = {}
        self._closed = False

    def start(self) -> None:
        self.subscriber = FusionSubscriber(self.session, self.config.site.name, self.node)
        log_event(_log, "ready", site=self.config.site.name, role="fusion",
                  arrays=",".join(self.node.fusion.arrays),
                  listen=list(self.zenoh_settings.listen),
                  connect=list(self.zenoh_settings.connect))

    def tick(self) -> None:
        self.sink.tick(Utc.now())

    def counters(self) -> dict[str, Any]:
        sub = self.subscriber.stats() if self.subscriber is not None else {}
        return {"fusion": self.node.stats() | sub, "cues": self.sink.counters(),
                "cue_select": self.cue_select.counters()}

    def close(self) -> dict[str, Any]:
        """Stop receiving, release the held scans, close sinks and the session."""
        if self._closed:
            return self.counters()
        self._closed = True
        if self.subscriber is not None:
            self.subscriber.close()
        self.node.flush()
        out = self.counters()
        self.cue_select.close()
        self.publisher.close()
        self.sink.close()
        self.session.close()
        return out


def run_live(config: SiteConfig, stop: threading.Event, duration_s: float | None = None,
             zenoh: ZenohSettings | None = None, tlog: Path | None = None,
             sink: CueSink | None = None, latencies_out: Path | None = None,
             ready_event: str = "ready", tracks_csv: Path | None = None,
             site_array_ids: list[str] | None = None, role: str = "all") -> dict[str, Any]:
    """Run until `stop` is set or `duration_s` passes; returns the final counters.

    `latencies_out`: also write the added-latency and overhead histograms there as JSON
    (LatencyHistogram.to_json; run_workers merges them).
    `tracks_csv`: write the steps there (default [log] tracks_csv; see tracks_csv_path).
    `role`: "all", "edge" or "fusion" (a site with [fusion] enabled; gcs_plugin.app.site_live).
    """
    runner: LiveRunner | FusionRunner
    if role == "fusion":
        runner = FusionRunner(config, zenoh=zenoh, sink=sink, tlog=tlog)
    else:
        runner = LiveRunner(config, zenoh=zenoh, tlog=tlog, sink=sink, ready_event=ready_event,
                            tracks_csv=tracks_csv, site_array_ids=site_array_ids, role=role)
    t0 = time.monotonic()
    reason = "stopped"
    try:
        runner.start()
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                reason = "duration"
                break
            stop.wait(0.1)
            runner.tick()
        else:
            reason = "signal"
    finally:
        counters = runner.close()
        if latencies_out is not None:
            latencies_out.write_text(json.dumps({
                "latency": merged([r.counters.latency
                                   for r in runner.runners.values()]).to_json(),
                "overhead": merged([r.counters.overhead
                                    for r in runner.runners.values()]).to_json()}))
    head: dict[str, Any] = {"event": "stopped", "reason": reason,
                            "duration_s": round(time.monotonic() - t0, 3)}
    if config.fusion.enabled:
        head["role"] = role
    return head | counters


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, help="site.toml")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="listen on ENDPOINT instead of [zenoh].listen (repeatable)")
    parser.add_argument("--no-listen", action="store_true", help="listen nowhere")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="connect to ENDPOINT instead of [zenoh].connect (repeatable)")
    parser.add_argument("--zenoh-mode", choices=["peer", "client", "router"], default=None,
                        help="override [zenoh].mode")
    parser.add_argument("--array", action="append", default=None, metavar="ID",
                        help="run only this configured array (repeatable; default: all)")
    parser.add_argument("--arrays", default=None, metavar="A,B",
                        help="run (--role edge) or fuse (--role fusion) only these configured "
                             "arrays, comma-separated (as --array repeated)")
    parser.add_argument("--role", choices=ROLES, default="all",
                        help="with [fusion] enabled (two or more placed arrays): edge = run "
                             "the arrays and publish their measurements (no cue sinks), "
                             "fusion = fuse the measurements received and emit the cues, "
                             "all = both in this process (default)")
    parser.add_argument("--workers", type=workers_arg, default="auto", metavar="K|auto",
                        help="run the arrays in K worker processes (1: all in this process); "
                             "the parent becomes a zenoh router on the listen endpoints and "
                             "owns the MAVLink output. Default auto: one process up to "
                             f"{ARRAYS_PER_PROCESS} arrays or a fused site, else one per "
                             f"{ARRAYS_PER_PROCESS} arrays, at most one per core")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--latencies-out", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--tlog", type=Path, default=None,
                        help="write every MAVLink message sent to this .tlog")
    parser.add_argument("--tracks-csv", type=Path, default=None, metavar="PATH",
                        help="write every step to PATH as a replay's tracks.csv (default "
                             "[log] tracks_csv; several arrays: PATH-<array> per array)")


def tracks_csv_path(path: Path | None, array_id: str, array_ids: list[str]) -> Path | None:
    """Where an array's live tracks.csv goes: `path` itself with one array, `path` with
    `-<array>` before its suffix with several (tracks.csv -> tracks-rig2.csv)."""
    if path is None:
        return None
    if len(array_ids) <= 1:
        return path
    return path.with_name(f"{path.stem}-{array_id}{path.suffix}")


def _select(cfg: SiteConfig, arrays: list[str] | None) -> SiteConfig:
    """The site narrowed to `arrays` (`--arrays`), with the fusion's range rule pinned to the
    whole site (an edge running one array of three must still send bearings only, as the
    site's fusion node and its replay expect)."""
    if not arrays:
        return cfg
    fusion = replace(cfg.fusion, use_range=cfg.fusion.options().range_used(len(cfg.arrays)))
    return replace(cfg, arrays=tuple(cfg.array(a) for a in arrays), fusion=fusion)


def _merge(parts: list[dict[str, Any]], latencies: LatencyHistogram,
           overheads: LatencyHistogram) -> dict[str, Any]:
    arrays: dict[str, Any] = {}
    for p in parts:
        arrays.update(p.get("arrays", {}))
    totals: dict[str, Any] = {}
    for p in parts:
        for k, v in p.get("totals", {}).items():
            if isinstance(v, int) and not isinstance(v, bool):
                totals[k] = totals.get(k, 0) + v
    totals["latency_ms"] = latencies.summary_ms()
    totals["overhead_ms"] = overheads.summary_ms()
    return {"arrays": arrays, "totals": totals}


WORKER_DRAIN_S = 0.3
"""How long the parent of `--workers` keeps its zenoh session open after the workers
exit, s, so their last track messages reach the other peers."""


def run_workers(cfg: SiteConfig, args: argparse.Namespace, zs: ZenohSettings,
                stop: threading.Event) -> dict[str, Any]:
    """Parent of `--workers K`: a zenoh router on `zs.listen`, K `cuas run --worker` clients
    (arrays balanced by `balance_arrays`), the cue sinks fed from the workers' track
    messages."""
    k = min(int(args.workers), len(cfg.arrays))
    listen = zs.listen or (free_loopback_endpoint(),)
    router = replace(zs, mode="router", listen=listen)
    session = open_session(router)
    sink = make_sinks(cfg, args.tlog)

    def on_msg(m: dict[str, Any]) -> None:
        sink.on_track(str(m["array"]), track_from_message(m), Utc.now())

    listener = TrackListener(session, cfg.site.name, on_message=on_msg, keep=False)
    cue_select = CueSelectSubscriber(session, cfg.site.name, sink.select)
    tmp = Path(tempfile.mkdtemp(prefix="cuas-run-workers-"))
    procs: list[tuple[subprocess.Popen[str], Path]] = []
    t0 = time.monotonic()
    reason = "signal"
    try:
        for w, part in enumerate(balance_arrays(list(cfg.arrays), k)):
            ids = [a.array_id for a in part]
            lat = tmp / f"lat{w}.json"
            cmd = [sys.executable, "-m", "cuas.cli", "run", "--config", str(args.config),
                   "--worker", "--zenoh-mode", "client", "--no-listen", "--connect",
                   listen[0], "--latencies-out", str(lat), "--log-level", args.log_level,
                   "--log-format", args.log_format]
            csv_path = args.tracks_csv if args.tracks_csv is not None else cfg.tracks_csv
            if csv_path is not None:  # each worker writes its own arrays' files
                cmd += ["--tracks-csv", str(csv_path)]
            for i in ids:
                cmd += ["--array", i]
            procs.append((subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True), lat))
        t_ready = time.monotonic() + 60.0
        while not stop.is_set() and time.monotonic() < t_ready:
            replies = session.liveliness().get(worker_key(cfg.site.name, "*"),
                                               timeout=1.0)
            if sum(1 for r in replies if r.ok is not None) >= k:
                break
            if any(p.poll() is not None for p, _ in procs):
                break
            time.sleep(0.1)
        log_event(_log, "ready", site=cfg.site.name, workers=k,
                  arrays=",".join(a.array_id for a in cfg.arrays), listen=list(listen))
        while not stop.is_set():
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                reason = "duration"
                break
            if any(p.poll() is not None for p, _ in procs):
                reason = "worker_exit"
                log_event(_log, "worker_exit", logging.ERROR,
                          codes=[p.poll() for p, _ in procs])
                break
            stop.wait(0.1)
            sink.tick(Utc.now())
    finally:
        parts: list[dict[str, Any]] = []
        latencies = LatencyHistogram()
        overheads = LatencyHistogram()
        for p, _ in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p, lat in procs:
            try:
                out, _ = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
            lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
            if lines:
                parts.append(json.loads(lines[-1]))
            if lat.is_file():
                d = json.loads(lat.read_text())
                latencies.merge(LatencyHistogram.from_json(d["latency"]))
                overheads.merge(LatencyHistogram.from_json(d["overhead"]))
        # the workers' last tracks (their final flush) may still be in this session's
        # routing queue to other peers when the workers exit: let them drain before closing
        # (a fresh-clone CI run once lost 1 of 51 without this)
        time.sleep(WORKER_DRAIN_S)
        listener.close()
        cues = sink.counters()
        cue_select.close()
        sink.close()
        session.close()
    return {"event": "stopped", "reason": reason, "workers": k,
            "duration_s": round(time.monotonic() - t0, 3)} | _merge(parts, latencies, overheads) \
        | {"cues": cues}


def run(args: argparse.Namespace) -> int:
    full = load_config(args.config)
    chosen = list(args.array or [])
    if args.arrays is not None:
        extra = [a.strip() for a in args.arrays.split(",")]
        if not all(extra):
            raise ValueError(f"--arrays {args.arrays!r}: expected comma-separated array ids "
                             "like a,b")
        chosen += extra
    cfg = _select(full, chosen)
    if args.role != "all" and not full.fusion.enabled:
        raise ValueError(f"{full.source}: --role {args.role} needs [fusion] enabled (two or "
                         "more [[arrays]] with a placement, or [fusion] enabled = true)")
    if args.workers == "auto":
        args.workers = 1 if args.worker else default_workers(len(cfg.arrays),
                                                             full.fusion.enabled)
    if full.fusion.enabled and args.workers > 1 and not args.worker:
        raise ValueError(f"--workers {args.workers}: a fused site ([fusion] enabled) runs its "
                         "arrays as --role edge processes and one --role fusion process "
                         "(docs/site.md)")
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration {args.duration}: expected a positive number of seconds")
    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: expected a positive number of processes")
    zs = cfg.zenoh.with_overrides(listen=[] if args.no_listen else args.listen,
                                  connect=args.connect)
    if args.zenoh_mode is not None:
        zs = replace(zs, mode=args.zenoh_mode)
    stop = stop_on_signals()
    if args.workers > 1 and not args.worker:
        result = run_workers(cfg, args, zs, stop)
    else:
        sink = LockedSink(LoggingCueSink()) if args.worker else None
        result = run_live(cfg, stop, args.duration, zs, args.tlog, sink=sink,
                          latencies_out=args.latencies_out,
                          ready_event="worker_ready" if args.worker else "ready",
                          tracks_csv=args.tracks_csv,
                          site_array_ids=[a.array_id for a in full.arrays], role=args.role)
    print(json.dumps(result), flush=True)
    return 0
