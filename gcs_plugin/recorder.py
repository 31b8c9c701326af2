"""Write what arrives on zenoh into session directories (DESIGN section 6).

One session per array stream: `OUT/<array>/` for the first stream, then
`OUT/<array>.2/`, `OUT/<array>.3/`, ... after each publisher restart. Audio is
streamed into `audio.wav` as it arrives (int16/int32 rounded and clipped like
`adapters.session.write_session`, so a published int16 session is recorded
sample for sample); frames that never arrived are written as zeros and listed
in `meta.toml` under [recording].gaps as [start, stop) frame ranges of the
recorded file. Frame 0 of the file is the first frame received
([recording].first_sample gives its index on the node's stream).

Glossary: M microphones, n frames in a chunk.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf
import tomli_w

from adapters.clock import Utc
from adapters.session import AUDIO_FILE, META_FILE, SAMPLE_FORMATS, Site
from adapters.types import ArrayGeometry
from adapters.zenoh_source import Delivery

_ZEROS_BLOCK = 48000


def to_pcm(data: np.ndarray, sample_format: str) -> np.ndarray:
    """(M, n) float32 full-scale -> (n, M) array ready for soundfile in `sample_format`."""
    x = np.asarray(data, dtype=np.float64).T
    if sample_format == "int16":
        return np.clip(np.round(x * 32768.0), -32768, 32767).astype(np.int16)
    if sample_format == "int32":
        return np.clip(np.round(x * 2147483648.0), -2147483648, 2147483647).astype(np.int32)
    return x.astype(np.float32)


@dataclass
class _Stream:
    directory: Path
    geometry: ArrayGeometry
    file: sf.SoundFile
    first_sample: int
    capture_time_ns: int
    frames: int = 0
    gaps: list[list[int]] = field(default_factory=list)


class SessionRecorder:
    """Records one array; `on_delivery` is a ZenohSource handler (runs on its worker thread).

    Args:
        out_dir: parent directory of the sessions.
        array_id: the array. site: its site. full_scale_pa: pascals at full scale.
        sample_format: "int16", "float32" or "int32".
        max_gap_s: a gap longer than this starts a new session instead of zero-filling.
    """

    def __init__(self, out_dir: Path, array_id: str, site: Site, full_scale_pa: float,
                 sample_format: str = "int16", max_gap_s: float = 60.0) -> None:
        if sample_format not in SAMPLE_FORMATS:
            raise ValueError(f"sample_format {sample_format!r} not one of {sorted(SAMPLE_FORMATS)}")
        self.out_dir = Path(out_dir)
        self.array_id = array_id
        self.site = site
        self.full_scale_pa = float(full_scale_pa)
        self.sample_format = sample_format
        self.max_gap_s = float(max_gap_s)
        self.sessions: list[Path] = []
        self._cur: _Stream | None = None
        self._lock = threading.Lock()
        self._summaries: list[dict[str, Any]] = []

    def _open(self, geometry: ArrayGeometry, d: Delivery) -> _Stream:
        n = len(self.sessions) + 1
        directory = self.out_dir / (self.array_id if n == 1 else f"{self.array_id}.{n}")
        directory.mkdir(parents=True, exist_ok=True)
        f = sf.SoundFile(str(directory / AUDIO_FILE), "w", samplerate=geometry.fs,
                         channels=geometry.n_mics, subtype=SAMPLE_FORMATS[self.sample_format])
        self.sessions.append(directory)
        return _Stream(directory, geometry, f, d.chunk.first_sample, d.chunk.capture_time_ns)

    def on_delivery(self, geometry: ArrayGeometry, d: Delivery) -> None:
        """Append the chunk (zero-filling a gap before it)."""
        with self._lock:
            cur = self._cur
            too_long = d.gap_frames > self.max_gap_s * geometry.fs
            if cur is not None and (d.new_stream or too_long):
                self._finish(cur)
                cur = None
            if cur is None:
                cur = self._cur = self._open(geometry, d)
            elif d.gap_frames > 0:
                start = cur.frames
                left = d.gap_frames
                while left > 0:
                    k = min(left, _ZEROS_BLOCK)
                    cur.file.write(to_pcm(np.zeros((geometry.n_mics, k), np.float32),
                                          self.sample_format))
                    left -= k
                cur.frames += d.gap_frames
                cur.gaps.append([start, cur.frames])
            cur.file.write(to_pcm(d.chunk.data, self.sample_format))
            cur.frames += d.chunk.n_frames

    def _finish(self, cur: _Stream) -> None:
        cur.file.close()
        g = cur.geometry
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
                          "frames": int(cur.frames), "gaps": cur.gaps,
                          "gap_frames": int(sum(b - a for a, b in cur.gaps))},
        }
        (cur.directory / META_FILE).write_text(tomli_w.dumps(meta))
        self._summaries.append({"dir": str(cur.directory), "frames": cur.frames,
                                "seconds": round(cur.frames / g.fs, 3),
                                "gaps": len(cur.gaps)})

    def close(self) -> list[dict[str, Any]]:
        """Close the open session (writes its meta.toml); summaries of every session."""
        with self._lock:
            if self._cur is not None:
                self._finish(self._cur)
                self._cur = None
            return list(self._summaries)
