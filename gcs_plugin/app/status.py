"""The runners' status topic: one small JSON message per array at a low rate.

`cuas run` puts, every 1/rate_hz seconds ([status] in site.toml: gcs_plugin.app.config
StatusConfig), one message per array on `cuas/<site>/array/<array>/status`
(adapters.zenoh_keys.status_key), for an operator's view (`cuas view`) and anyone else:

    v             1 (STATUS_VERSION)
    site, array   names; seq: message number of this array (0, 1, ...)
    wall_time_ns  UTC ns when the message was made
    counters      chunks_in (delivered to the loop), chunks_lost (gaps + queue drops +
                  rejected), gap_frames, queued (received, not yet delivered), steps,
                  localized, gap_steps, confirmed_steps, stream_resets, pipeline_errors
    level_dbfs    RMS level of the first channel over the last SPEC_WINDOW_S, dBFS (null:
                  no audio yet)
    step          the newest step: t_k (s, array clock), W (s), alpha, Q, D, C_clo, xi_bar,
                  track_id, status ("none" | "tentative" | ...), localized; null before one
    latency_ms    the added latency so far: p50, p99 (null before a step)
    spec          spectrogram columns of the last SPEC_WINDOW_S of the first channel:
                  cols x bands uint8 (the band's mean-square power, 0 = SPEC_FLOOR_DB dBFS,
                  255 = 0 dBFS; a full-scale sine is -3 dBFS),
                  base64 row-major in `data`; `col_s` per column; `f_lo`, `f_hi` (Hz): the
                  log-spaced band edges' ends; null: no audio yet

A message is well under MAX_STATUS_BYTES (2 kB) with the default 48 bands.

The runner calls `ArrayStatus.on_chunk` / `on_step` from its array thread (a reference kept,
a few numbers copied: no computation); the spectrum and the JSON are made at the status
rate on the runner's main thread (`StatusPublisher.tick`).
"""

from __future__ import annotations

import base64
import collections
import contextlib
import json
import math
import threading
import time
from typing import Any

import numpy as np
import zenoh

from adapters.types import AudioChunk
from adapters.zenoh_keys import status_key
from gcs_plugin.loop.latency_stats import LatencyHistogram
from gcs_plugin.loop.pipeline import StepResult

STATUS_VERSION = 1
SPEC_WINDOW_S = 0.5
"""The audio a message summarises (level and spectrogram), s."""
SPEC_COLUMN_S = 0.1
"""One spectrogram column, s (SPEC_WINDOW_S / SPEC_COLUMN_S columns per message)."""
SPEC_FLOOR_DB = -120.0
"""dBFS of a band at quantized 0 (0 dBFS per band is 255)."""
SPEC_F_LO_HZ = 50.0
SPEC_F_HI_HZ = 12_000.0
"""The band edges' ends, Hz (the top is fs/2 when that is lower)."""
MAX_STATUS_BYTES = 2048


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def spectrogram_columns(x: np.ndarray, fs: int, bands: int, col_s: float = SPEC_COLUMN_S
                        ) -> tuple[np.ndarray, float, float]:
    """Log-band power spectrogram of one channel, quantized.

    Args:
        x: (N,) float samples, full-scale units. fs: Hz. bands: bands per column.
    Returns:
        (cols, bands) uint8 (0 = SPEC_FLOOR_DB dBFS, 255 = 0 dBFS), f_lo, f_hi (Hz).
    """
    n = max(int(round(col_s * fs)), 16)
    cols = len(x) // n
    f_hi = min(SPEC_F_HI_HZ, fs / 2.0)
    f_lo = min(SPEC_F_LO_HZ, f_hi / 4.0)
    if cols == 0:
        return np.zeros((0, bands), dtype=np.uint8), f_lo, f_hi
    frames = np.asarray(x[len(x) - cols * n:], dtype=np.float64).reshape(cols, n)
    win = np.hanning(n)
    # one-sided power per bin: a band's sum is its share of the mean square (Parseval)
    spec = np.abs(np.fft.rfft(frames * win, axis=1)) ** 2 * 2.0 / (n * np.sum(win * win))
    freqs = np.fft.rfftfreq(n, 1.0 / fs)
    edges = np.geomspace(f_lo, f_hi, bands + 1)
    idx = np.clip(np.searchsorted(freqs, edges), 0, len(freqs) - 1)
    out = np.empty((cols, bands))
    for b in range(bands):  # at least one bin per band (the nearest), low bands included
        lo, hi = idx[b], max(idx[b + 1], idx[b] + 1)
        out[:, b] = spec[:, lo:hi].sum(axis=1)
    db = 10.0 * np.log10(np.maximum(out, 1e-30))
    q = np.clip((db - SPEC_FLOOR_DB) / -SPEC_FLOOR_DB * 255.0, 0.0, 255.0)
    return np.round(q).astype(np.uint8), f_lo, f_hi


