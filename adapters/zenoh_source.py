"""Audio from zenoh: one subscriber and one worker thread per array.

The zenoh callback only hands the payload bytes (and their arrival time) to
the array's queue. The array's worker thread decodes them (adapters.wire),
orders them by `first_sample` (never by arrival time) in `ArrayStream`, and
calls the handler with each in-order `Delivery`; the handler (the runner's
pipeline, the recorder) therefore runs on that worker thread.

`ArrayStream` counts: arrived (payloads the zenoh callback handed over),
received (payloads the worker took), rejected by reason (the `WireError` field),
gaps (and frames missing), duplicates, reordered (chunks that arrived before a
predecessor and were put back in order), late (arrived after their range was
given up as a gap), restarts (first_sample going back by more than
`restart_frames`, or seq 0 at frame 0: a new stream); duplicates are chunks
whose first_sample, seq and capture time equal one already delivered. The
source adds queue_dropped (queue full), unprocessed_at_stop (still queued at
close: the consumer fell behind), geometry_mismatch, appeared/disappeared
(liveliness) and handler_errors.

Geometry: taken from the node's `info` queryable when the config gives none,
and checked against the config (positions within 1e-6 m, fs) when it does.
The same reply says whether the node's audio is simulated (`simulated`;
`ZenohSource.simulated(array_id)`: None until a reply has been seen).

Glossary: M microphones, n frames in a chunk.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from adapters.types import ArrayGeometry, AudioChunk
from adapters.wire import WireError, decode_chunk
from adapters.zenoh_publisher import alive_key, audio_key, info_key

_log = logging.getLogger("cuas.source")


@dataclass(frozen=True)
class Delivery:
    """One chunk handed on in stream order.

    Attributes:
        chunk: the decoded chunk.
        arrival_s: when its payload arrived (source clock, s).
        available_s: when it became deliverable (>= arrival_s when it waited for a
            predecessor), the time its last frame was usable.
        gap_frames: frames missing right before this chunk (0 if contiguous).
        new_stream: first chunk of a stream (the first ever, or after a restart):
            consumers reset their state.
    """

    chunk: AudioChunk
    arrival_s: float
    available_s: float
    gap_frames: int = 0
    new_stream: bool = False


@dataclass
class StreamCounters:
    """Counters of one array's stream (mutable, owned by its worker thread)."""

    arrived: int = 0
    received: int = 0
    delivered: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    gaps: int = 0
    gap_frames: int = 0
    duplicates: int = 0
    reordered: int = 0
    late: int = 0
    restarts: int = 0
    queue_dropped: int = 0
    handler_errors: int = 0
    geometry_mismatch: int = 0
    appeared: int = 0
    disappeared: int = 0
    unprocessed_at_stop: int = 0

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["rejected"] = dict(sorted(self.rejected.items()))
        d["rejected_total"] = sum(self.rejected.values())
        return d


