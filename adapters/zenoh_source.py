"""Audio from zenoh: one subscriber and one worker thread per array.

The zenoh callback only hands the payload bytes (and their arrival time) to
the array's queue. The array's worker thread decodes them (adapters.wire),
orders them by `first_sample` (never by arrival time) in `ArrayStream`, and
hands each in-order `Delivery` to the source's one handler thread, which calls the
handler (the runner's pipeline, the recorder) for every array in turn, in the order the
deliveries came (at most HANDLER_SLOTS of an array's waiting there: past them its worker
leaves the chunks in its bounded queue). One handler thread, not one per array: 32
arrays' loops on their own threads cost 7.3-7.9 ms of process CPU per fixed:0.5 step,
against 3.8-4.0 ms taking turns on one thread (the GIL handed over at every FFT;
`python -m sim_harness.bench.live threads`, docs/performance.md).

`ArrayStream` counts: arrived (payloads the zenoh callback saw on the array's key),
received (payloads the worker took), rejected by reason (the `WireError` field:
"crc" for a version-2 checksum mismatch, "samples" for bad float samples, of which
nonfinite = NaN/Inf and absurd = beyond adapters.wire.MAX_ABS_SAMPLE x full scale,
"frames" for a chunk longer than max_chunk_s), unchecked (version-1 chunks taken: no
CRC), gaps (and frames missing), jumps (forward jumps beyond max_jump_s: a new stream,
not added to gap_frames), duplicates, reordered (chunks that arrived before a
predecessor and were put back in order), late (arrived after their range was
given up as a gap), restarts (first_sample going back by more than
`restart_frames`, or seq 0 at frame 0: a new stream); duplicates are chunks
whose first_sample, seq and capture time equal one already delivered. The
source adds, before copying a payload: foreign (from a source other than the live
owner), too_big (larger than any max_chunk_s chunk), queue_bytes_dropped (the
queue's byte bound), queue_dropped (its chunk bound), owner_changes; and
hold_bytes_dropped (held while the geometry is unknown, past hold_bytes),
unprocessed_at_stop (still queued or held at close: the consumer fell behind),
geometry_mismatch, info_foreign (info replies not from the owner),
appeared/disappeared (liveliness tokens) and handler_errors. Every counter saturates
at COUNTER_MAX. `ZenohSource.site_counters()`: unknown_array (chunks on an array id
that is not configured). Balance: arrived = received + foreign + too_big +
queue_bytes_dropped + queue_dropped + still queued.

Geometry: taken from the stream owner's `info` reply (its `source` field) when the
config gives none, and checked against the config (positions within 1e-6 m, fs) when
it does (the config wins; a mismatch is counted).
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
from adapters.wire import HEADER_LEN_V2, MAX_FS, WireError, check_header, decode_payload
from adapters.zenoh_keys import alive_key, arrays_prefix, audio_key, info_key, source_name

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


COUNTER_MAX = (1 << 63) - 1
"""Every counter saturates here (a bounded integer, whatever the input)."""


@dataclass
class StreamCounters:
    """Counters of one array's stream (mutable, owned by its worker thread; the ones the
    zenoh callback bumps under the worker's lock). See the module docstring."""

    arrived: int = 0
    received: int = 0
    delivered: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    unchecked: int = 0
    nonfinite: int = 0
    absurd: int = 0
    foreign: int = 0
    too_big: int = 0
    owner_changes: int = 0
    gaps: int = 0
    gap_frames: int = 0
    jumps: int = 0
    duplicates: int = 0
    reordered: int = 0
    late: int = 0
    restarts: int = 0
    queue_dropped: int = 0
    queue_bytes_dropped: int = 0
    hold_bytes_dropped: int = 0
    handler_errors: int = 0
    geometry_mismatch: int = 0
    info_foreign: int = 0
    appeared: int = 0
    disappeared: int = 0
    unprocessed_at_stop: int = 0

    def as_dict(self) -> dict[str, Any]:
        d = {k: min(v, COUNTER_MAX) if isinstance(v, int) else v
             for k, v in self.__dict__.items()}
        d["rejected"] = {k: min(v, COUNTER_MAX) for k, v in sorted(self.rejected.items())}
        d["rejected_total"] = min(sum(self.rejected.values()), COUNTER_MAX)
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
        max_chunk_s: a chunk longer than this (frames > max_chunk_s * fs) is rejected
            ("frames") before any sample is decoded (default 1 s).
        max_jump_s: a chunk starting more than this after the expected frame starts a new
            stream (counted `jumps`, its frames not added to gap_frames) instead of being
            a gap that consumers coast through step by step (default 3 s).
    """

    def __init__(self, array_id: str, *, expected_channels: int | None = None,
                 expected_fs: int | None = None, reorder_frames: int = 2880,
                 restart_frames: int = 48000, reorder_timeout_s: float = 0.1,
                 max_chunk_s: float = 1.0, max_jump_s: float = 3.0) -> None:
        self.array_id = array_id
        self.expected_channels = expected_channels
        self.expected_fs = expected_fs
        self.reorder_frames = int(reorder_frames)
        self.restart_frames = int(restart_frames)
        self.reorder_timeout_s = float(reorder_timeout_s)
        self.max_chunk_s = float(max_chunk_s)
        self.max_jump_s = float(max_jump_s)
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

    def _max_frames(self) -> int:
        return max(1, int(self.max_chunk_s * (self.expected_fs or MAX_FS)))

    def _reject(self, exc: WireError) -> None:
        c = self.counters
        c.rejected[exc.field] = c.rejected.get(exc.field, 0) + 1
        if exc.kind == "nonfinite":
            c.nonfinite += 1
        elif exc.kind == "range":
            c.absurd += 1
        _log.debug("array=%s rejected %s", self.array_id, exc)

    def precheck(self, payload: bytes | memoryview) -> bool:
        """Count and validate a payload's header, length and CRC without decoding it (for
        payloads held while the geometry is unknown); False (counted) if malformed."""
        self.counters.received += 1
        try:
            check_header(payload, self.expected_channels, self.expected_fs, self._max_frames())
        except WireError as exc:
            self._reject(exc)
            return False
        return True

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

    def _new(self, c: AudioChunk, arrival_s: float, now: float) -> list[Delivery]:
        out = self.flush(now, force=True)
        self._recent.clear()
        self._recent_id.clear()
        self._new_stream = True
        out.append(self._deliver(c, arrival_s, now, 0))
        return out

    def feed(self, payload: bytes | memoryview, arrival_s: float,
             prechecked: bool = False) -> list[Delivery]:
        """Take one payload; returns the chunks that are now deliverable, in order.
        `prechecked`: the payload was counted by `precheck` already."""
        if not prechecked:
            self.counters.received += 1
        try:
            dec = decode_payload(payload, self.expected_channels, self.expected_fs,
                                 self.array_id, self._max_frames())
        except WireError as exc:
            self._reject(exc)
            return []
        c = dec.chunk
        self.counters.unchecked += int(dec.version == 1)
        now = arrival_s
        if self._expect is None:
            return [self._deliver(c, arrival_s, now, 0)]
        f = c.first_sample
        if self._recent_id.get(f) == (c.seq, c.capture_time_ns) or f in self._pending:
            self.counters.duplicates += 1
            return []
        if f < self._expect:
            if self._expect - f > self.restart_frames or (f == 0 and c.seq == 0):
                self.counters.restarts += 1
                return self._new(c, arrival_s, now)
            self.counters.late += 1
            return []
        if f - self._expect > self.max_jump_s * c.fs:
            self.counters.jumps += 1
            return self._new(c, arrival_s, now)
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
    """One array: ownership, byte-bounded queue and hold, stream, geometry, thread.

    The zenoh callbacks (any thread) call `admit`/`put`/`token`; the rest runs on the
    worker thread. `lock` guards the ownership state, the queue's byte count and the
    counters the callbacks bump.
    """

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
                                  reorder_timeout_s=src.reorder_timeout_s,
                                  max_chunk_s=src.max_chunk_s, max_jump_s=src.max_jump_s)
        self.need_check = True
        self.simulated: bool | None = None
        self.next_query_s = 0.0
        self.info_unclaimed = False  # the last query found no owner (several live nodes)
        self.info_source: str | None = None  # the source of the last reply taken
        self.checked_source: str | None = None  # the last source checked against the config
        self.lock = threading.Lock()
        self.queued_bytes = 0
        self.owner: str | None = None  # source name of the stream's publisher ("" anonymous)
        self.owner_token_seen = False
        self.owner_last_s = 0.0
        self.alive: set[str] = set()  # sources with a token ("" = a token without source)
        self.max_payload_bytes = self._payload_bound()
        self.slots = threading.Semaphore(HANDLER_SLOTS)  # deliveries at the handler thread
        self.thread = threading.Thread(target=self.loop, name=f"cuas-src-{spec.array_id}",
                                       daemon=True)

    def _payload_bound(self) -> int:
        """Largest payload a valid chunk can have: header + max_chunk_s of float32 samples
        at the known (else the default) fs and M (else max_channels)."""
        g = self.geometry
        m = self.src.max_channels if g is None else g.n_mics
        fs = 48000 if g is None else g.fs
        return HEADER_LEN_V2 + int(self.src.max_chunk_s * fs) * m * 4

    # -- zenoh callback side ----------------------------------------------------------------
    def _owner_alive(self, now: float) -> bool:
        if self.owner in self.alive:
            return True
        # an owner that never showed a token is alive while it keeps sending
        return not self.owner_token_seen and now - self.owner_last_s < self.src.owner_timeout_s

    def admit(self, source: str, size: int, now: float) -> bool:
        """Decide, before copying a byte, whether a payload from `source` of `size` bytes
        is taken: counts arrived and foreign / too_big / queue_bytes_dropped."""
        c = self.stream.counters
        with self.lock:
            c.arrived += 1
            if self.owner != source:
                # another publisher of the owner's own zenoh session (same zid: the node
                # re-declared its publisher) takes over at once; any other waits for the
                # owner's token to go
                same_session = bool(self.owner) and bool(source) and \
                    self.owner.rsplit("-", 1)[0] == source.rsplit("-", 1)[0]
                if self.owner is not None and not same_session and self._owner_alive(now):
                    c.foreign += 1
                    return False
                if self.owner is not None:
                    c.owner_changes += 1
                    _log.info("array=%s stream owner %s -> %s", self.spec.array_id,
                              self.owner or "anonymous", source or "anonymous")
                self.owner = source
                self.owner_token_seen = source in self.alive
            self.owner_last_s = now
            if size > self.max_payload_bytes:
                c.too_big += 1
                return False
            if self.queued_bytes + size > self.src.queue_bytes:
                c.queue_bytes_dropped += 1
                return False
            self.queued_bytes += size
        return True

    def put(self, kind: str, obj: Any, t: float, size: int = 0) -> None:
        try:
            self.q.put_nowait((kind, obj, t))
        except queue.Full:
            with self.lock:
                self.stream.counters.queue_dropped += 1
                self.queued_bytes -= size

    def token(self, source: str, present: bool, t: float) -> None:
        with self.lock:
            if present:
                self.alive.add(source)
                if source == self.owner:
                    self.owner_token_seen = True
            else:
                self.alive.discard(source)
        self.put("alive", present, t)

    # -- worker side ---------------------------------------------------------------------------
    def query_info(self) -> ArrayGeometry | None:
        """Ask `info`; take the reply of the stream's owner only (its `source` field, and
        zenoh's replier id, name the owner); others are counted info_foreign."""
        key = info_key(self.src.site, self.spec.array_id)
        try:
            replies = [r for r in self.src.session.get(key, timeout=self.src.info_timeout_s)
                       if r.ok is not None]
            found = None
            parsed = [(json.loads(r.ok.payload.to_bytes()),
                       "" if r.replier_id is None else str(r.replier_id.zid)) for r in replies]
            with self.lock:
                live = {str(d.get("source", "")) for d, _ in parsed} & self.alive
                owner = self.owner
                self.info_unclaimed = owner is None
                if owner is None and len(live) == 1:
                    # no chunk yet and one live node answers: with no configured geometry
                    # its reply claims the stream (several: the first chunk names the
                    # owner); with one, the reply is only checked and asked again once a
                    # chunk has named the owner
                    owner = live.pop()
                    if self.geometry is None:
                        self.owner = owner
                        self.owner_token_seen = True
                        self.owner_last_s = self.src.clock()
                        self.info_unclaimed = False
            for d, rid in parsed:
                source = str(d.get("source", ""))
                if source != owner or (source and rid and not source.startswith(rid + "-")):
                    self.stream.counters.info_foreign += 1
                    continue
                if found is not None:
                    continue
                d["array_id"] = self.spec.array_id
                found = ArrayGeometry.from_json_dict(d)
                self.info_source = source
                self.simulated = bool(d.get("simulated", False))
            return found
        except (zenoh.ZError, ValueError, TypeError, KeyError, AttributeError) as exc:
            _log.warning("array=%s bad info reply: %s", self.spec.array_id, exc)
        return None

    def resolve_geometry(self, now: float) -> None:
        if not self.need_check or now < self.next_query_s:
            return
        self.next_query_s = now + self.src.info_retry_s
        with self.lock:  # ask once a chunk names the owner, or a node holds a token
            asked_for = self.owner is not None or bool(self.alive)
        if not asked_for:
            return
        info = self.query_info()
        if self.geometry is not None and not self.info_unclaimed:
            # configured: one check per appearance of the node, so that a node without an
            # `info` queryable never stalls the audio path with query timeouts
            self.need_check = False
        if info is None:
            return
        if not self.info_unclaimed:
            self.need_check = False
        if self.geometry is None:
            if info.n_mics > self.src.max_channels:
                self.stream.counters.geometry_mismatch += 1
                self.need_check = True
                _log.error("array=%s info geometry M=%d exceeds %d channels: ignored",
                           self.spec.array_id, info.n_mics, self.src.max_channels)
                return
            self.geometry = info
            self.stream.set_expected(info.n_mics, info.fs)
            with self.lock:
                self.max_payload_bytes = self._payload_bound()
            _log.info("array=%s geometry from info: M=%d fs=%d", self.spec.array_id,
                      info.n_mics, info.fs)
        elif self.checked_source == self.info_source:
            return  # the same node asked again (first unclaimed, then owner): checked
        elif not geometry_matches(self.geometry, info):
            self.checked_source = self.info_source
            self.stream.counters.geometry_mismatch += 1
            _log.error("array=%s info geometry (M=%d fs=%d) differs from the config (M=%d fs=%d)",
                       self.spec.array_id, info.n_mics, info.fs, self.geometry.n_mics,
                       self.geometry.fs)

    def handle(self, deliveries: list[Delivery]) -> None:
        """Hand the deliveries to the source's handler thread, in order; blocks while
        HANDLER_SLOTS of this array's are still waiting there (so the backlog stays in
        this array's bounded queue, where it is counted)."""
        if self.geometry is None:
            return
        for i, d in enumerate(deliveries):
            while not self.slots.acquire(timeout=0.05):
                if self.src.stopping.is_set():
                    self.stream.counters.unprocessed_at_stop += len(deliveries) - i
                    return
            self.src.submit(self, self.geometry, d)

    def loop(self) -> None:
        held: deque[tuple[bytes, float]] = deque()
        held_bytes = 0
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
                with self.lock:
                    self.queued_bytes -= len(obj)
                if self.geometry is None:
                    # hold only well-formed payloads, at most hold_bytes of them
                    if self.stream.precheck(obj):
                        while held and held_bytes + len(obj) > self.src.hold_bytes:
                            held_bytes -= len(held.popleft()[0])
                            self.stream.counters.hold_bytes_dropped += 1
                        if len(obj) <= self.src.hold_bytes:
                            held.append((obj, t))
                            held_bytes += len(obj)
                        else:
                            self.stream.counters.hold_bytes_dropped += 1
                    continue
                while held:
                    p, ta = held.popleft()
                    self.handle(self.stream.feed(p, ta, prechecked=True))
                held_bytes = 0
                self.handle(self.stream.feed(obj, t))
            if self.geometry is not None and self.stream.has_pending and self.q.empty():
                # only when nothing queued could still fill the hole
                self.handle(self.stream.flush(self.src.clock()))
        self.stream.counters.unprocessed_at_stop += len(held)


