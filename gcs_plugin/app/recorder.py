"""Write what arrives on zenoh into session directories (adapters.session).

One session directory per *segment* of an array's stream: `OUT/<array>/` for
the first, then `OUT/<array>.2/`, `OUT/<array>.3/`, ... (a name already taken
on disk is skipped: the recorder never writes into an existing directory). A
new segment starts when

- the source says a new stream started (`Delivery.new_stream`: the stream's
  owner restarted; adapters.zenoh_source decides who the owner is, so chunks
  from another publisher never open a directory),
- a chunk starts more than `max_gap_s` after the end of the previous one
  (instead of writing that much silence), or
- the chunk's channel count or sample rate differs from the segment's.

At most `max_segments` directories per array per run (default 64): past that
the chunks that would open another are dropped and counted
(`segments_refused`, `chunks_dropped`), and one error line is logged.

Audio is streamed into `audio.wav` (gcs_plugin.app.wav_stream) as it arrives
(int16/int32 rounded and clipped like `adapters.session.write_session`, so a
published int16 session is recorded sample for sample). Gaps up to
`max_gap_s` are written as zeros and listed in `meta.toml` under
[recording].gaps as [start, stop) frame ranges of the recorded file. Frame 0
of the file is the first frame received ([recording].first_sample gives its
index on the node's stream).

Crash safety: `meta.toml` is written when a segment opens and rewritten
(atomically: a temporary file renamed over it) at every refresh, at least
every `refresh_s` (default 1 s) while audio arrives; the WAV header is
refreshed first, so meta.toml's [recording].frames never exceeds what the
header declares. A recorder killed with SIGKILL therefore leaves sessions
that `cuas replay` reads up to the last refresh; [recording].complete says
whether the segment was closed cleanly.

Glossary: M microphones, n frames in a chunk.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from adapters.clock import Utc
from adapters.logs import log_event
from adapters.session import AUDIO_FILE, META_FILE, SAMPLE_FORMATS, Site
from adapters.types import ArrayGeometry
from adapters.zenoh_source import Delivery
from gcs_plugin.app.wav_stream import WavStreamWriter

_log = logging.getLogger("cuas.record")

_ZEROS_BLOCK = 48000
DEFAULT_MAX_GAP_S = 2.0
DEFAULT_MAX_SEGMENTS = 64
DEFAULT_REFRESH_S = 1.0


def to_pcm(data: np.ndarray, sample_format: str) -> np.ndarray:
    """(M, n) float32 full-scale -> (n, M) array ready for soundfile in `sample_format`."""
    x = np.asarray(data, dtype=np.float64).T
    if sample_format == "int16":
        return np.clip(np.round(x * 32768.0), -32768, 32767).astype(np.int16)
    if sample_format == "int32":
        return np.clip(np.round(x * 2147483648.0), -2147483648, 2147483647).astype(np.int32)
    return x.astype(np.float32)


@dataclass
class _Segment:
    directory: Path
    geometry: ArrayGeometry
    wav: WavStreamWriter
    first_sample: int
    capture_time_ns: int
    index: int
    reason: str
    gaps: list[list[int]] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return self.wav.frames


@dataclass
class RecorderCounters:
    """What one array's recorder did (mutable, under the recorder's lock).

    Attributes:
        segments: directories opened. restarts: segments opened by a new stream.
        jumps: segments opened by a gap longer than max_gap_s. format_changes: segments
        opened by a channel count or fs change. segments_refused: segments not opened
        (max_segments reached). chunks_dropped: chunks not written (no segment open).
        refreshes: header + meta.toml refreshes. zero_frames: frames of zeros written.
    """

    segments: int = 0
    restarts: int = 0
    jumps: int = 0
    format_changes: int = 0
    segments_refused: int = 0
    chunks_dropped: int = 0
    refreshes: int = 0
    zero_frames: int = 0


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class SessionRecorder:
    """Records one array; `on_delivery` is a ZenohSource handler (runs on its worker thread).

    Args:
        out_dir: parent directory of the sessions.
        array_id: the array. site: its site. full_scale_pa: pascals at full scale.
        sample_format: "int16", "float32" or "int32".
        max_gap_s: a gap longer than this, s, starts a new segment instead of zero-filling.
        max_segments: at most this many session directories per run.
        refresh_s: rewrite the WAV header and meta.toml at least this often, s (monotonic).
        clock: monotonic clock for `refresh_s`, s.
    """

    def __init__(self, out_dir: Path, array_id: str, site: Site, full_scale_pa: float,
                 sample_format: str = "int16", max_gap_s: float = DEFAULT_MAX_GAP_S,
                 max_segments: int = DEFAULT_MAX_SEGMENTS,
                 refresh_s: float = DEFAULT_REFRESH_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if sample_format not in SAMPLE_FORMATS:
            raise ValueError(f"sample_format {sample_format!r} not one of {sorted(SAMPLE_FORMATS)}")
        if not 0.0 <= max_gap_s <= 3600.0:
            raise ValueError(f"max_gap_s {max_gap_s!r}: expected 0..3600 s")
        if not 1 <= max_segments <= 100_000:
            raise ValueError(f"max_segments {max_segments!r}: expected 1..100000")
        if not 0.01 <= refresh_s <= 3600.0:
            raise ValueError(f"refresh_s {refresh_s!r}: expected 0.01..3600 s")
        self.out_dir = Path(out_dir)
        self.array_id = array_id
        self.site = site
        self.full_scale_pa = float(full_scale_pa)
        self.sample_format = sample_format
        self.max_gap_s = float(max_gap_s)
        self.max_segments = int(max_segments)
        self.refresh_s = float(refresh_s)
        self.clock = clock
        self.sessions: list[Path] = []
        self.counters = RecorderCounters()
        self._cur: _Segment | None = None
        self._lock = threading.Lock()
        self._summaries: list[dict[str, Any]] = []
        self._last_refresh = clock()
        self._next_name = 1
        self._capped = False

    def _new_directory(self) -> Path:
        while True:
            n = self._next_name
            self._next_name += 1
            d = self.out_dir / (self.array_id if n == 1 else f"{self.array_id}.{n}")
            try:
                d.mkdir(parents=True)
                return d
            except FileExistsError:
                continue

    def _open(self, geometry: ArrayGeometry, d: Delivery, reason: str) -> _Segment | None:
        if len(self.sessions) >= self.max_segments:
            self.counters.segments_refused += 1
            self._capped = True
            log_event(_log, "segments_capped", logging.ERROR, array=self.array_id,
                      max_segments=self.max_segments, reason=reason,
                      what="chunks dropped until the recorder stops")
            return None
        directory = self._new_directory()
        wav = WavStreamWriter(directory / AUDIO_FILE, geometry.fs, geometry.n_mics,
                              self.sample_format)
        self.sessions.append(directory)
        self.counters.segments += 1
        seg = _Segment(directory, geometry, wav, d.chunk.first_sample, d.chunk.capture_time_ns,
                       len(self.sessions), reason)
        self._write_meta(seg, complete=False)
        log_event(_log, "segment_open", array=self.array_id, dir=str(directory), reason=reason)
        return seg

    def _reason(self, cur: _Segment | None, geometry: ArrayGeometry, d: Delivery) -> str:
        """Why this chunk starts a new segment ("" if it continues `cur`)."""
        c = d.chunk
        if cur is None:
            return "start"
        if d.new_stream:
            return "restart"
        if d.gap_frames > self.max_gap_s * cur.geometry.fs:
            return "jump"
        if (c.data.shape[0] != cur.geometry.n_mics or c.fs != cur.geometry.fs
                or geometry.fs != cur.geometry.fs or geometry.n_mics != cur.geometry.n_mics):
            return "format"
        if c.n_frames + d.gap_frames > cur.wav.room_frames:
            return "size"  # the 4 GiB RIFF limit: go on in a new segment
        return ""

    def on_delivery(self, geometry: ArrayGeometry, d: Delivery) -> None:
        """Append the chunk (zero-filling a short gap before it, or opening a new segment)."""
        with self._lock:
            c = d.chunk
            if self._capped:
                # no segment open since max_segments was reached: drop, count the attempts
                if d.new_stream or d.gap_frames > self.max_gap_s * geometry.fs:
                    self.counters.segments_refused += 1
                self.counters.chunks_dropped += 1
                return
            cur = self._cur
            reason = self._reason(cur, geometry, d)
            if reason and cur is not None:
                self._finish(cur)
                cur = self._cur = None
                if reason == "restart":
                    self.counters.restarts += 1
                elif reason == "jump":
                    self.counters.jumps += 1
                elif reason == "format":
                    self.counters.format_changes += 1
            if cur is None:
                if c.data.shape[0] != geometry.n_mics or c.fs != geometry.fs:
                    self.counters.chunks_dropped += 1
                    return
                cur = self._cur = self._open(geometry, d, reason)
                if cur is None:
                    self.counters.chunks_dropped += 1
                    return
            elif d.gap_frames > 0:
                start = cur.frames
                left = d.gap_frames
                while left > 0:
                    k = min(left, _ZEROS_BLOCK)
                    cur.wav.write(to_pcm(np.zeros((cur.geometry.n_mics, k), np.float32),
                                         self.sample_format))
                    left -= k
                self.counters.zero_frames += d.gap_frames
                cur.gaps.append([start, cur.frames])
            cur.wav.write(to_pcm(c.data, self.sample_format))
            if self.clock() - self._last_refresh >= self.refresh_s:
                self._refresh(cur)

    def refresh(self) -> None:
        """Rewrite the open segment's WAV header and meta.toml if `refresh_s` has passed
        (the recording loop calls it, so a stream that stops is refreshed too)."""
        with self._lock:
            if self._cur is not None and self.clock() - self._last_refresh >= self.refresh_s:
                self._refresh(self._cur)

    def _refresh(self, cur: _Segment) -> None:
        cur.wav.refresh()
        self._write_meta(cur, complete=False)
        self.counters.refreshes += 1
        self._last_refresh = self.clock()

    def _write_meta(self, cur: _Segment, complete: bool) -> None:
        g = cur.geometry
        frames = cur.wav.declared_frames
        gaps = [[a, min(b, frames)] for a, b in cur.gaps if a < frames]
        meta = {
            "array": {"id": self.array_id, "fs": g.fs, "sample_format": self.sample_format,
                      "mic_positions": g.mic_positions.tolist(),
                      "full_scale_pa": self.full_scale_pa},
            "site": {"name": self.site.name, "lat": float(self.site.lat),
                     "lon": float(self.site.lon), "alt_amsl": float(self.site.alt_amsl),
                     "yaw_deg": float(self.site.yaw_deg)},
            "scene": {"name": "recording", "source": "cuas record"},
            # UTC of the session's sample 0: the capture time of the first frame recorded
            "stream": {"utc_start": Utc(int(cur.capture_time_ns)).isoformat(9),
                       "simulated": False},
            "recording": {"first_sample": int(cur.first_sample),
                          "capture_time_ns": int(cur.capture_time_ns),
                          "frames": int(frames), "gaps": gaps,
                          "gap_frames": int(sum(b - a for a, b in gaps)),
                          "segment": cur.index, "reason": cur.reason,
                          "complete": complete,
                          "updated_utc": Utc.now().isoformat(3)},
        }
        _write_atomic(cur.directory / META_FILE, tomli_w.dumps(meta))

    def _finish(self, cur: _Segment) -> None:
        cur.wav.close()
        self._write_meta(cur, complete=True)
        g = cur.geometry
        self._summaries.append({"dir": str(cur.directory), "frames": cur.frames,
                                "seconds": round(cur.frames / g.fs, 3),
                                "gaps": len(cur.gaps), "reason": cur.reason})

    def close(self) -> list[dict[str, Any]]:
        """Close the open segment (final header and meta.toml); summaries of every segment."""
        with self._lock:
            if self._cur is not None:
                self._finish(self._cur)
                self._cur = None
            return list(self._summaries)

    def counters_dict(self) -> dict[str, int]:
        """A snapshot of the counters."""
        with self._lock:
            return dict(self.counters.__dict__)