class ArrayStream:
    """Decodes payloads of one array and puts chunks in stream order (no zenoh, no threads).

    Args:
        array_id: the array.
        expected_channels: M to demand (None: any, first chunk decides nothing).
        expected_fs: sample rate to demand, Hz (None: any).
        reorder_frames: how far ahead of the expected frame a chunk may arrive and
            still wait for its predecessors (default 2880 = 3 chunks of 20 ms at 48 kHz).
        restart_frames: a chunk starting this many frames before the expected one
            starts a new stream (default 48000 = 1 s at 48 kHz).
        reorder_timeout_s: waiting chunks are released (with a gap) after this long.
    """

    def __init__(self, array_id: str, *, expected_channels: int | None = None,
                 expected_fs: int | None = None, reorder_frames: int = 2880,
                 restart_frames: int = 48000, reorder_timeout_s: float = 0.1) -> None:
        self.array_id = array_id
        self.expected_channels = expected_channels
        self.expected_fs = expected_fs
        self.reorder_frames = int(reorder_frames)
        self.restart_frames = int(restart_frames)
        self.reorder_timeout_s = float(reorder_timeout_s)
        self.counters = StreamCounters()
        self._expect: int | None = None
        self._pending: dict[int, tuple[AudioChunk, float]] = {}
        self._recent: deque[int] = deque(maxlen=512)
        self._recent_id: dict[int, tuple[int, int]] = {}  # first_sample -> (seq, capture ns)
        self._new_stream = True

    def set_expected(self, channels: int | None, fs: int | None) -> None:
        """Demand M and fs from now on (once the geometry is known)."""
        self.expected_channels = channels
        self.expected_fs = fs

    def _remember(self, chunk: AudioChunk) -> None:
        if len(self._recent) == self._recent.maxlen:
            self._recent_id.pop(self._recent[0], None)
        self._recent.append(chunk.first_sample)
        self._recent_id[chunk.first_sample] = (chunk.seq, chunk.capture_time_ns)

    def _deliver(self, chunk: AudioChunk, arrival: float, now: float, gap: int) -> Delivery:
        d = Delivery(chunk, arrival, max(arrival, now), gap, self._new_stream)
        self._new_stream = False
        self._expect = chunk.end_sample
        self._remember(chunk)
        self.counters.delivered += 1
        return d

    def _drain(self, now: float, reordered: bool = True) -> list[Delivery]:
        out: list[Delivery] = []
        while self._expect is not None and self._expect in self._pending:
            ch, arr = self._pending.pop(self._expect)
            self.counters.reordered += int(reordered)
            out.append(self._deliver(ch, arr, now, 0))
        return out

    def _give_up_hole(self, now: float) -> list[Delivery]:
        """Declare the hole before the earliest waiting chunk a gap and release."""
        if not self._pending or self._expect is None:
            return []
        first = min(self._pending)
        gap = first - self._expect
        ch, arr = self._pending.pop(first)
        self.counters.gaps += 1
        self.counters.gap_frames += gap
        out = [self._deliver(ch, arr, now, gap)]
        out.extend(self._drain(now, reordered=False))
        return out

    def feed(self, payload: bytes | memoryview, arrival_s: float) -> list[Delivery]:
        """Take one payload; returns the chunks that are now deliverable, in order."""
        self.counters.received += 1
        try:
            c = decode_chunk(payload, self.expected_channels, self.expected_fs, self.array_id)
        except WireError as exc:
            self.counters.rejected[exc.field] = self.counters.rejected.get(exc.field, 0) + 1
            _log.debug("array=%s rejected %s", self.array_id, exc)
            return []
        now = arrival_s
        if self._expect is None:
            return [self._deliver(c, arrival_s, now, 0)]
        f = c.first_sample
        if self._recent_id.get(f) == (c.seq, c.capture_time_ns) or f in self._pending:
            self.counters.duplicates += 1
            return []
        if f < self._expect:
            if self._expect - f > self.restart_frames or (f == 0 and c.seq == 0):
                out = self.flush(now, force=True)
                self.counters.restarts += 1
                self._recent.clear()
                self._recent_id.clear()
                self._new_stream = True
                out.append(self._deliver(c, arrival_s, now, 0))
                return out
            self.counters.late += 1
            return []
        if f == self._expect:
            out = [self._deliver(c, arrival_s, now, 0)]
            out.extend(self._drain(now))
            return out
        self._pending[f] = (c, arrival_s)
        out = []
        while self._pending and max(ch.end_sample for ch, _ in self._pending.values()) \
                - self._expect > self.reorder_frames:
            out.extend(self._give_up_hole(now))
        return out

    def flush(self, now_s: float, force: bool = False) -> list[Delivery]:
        """Release waiting chunks whose wait exceeded `reorder_timeout_s` (all if `force`)."""
        out: list[Delivery] = []
        while self._pending:
            oldest = min(arr for _, arr in self._pending.values())
            if not force and now_s - oldest < self.reorder_timeout_s:
                break
            out.extend(self._give_up_hole(now_s))
        return out

    @property
    def has_pending(self) -> bool:
        return bool(self._pending)


@dataclass(frozen=True)
class SourceArray:
    """An array the source subscribes to: its id and, if configured, its geometry."""

    array_id: str
    geometry: ArrayGeometry | None = None


Handler = Callable[[ArrayGeometry, Delivery], None]