HANDLER_SLOTS = 4
"""Deliveries of one array that may wait at the source's handler thread; past them the
array's worker stops taking chunks off its queue (which is bounded and counted)."""

UNKNOWN_IDS_KEPT = 16
"""How many distinct unknown array ids the source remembers (the count has no such cap)."""


class ZenohSource:
    """Subscribes to every array of a site and feeds `handler` per configured array.

    One subscriber on `cuas/<site>/array/*/audio` (`arrays_only`: one per array): a chunk
    on an array id that is not configured is counted (`unknown_array`, site_counters) and
    dropped without copying it.

    Ownership: the publisher of an array's first chunk owns its stream (zenoh's
    source_info of the sample, `<zid>-<eid>`; "" for a publisher that sets none). While
    the owner is alive (its token `alive/<source>` is present, or, for an owner that never
    showed one, it sent within `owner_timeout_s`) chunks from any other source are counted
    `foreign` and dropped before they are copied (a new publisher of the owner's own
    session, same zid, takes over at once: the node re-declared it); once its token is
    gone the next source to send owns the stream (counted owner_changes; the stream rules
    decide whether that is a restart). `info` is taken only from the owner.

    Args:
        session: open zenoh session (the caller owns it).
        site: site name.
        arrays: the arrays to subscribe to.
        handler: called as handler(geometry, delivery) on the source's handler thread, one
            delivery at a time, each array's in order.
        queue_chunks: per-array queue bound in chunks (counted queue_dropped).
        queue_bytes: per-array queue bound in payload bytes (default 8 MiB; a payload that
            would pass it is dropped before it is copied: queue_bytes_dropped).
        hold_bytes: bytes of well-formed payloads held while the geometry is unknown
            (default 4 MiB; the oldest go first: hold_bytes_dropped).
        max_chunk_s: longest chunk taken (default 1 s); a payload larger than such a
            chunk can be is dropped uncopied (too_big), a longer declared one rejected
            ("frames") before decoding.
        max_channels: M assumed for the size bound while the geometry is unknown, and the
            most an `info` geometry may have (default 64).
        max_jump_s: a forward jump beyond this starts a new stream (ArrayStream).
        owner_timeout_s: see Ownership (default 1 s).
        info_timeout_s: timeout of one `info` query.
        info_retry_s: interval between `info` queries while a geometry is unknown.
        clock: monotonic clock for arrival times (s).
        arrays_only: subscribe to each array's own audio key instead of the site's
            `array/*/audio` (a process that runs some of a site's arrays: the zenoh router
            then forwards it only their chunks, not every array's, and `unknown_array`
            counts nothing).
    """

    def __init__(self, session: zenoh.Session, site: str, arrays: list[SourceArray],
                 handler: Handler, *, queue_chunks: int = 1000, queue_bytes: int = 8 << 20,
                 hold_bytes: int = 4 << 20, max_chunk_s: float = 1.0, max_channels: int = 64,
                 max_jump_s: float = 3.0, owner_timeout_s: float = 1.0,
                 info_timeout_s: float = 1.0,
                 info_retry_s: float = 0.5, reorder_frames: int = 2880,
                 restart_frames: int = 48000, reorder_timeout_s: float = 0.1,
                 clock: Callable[[], float] = time.perf_counter,
                 arrays_only: bool = False) -> None:
        ids = [a.array_id for a in arrays]
        if len(set(ids)) != len(ids) or not ids:
            raise ValueError(f"arrays must be a non-empty list of distinct ids, got {ids}")
        for name, v in (("queue_chunks", queue_chunks), ("queue_bytes", queue_bytes),
                        ("hold_bytes", hold_bytes), ("max_channels", max_channels)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name, f in (("max_chunk_s", max_chunk_s), ("max_jump_s", max_jump_s),
                        ("owner_timeout_s", owner_timeout_s)):
            if not 0 < f < float("inf"):
                raise ValueError(f"{name} must be a positive number of seconds, got {f!r}")
        self.session = session
        self.site = site
        self.handler = handler
        self.queue_chunks = int(queue_chunks)
        self.queue_bytes = int(queue_bytes)
        self.hold_bytes = int(hold_bytes)
        self.max_chunk_s = float(max_chunk_s)
        self.max_channels = int(max_channels)
        self.max_jump_s = float(max_jump_s)
        self.owner_timeout_s = float(owner_timeout_s)
        self.info_timeout_s = float(info_timeout_s)
        self.info_retry_s = float(info_retry_s)
        self.reorder_frames = int(reorder_frames)
        self.restart_frames = int(restart_frames)
        self.reorder_timeout_s = float(reorder_timeout_s)
        self.clock = clock
        self.arrays_only = bool(arrays_only)
        self.stopping = threading.Event()
        self._handler_q: queue.SimpleQueue[tuple[_Worker, ArrayGeometry, Delivery] | None] = \
            queue.SimpleQueue()
        self._handler_pending = 0  # submitted, not yet handled (under _pending_lock)
        self._pending_lock = threading.Lock()
        self._handler_thread = threading.Thread(target=self._handler_loop,
                                                name="cuas-src-handler", daemon=True)
        self._workers = {a.array_id: _Worker(self, a) for a in arrays}
        self._subs: list[Any] = []
        self._array_prefix = arrays_prefix(site)
        self._unknown_lock = threading.Lock()
        self._unknown = 0
        self._unknown_ids: set[str] = set()

    def start(self) -> None:
        """Declare the subscribers and start the worker threads."""
        keys = [audio_key(self.site, aid) for aid in self._workers] if self.arrays_only \
            else [audio_key(self.site, "*")]
        for key in keys:
            self._subs.append(self.session.declare_subscriber(key, self._on_audio))
        self._subs.append(self.session.liveliness().declare_subscriber(
            f"{alive_key(self.site, '*')}/**", self._on_alive, history=True))
        self._handler_thread.start()
        for w in self._workers.values():
            w.thread.start()

    def submit(self, w: _Worker, geometry: ArrayGeometry, d: Delivery) -> None:
        """Queue one delivery of array `w` for the handler thread (w holds a slot)."""
        with self._pending_lock:
            self._handler_pending += 1
        self._handler_q.put((w, geometry, d))

    def _handler_loop(self) -> None:
        """The one thread that runs the handler, every array's deliveries in arrival order;
        after the stop, what is still queued is counted unprocessed_at_stop, not handled."""
        while True:
            item = self._handler_q.get()
            if item is None:
                return
            w, geometry, d = item
            try:
                if self.stopping.is_set():
                    w.stream.counters.unprocessed_at_stop += 1
                else:
                    self.handler(geometry, d)
            except Exception:  # noqa: BLE001 - a bad step must not stop the stream
                w.stream.counters.handler_errors += 1
                _log.exception("array=%s handler failed", w.spec.array_id)
            finally:
                with self._pending_lock:
                    self._handler_pending -= 1
                w.slots.release()

    def _idle(self) -> bool:
        """Nothing queued for any array, nothing waiting at or in the handler."""
        with self._pending_lock:
            if self._handler_pending:
                return False
        return all(w.q.empty() or not w.thread.is_alive() for w in self._workers.values())

    def _key_parts(self, key: str) -> list[str]:
        return key[len(self._array_prefix):].split("/") \
            if key.startswith(self._array_prefix) else [""]

    def _on_audio(self, sample: zenoh.Sample) -> None:
        t = self.clock()
        aid = self._key_parts(str(sample.key_expr))[0]
        w = self._workers.get(aid)
        if w is None:
            with self._unknown_lock:
                self._unknown = min(self._unknown + 1, COUNTER_MAX)
                if len(self._unknown_ids) < UNKNOWN_IDS_KEPT:
                    self._unknown_ids.add(aid[:64])
            return
        info = sample.source_info
        source = "" if info is None else source_name(info.source_id)
        size = len(sample.payload)
        if w.admit(source, size, t):
            w.put("audio", sample.payload.to_bytes(), t, size)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = self._key_parts(str(sample.key_expr))
        w = self._workers.get(parts[0])
        if w is not None and len(parts) >= 2 and parts[1] == "alive":
            w.token("/".join(parts[2:]), sample.kind == zenoh.SampleKind.PUT, self.clock())

    def simulated(self, array_id: str) -> bool | None:
        """Whether the array's node says its audio is simulated (None: no `info` reply yet)."""
        return self._workers[array_id].simulated

    def geometry(self, array_id: str) -> ArrayGeometry | None:
        """The array's geometry (configured or from `info`), None until known."""
        return self._workers[array_id].geometry

    def owner(self, array_id: str) -> str | None:
        """The source that owns the array's stream (`<zid>-<eid>`, "" anonymous, None yet)."""
        w = self._workers[array_id]
        with w.lock:
            return w.owner

    def counters(self) -> dict[str, dict[str, Any]]:
        """Per-array counter dicts (a snapshot)."""
        out = {}
        for aid, w in self._workers.items():
            with w.lock:
                out[aid] = w.stream.counters.as_dict()
        return out

    def site_counters(self) -> dict[str, Any]:
        """Counters not of one array: unknown_array (chunks on an id not configured) and
        up to UNKNOWN_IDS_KEPT of those ids."""
        with self._unknown_lock:
            return {"unknown_array": self._unknown,
                    "unknown_array_ids": sorted(self._unknown_ids)}

    def close(self, timeout_s: float = 5.0, drain_s: float = 0.0) -> None:
        """Undeclare subscribers, stop and join the workers (idempotent).

        `drain_s`: first let the workers process what has already arrived, for at most this
        long (s; 0: stop at once), so `unprocessed_at_stop` counts a backlog the consumer
        could not clear, not the chunks in flight when the stop came."""
        if self.stopping.is_set():
            return
        for s in self._subs:
            with contextlib.suppress(zenoh.ZError):
                s.undeclare()
        self._subs.clear()
        deadline = time.monotonic() + max(0.0, float(drain_s))
        while time.monotonic() < deadline and not self._idle():
            time.sleep(0.01)
        self.stopping.set()
        for w in self._workers.values():
            if w.thread.is_alive():
                w.thread.join(timeout_s)
            w.stream.counters.unprocessed_at_stop += sum(
                1 for kind, _, _ in list(w.q.queue) if kind == "audio")
        self._handler_q.put(None)  # after the workers: what they queued is counted first
        if self._handler_thread.is_alive():
            self._handler_thread.join(timeout_s)
