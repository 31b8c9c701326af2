"""A mic node on zenoh: audio chunks, a liveliness token and the `info` queryable.

Key expressions (built by adapters.zenoh_keys), `<site>`/`<array>` from the config:

    cuas/<site>/array/<array>/audio   chunks (adapters.wire payloads)
    cuas/<site>/array/<array>/info    queryable: geometry + fs + sample format + whether the
                                      audio is simulated (`simulated`: true/false) as JSON
    cuas/<site>/array/<array>/alive/<source>   liveliness token while the node runs

Ownership (adapters.zenoh_source): every put carries zenoh's `source_info` (the
publisher's entity id: session zid + entity id, and a sequence number) and the token's
last chunk names the same source (`source_name`), so a receiver knows which publisher
a chunk came from and whether that publisher is still alive. Chunks are wire version 2
(CRC-32; adapters.wire).

`MicNodePublisher.play` plays an (M, N) recording as 20 ms chunks paced on an
absolute schedule (chunk i leaves at start + (i+1) * chunk / speed, the time
its last frame would have been captured), so pacing never drifts. A real
capture loop calls `publish_chunk` for each block it reads.

Capture times: `play` stamps chunk c with capture_time_ns = the UTC (system
clock) at which play started plus its frame offset / fs / speed, i.e. the real
UTC at which its first frame is played out; a receiver takes the stream's UTC
clock from these stamps (adapters.clock.StreamClock.from_chunk).

Glossary: M microphones, N frames of a recording, n frames in a chunk.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from adapters.types import ArrayGeometry, AudioChunk
from adapters.wire import FORMAT_CODES, WIRE_VERSION, encode_chunk
from adapters.zenoh_keys import alive_token_key, audio_key, check_key_name, info_key, source_name

DEFAULT_CHUNK_FRAMES = 960


@dataclass(frozen=True)
class PlayStats:
    """What `play` did.

    Attributes:
        chunks: chunks published.
        frames: frames published.
        max_late_s: worst lateness of a chunk against its schedule, s (0 if never late).
        wall_s: wall time of the play, s.
    """

    chunks: int
    frames: int
    max_late_s: float
    wall_s: float


class MicNodePublisher:
    """Publishes one array's audio on an open zenoh session.

    Args:
        session: an open zenoh session (the caller owns and closes it).
        site: site name (key-expression chunk).
        geometry: the array; its `array_id` and `fs` go into keys and headers.
        sample_format: wire sample format, "int16" (default), "float32" or "int32".
        chunk_frames: frames per chunk (960 = 20 ms at 48 kHz).
        extra_info: more JSON fields for the `info` reply (e.g. site position).
        simulated: the audio is simulated (the `info` reply's `simulated` field; receivers
            mark the targets as simulated, e.g. ADSB_FLAGS_SIMULATED).
        wire_version: wire format of `publish_chunk` (default 2, with CRC-32; 1 for a
            receiver that predates it).
    """

    def __init__(self, session: zenoh.Session, site: str, geometry: ArrayGeometry, *,
                 sample_format: str = "int16", chunk_frames: int = DEFAULT_CHUNK_FRAMES,
                 extra_info: dict[str, object] | None = None,
                 simulated: bool = False, wire_version: int = WIRE_VERSION) -> None:
        if sample_format not in FORMAT_CODES:
            raise ValueError(f"sample_format {sample_format!r} not one of {sorted(FORMAT_CODES)}")
        if chunk_frames < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
        self.site = check_key_name("site", site)
        self.geometry = geometry
        check_key_name("array", geometry.array_id)
        self.sample_format = sample_format
        self.wire_version = int(wire_version)
        self.chunk_frames = int(chunk_frames)
        info: dict[str, object] = geometry.to_json_dict() | {
            "sample_format": sample_format, "chunk_frames": self.chunk_frames,
            "simulated": bool(simulated),
        } | dict(extra_info or {})
        self._session = session
        # BLOCK: a slow subscriber slows the node down instead of losing audio. Not express:
        # zenoh batches what is queued (its batching time limit is about a millisecond,
        # against 20 ms chunks), and per-message sends were the larger cost of 64 arrays
        # on one machine (cuas bench --suite live --arrays 64, 2 workers: the router 0.33
        # -> 0.13 cores, each worker's zenoh rx threads 0.21 -> 0.10, the publishing
        # process 0.22 -> 0.07; docs/performance.md). Real-time priority over the tracks
        # and queries.
        self._pub = session.declare_publisher(audio_key(site, geometry.array_id),
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              priority=zenoh.Priority.REAL_TIME, express=False)
        self.source_id = self._pub.id
        self.source = source_name(self.source_id)
        # the reply names its publisher: a receiver takes geometry only from the owner
        self._info = json.dumps(info | {"source": self.source})
        self._queryable = session.declare_queryable(info_key(site, geometry.array_id),
                                                    self._on_query)
        self._token = session.liveliness().declare_token(
            alive_token_key(site, geometry.array_id, self.source))
        self._sn = 0
        self._seq = 0
        self._closed = False

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(info_key(self.site, self.geometry.array_id), self._info)

    def publish_chunk(self, chunk: AudioChunk) -> None:
        """Encode and put one chunk (seq and first_sample as given)."""
        self.publish_raw(encode_chunk(chunk, self.sample_format, self.wire_version))

    def publish_raw(self, payload: bytes) -> None:
        """Put an already-encoded (or deliberately malformed) payload on the audio key,
        with this publisher's source info."""
        self._sn = (self._sn + 1) % (1 << 32)
        self._pub.put(payload, source_info=zenoh.SourceInfo(self.source_id, self._sn))

    def play(self, audio: np.ndarray, *, speed: float = 1.0, loop: bool = False,
             first_sample: int = 0, stop: threading.Event | None = None,
             clock: Callable[[], float] = time.monotonic,
             on_chunk: Callable[[int], None] | None = None) -> PlayStats:
        """Play `audio` (M, N) float32 as chunks at `speed` x real time.

        Frames keep their absolute index: chunk c covers [first_sample + c*n, ...).
        With `loop`, the recording repeats and the index keeps counting up.
        Returns when the audio ends (or `stop` is set).

        Raises:
            ValueError: audio not (M, N) with M = the geometry's mics, or speed <= 0.
        """
        audio = np.asarray(audio, dtype=np.float32)
        if audio.ndim != 2 or audio.shape[0] != self.geometry.n_mics or audio.shape[1] < 1:
            raise ValueError(f"audio must be (M={self.geometry.n_mics}, N>=1), got {audio.shape}")
        if not speed > 0 or not np.isfinite(speed):
            raise ValueError(f"speed must be a positive finite factor, got {speed!r}")
        fs = self.geometry.fs
        n_total = audio.shape[1]
        t_start = clock()
        utc_start_ns = time.time_ns()
        max_late = 0.0
        c = 0
        frames = 0
        pos = 0
        while stop is None or not stop.is_set():
            if pos >= n_total:
                if not loop:
                    break
                pos = 0
            block = audio[:, pos:pos + self.chunk_frames]
            due = t_start + (frames + block.shape[1]) / fs / speed
            wait = due - clock()
            if wait > 0:
                if stop is not None:
                    if stop.wait(wait):
                        break
                else:
                    time.sleep(wait)
            else:
                max_late = max(max_late, -wait)
            n_abs = first_sample + frames
            capture_ns = utc_start_ns + round(frames / fs / speed * 1e9)
            self.publish_chunk(AudioChunk(self.geometry.array_id, self._seq, n_abs, capture_ns,
                                          fs, block))
            self._seq = (self._seq + 1) % (1 << 32)
            frames += block.shape[1]
            pos += block.shape[1]
            c += 1
            if on_chunk is not None:
                on_chunk(c)
        return PlayStats(chunks=c, frames=frames, max_late_s=max_late, wall_s=clock() - t_start)

    def close(self) -> None:
        """Undeclare the token (peers see the node leave), the queryable and the publisher."""
        if self._closed:
            return
        self._closed = True
        for ent in (self._token, self._queryable, self._pub):
            with contextlib.suppress(zenoh.ZError):
                ent.undeclare()

    def __enter__(self) -> MicNodePublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