def geometry_matches(a: ArrayGeometry, b: ArrayGeometry, tol_m: float = 1e-6) -> bool:
    """Same fs, same M, positions within `tol_m` metres."""
    return (a.fs == b.fs and a.mic_positions.shape == b.mic_positions.shape
            and bool(np.all(np.abs(a.mic_positions - b.mic_positions) <= tol_m)))


class _Worker:
    """One array: queue, stream, geometry, thread."""

    def __init__(self, src: ZenohSource, spec: SourceArray) -> None:
        self.src = src
        self.spec = spec
        self.geometry = spec.geometry
        self.q: queue.Queue[tuple[str, Any, float]] = queue.Queue(maxsize=src.queue_chunks)
        g = spec.geometry
        self.stream = ArrayStream(spec.array_id,
                                  expected_channels=None if g is None else g.n_mics,
                                  expected_fs=None if g is None else g.fs,
                                  reorder_frames=src.reorder_frames,
                                  restart_frames=src.restart_frames,
                                  reorder_timeout_s=src.reorder_timeout_s)
        self.need_check = True
        self.simulated: bool | None = None
        self.next_query_s = 0.0
        self.arrived_lock = threading.Lock()
        self.thread = threading.Thread(target=self.loop, name=f"cuas-src-{spec.array_id}",
                                       daemon=True)

    def put(self, kind: str, obj: Any, t: float) -> None:
        if kind == "audio":
            with self.arrived_lock:
                self.stream.counters.arrived += 1
        try:
            self.q.put_nowait((kind, obj, t))
        except queue.Full:
            self.stream.counters.queue_dropped += 1

    def query_info(self) -> ArrayGeometry | None:
        key = info_key(self.src.site, self.spec.array_id)
        try:
            replies = self.src.session.get(key, timeout=self.src.info_timeout_s)
            for r in replies:
                if r.ok is None:
                    continue
                d = json.loads(r.ok.payload.to_bytes())
                self.simulated = bool(d.get("simulated", False))
                d["array_id"] = self.spec.array_id
                return ArrayGeometry.from_json_dict(d)
        except (zenoh.ZError, ValueError, TypeError, KeyError) as exc:
            _log.warning("array=%s bad info reply: %s", self.spec.array_id, exc)
        return None

    def resolve_geometry(self, now: float) -> None:
        if not self.need_check or now < self.next_query_s:
            return
        self.next_query_s = now + self.src.info_retry_s
        info = self.query_info()
        if self.geometry is not None:
            # configured: one check per appearance of the node, so that a node without an
            # `info` queryable never stalls the audio path with query timeouts
            self.need_check = False
        if info is None:
            return
        self.need_check = False
        if self.geometry is None:
            self.geometry = info
            self.stream.set_expected(info.n_mics, info.fs)
            _log.info("array=%s geometry from info: M=%d fs=%d", self.spec.array_id,
                      info.n_mics, info.fs)
        elif not geometry_matches(self.geometry, info):
            self.stream.counters.geometry_mismatch += 1
            _log.error("array=%s info geometry (M=%d fs=%d) differs from the config (M=%d fs=%d)",
                       self.spec.array_id, info.n_mics, info.fs, self.geometry.n_mics,
                       self.geometry.fs)

    def handle(self, deliveries: list[Delivery]) -> None:
        if self.geometry is None:
            return
        for d in deliveries:
            try:
                self.src.handler(self.geometry, d)
            except Exception:  # noqa: BLE001 - a bad step must not stop the stream
                self.stream.counters.handler_errors += 1
                _log.exception("array=%s handler failed", self.spec.array_id)

    def loop(self) -> None:
        held: deque[tuple[Any, float]] = deque(maxlen=self.src.queue_chunks)
        while not self.src.stopping.is_set():
            now = self.src.clock()
            if self.geometry is None or self.need_check:
                self.resolve_geometry(now)
            try:
                kind, obj, t = self.q.get(timeout=0.05)
            except queue.Empty:
                kind, obj, t = "", None, 0.0
            if kind == "alive":
                if obj:
                    self.stream.counters.appeared += 1
                    self.need_check = True
                    self.next_query_s = 0.0
                else:
                    self.stream.counters.disappeared += 1
                    if self.geometry is not None:
                        self.handle(self.stream.flush(now, force=True))
                _log.info("array=%s node %s", self.spec.array_id, "alive" if obj else "gone")
            elif kind == "audio":
                if self.geometry is None:
                    if len(held) == held.maxlen:
                        self.stream.counters.queue_dropped += 1
                    held.append((obj, t))
                    continue
                while held:
                    p, ta = held.popleft()
                    self.handle(self.stream.feed(p, ta))
                self.handle(self.stream.feed(obj, t))
            if self.geometry is not None and self.stream.has_pending and self.q.empty():
                # only when nothing queued could still fill the hole
                self.handle(self.stream.flush(self.src.clock()))