class ArrayStatus:
    """What one array's status message says, gathered as the runner goes (thread-safe).

    Args:
        array_id: the array. bands: spectrogram bands per column (8..128).
    """

    def __init__(self, array_id: str, bands: int = 48) -> None:
        if not 8 <= int(bands) <= 128:
            raise ValueError(f"status bands {bands!r}: expected 8..128")
        self.array_id = array_id
        self.bands = int(bands)
        self._lock = threading.Lock()
        self._audio: collections.deque[np.ndarray] = collections.deque()
        self._audio_frames = 0
        self._fs = 0
        self._step: StepResult | None = None
        self.seq = 0

    def on_chunk(self, chunk: AudioChunk) -> None:
        """Keep the chunk's first channel (a reference) while it is in the last SPEC_WINDOW_S."""
        ch = chunk.data[0]
        with self._lock:
            if chunk.fs != self._fs:
                self._audio.clear()
                self._audio_frames = 0
                self._fs = int(chunk.fs)
            self._audio.append(ch)
            self._audio_frames += len(ch)
            keep = int(SPEC_WINDOW_S * self._fs)
            while self._audio and self._audio_frames - len(self._audio[0]) >= keep:
                self._audio_frames -= len(self._audio.popleft())

    def on_step(self, step: StepResult) -> None:
        """Remember the newest step (a reference: its summary is made at `message` time, at
        the status rate, not on the per-step path)."""
        with self._lock:
            self._step = step

    def message(self, site: str, counters: dict[str, Any], latency: LatencyHistogram | None
                ) -> dict[str, Any]:
        """The status message now (see the module docstring); `counters`: the source's and
        the runner's counters of this array (one dict)."""
        with self._lock:
            parts = list(self._audio)
            fs = self._fs
            newest = self._step
            seq = self.seq
            self.seq += 1
        step = None if newest is None else _step_summary(newest)
        level: float | None = None
        spec: dict[str, Any] | None = None
        if parts and fs > 0:
            x = np.concatenate(parts)[-int(SPEC_WINDOW_S * fs):].astype(np.float64)
            rms = float(np.sqrt(np.mean(x * x))) if len(x) else 0.0
            level = round(20.0 * math.log10(max(rms, 1e-12)), 2)
            q, f_lo, f_hi = spectrogram_columns(x, fs, self.bands)
            spec = {"cols": int(q.shape[0]), "bands": self.bands, "col_s": SPEC_COLUMN_S,
                    "f_lo": f_lo, "f_hi": f_hi, "floor_db": SPEC_FLOOR_DB,
                    "data": base64.b64encode(q.tobytes()).decode("ascii")}
        lat = None
        if latency is not None and latency.n > 0:
            s = latency.summary_ms()
            lat = {"p50": s.get("p50"), "p99": s.get("p99")}
        c = counters
        lost = int(c.get("gaps", 0)) + int(c.get("queue_dropped", 0)) + \
            int(c.get("rejected_total", 0))
        return {
            "v": STATUS_VERSION, "site": site, "array": self.array_id, "seq": seq,
            "wall_time_ns": time.time_ns(),
            "counters": {"chunks_in": int(c.get("delivered", 0)), "chunks_lost": lost,
                         "gap_frames": int(c.get("gap_frames", 0)),
                         "queued": max(int(c.get("received", 0)) - int(c.get("delivered", 0))
                                       - int(c.get("queue_dropped", 0)), 0),
                         **{k: int(c.get(k, 0)) for k in (
                             "steps", "localized", "gap_steps", "confirmed_steps",
                             "stream_resets", "pipeline_errors")}},
            "level_dbfs": level, "step": step, "latency_ms": lat, "spec": spec,
        }


def _step_summary(step: StepResult) -> dict[str, Any]:
    """A step's window, cues and track status as the status message's `step` object."""
    tr, est = step.track, step.estimate
    return {"t_k": float(step.t_k), "W": float(est.W), "alpha": float(est.alpha),
            "Q": _num(step.cues.Q), "D": _num(step.cues.D), "C_clo": _num(step.cues.C_clo),
            "xi_bar": _num(tr.xi_bar), "track_id": int(tr.track_id),
            "status": tr.status.value, "localized": bool(step.localized)}


class StatusPublisher:
    """Puts every array's status on zenoh at `rate_hz` (call `tick` often; it publishes
    when one is due).

    Args:
        session: open zenoh session (caller owns it). site: site name.
        rate_hz: messages per array per second (0.1..10).
    """

    def __init__(self, session: zenoh.Session, site: str, rate_hz: float = 1.0) -> None:
        if not 0.1 <= float(rate_hz) <= 10.0:
            raise ValueError(f"status rate_hz {rate_hz!r}: expected 0.1..10")
        self._session = session
        self.site = site
        self.period_s = 1.0 / float(rate_hz)
        self._next_s = 0.0
        self._pubs: dict[str, Any] = {}
        self.sent = 0

    def due(self, now_s: float) -> bool:
        """Whether a round of messages is due at monotonic time `now_s` (and schedule the
        next one if so)."""
        if now_s < self._next_s:
            return False
        self._next_s = max(self._next_s + self.period_s, now_s)
        return True

    def publish(self, msg: dict[str, Any]) -> None:
        """Put one array's message on its status key."""
        key = status_key(self.site, str(msg["array"]))
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._session.declare_publisher(key)
        pub.put(json.dumps(msg, allow_nan=False, separators=(",", ":")))
        self.sent += 1

    def close(self) -> None:
        for p in self._pubs.values():
            with contextlib.suppress(zenoh.ZError):
                p.undeclare()
        self._pubs.clear()