class ZenohSource:
    """Subscribes to every configured array of a site and feeds `handler` per array.

    Args:
        session: open zenoh session (the caller owns it).
        site: site name.
        arrays: the arrays to subscribe to.
        handler: called on the array's worker thread as handler(geometry, delivery).
        queue_chunks: per-array queue bound (chunks); overflow is counted, not blocking.
        info_timeout_s: timeout of one `info` query.
        info_retry_s: interval between `info` queries while a geometry is unknown.
        clock: monotonic clock for arrival times (s).
    """

    def __init__(self, session: zenoh.Session, site: str, arrays: list[SourceArray],
                 handler: Handler, *, queue_chunks: int = 1000, info_timeout_s: float = 1.0,
                 info_retry_s: float = 0.5, reorder_frames: int = 2880,
                 restart_frames: int = 48000, reorder_timeout_s: float = 0.1,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        ids = [a.array_id for a in arrays]
        if len(set(ids)) != len(ids) or not ids:
            raise ValueError(f"arrays must be a non-empty list of distinct ids, got {ids}")
        self.session = session
        self.site = site
        self.handler = handler
        self.queue_chunks = int(queue_chunks)
        self.info_timeout_s = float(info_timeout_s)
        self.info_retry_s = float(info_retry_s)
        self.reorder_frames = int(reorder_frames)
        self.restart_frames = int(restart_frames)
        self.reorder_timeout_s = float(reorder_timeout_s)
        self.clock = clock
        self.stopping = threading.Event()
        self._workers = {a.array_id: _Worker(self, a) for a in arrays}
        self._subs: list[Any] = []
        self._array_prefix = f"cuas/{site}/array/"

    def start(self) -> None:
        """Declare the subscribers and start the worker threads."""
        for aid, w in self._workers.items():
            self._subs.append(self.session.declare_subscriber(
                audio_key(self.site, aid), self._audio_cb(w)))
        self._subs.append(self.session.liveliness().declare_subscriber(
            alive_key(self.site, "*"), self._on_alive, history=True))
        for w in self._workers.values():
            w.thread.start()

    def _audio_cb(self, w: _Worker) -> Callable[[zenoh.Sample], None]:
        clock = self.clock

        def cb(sample: zenoh.Sample) -> None:
            w.put("audio", sample.payload.to_bytes(), clock())

        return cb

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        aid = key[len(self._array_prefix):].split("/")[0] \
            if key.startswith(self._array_prefix) else ""
        w = self._workers.get(aid)
        if w is not None:
            w.put("alive", sample.kind == zenoh.SampleKind.PUT, self.clock())

    def simulated(self, array_id: str) -> bool | None:
        """Whether the array's node says its audio is simulated (None: no `info` reply yet)."""
        return self._workers[array_id].simulated

    def geometry(self, array_id: str) -> ArrayGeometry | None:
        """The array's geometry (configured or from `info`), None until known."""
        return self._workers[array_id].geometry

    def counters(self) -> dict[str, dict[str, Any]]:
        """Per-array counter dicts (a snapshot)."""
        return {aid: w.stream.counters.as_dict() for aid, w in self._workers.items()}

    def close(self, timeout_s: float = 5.0) -> None:
        """Undeclare subscribers, stop and join the workers (idempotent)."""
        for s in self._subs:
            with contextlib.suppress(zenoh.ZError):
                s.undeclare()
        self._subs.clear()
        self.stopping.set()
        for w in self._workers.values():
            if w.thread.is_alive():
                w.thread.join(timeout_s)
            w.stream.counters.unprocessed_at_stop = sum(
                1 for kind, _, _ in list(w.q.queue) if kind == "audio")
