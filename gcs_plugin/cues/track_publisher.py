"""Tracks on zenoh: one JSON message per step on `cuas/<site>/tracks/<array>-<track_id>`.

Message fields (JSON object; numbers are float64 written exactly, NaN as null):

    site, array, track_id (0 = no track yet), key
    t_k        step centre time, s on the array clock
    estimate   raw position estimate x_hat [x, y, z] ENU m, null if not localized
    x          tracked state [x, y, z, vx, vy, vz] (m, m/s), null while there is no track
    P          its 6x6 covariance (rows), null while there is no track; t: its time, s
    status     "none" | "tentative" | "confirmed" | "coasting" | "deleted"
    W, alpha   the window used (s) and the feature weight
    Q, D, C_clo, xi, xi_bar   cues and temporal consistency
    localized, gap            whether the localizer ran / the window had missing samples
    t_out, L_i                output time and compute, s
    utc_k_ns, utc_out_ns      t_k and t_out in UTC, ns since the epoch (the stream's clock)
    utc_ns                    the track state's time `t` in UTC, ns (Track.utc)
    wall_time_ns              UTC ns when the message was made

`TrackListener` subscribes to every track of a site and keeps the messages
(tests, the e2e harness, a quick look: `python -m sim_harness.eval.e2e --listen`).
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from adapters.clock import Utc
from adapters.zenoh_keys import tracks_key
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.types import Track, TrackStatus


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _vec(a: np.ndarray) -> list[float] | None:
    arr = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        return None
    return [float(v) for v in arr]


def track_key_name(array_id: str, track_id: int) -> str:
    """The `<track>` part of the key: `<array>-<track_id>`."""
    return f"{array_id}-{track_id}"


def track_message(site: str, array_id: str, step: StepResult) -> dict[str, Any]:
    """The JSON-ready message of one step (see the module docstring)."""
    tr, est = step.track, step.estimate
    return {
        "site": site,
        "array": array_id,
        "track_id": int(tr.track_id),
        "key": tracks_key(site, track_key_name(array_id, tr.track_id)),
        "t_k": float(step.t_k),
        "estimate": _vec(est.p) if step.localized else None,
        "x": _vec(tr.x),
        "P": None if not np.all(np.isfinite(tr.P)) else np.asarray(tr.P, float).tolist(),
        "t": _num(tr.t),
        "status": tr.status.value,
        "W": float(est.W),
        "alpha": float(est.alpha),
        "Q": _num(step.cues.Q),
        "D": _num(step.cues.D),
        "C_clo": _num(step.cues.C_clo),
        "xi": _num(tr.xi),
        "xi_bar": _num(tr.xi_bar),
        "localized": bool(step.localized),
        "gap": bool(step.gap),
        "t_out": float(est.t_out),
        "L_i": float(est.L_i),
        "utc_k_ns": step.utc_k.ns,
        "utc_out_ns": step.utc_out.ns,
        "utc_ns": tr.require_utc().ns,
        "wall_time_ns": time.time_ns(),
    }


def track_from_message(msg: dict[str, Any]) -> Track:
    """Rebuild the `Track` of a message (NaN state while there is no track; utc from
    `utc_ns`, None in a message without it)."""
    x = np.full(6, np.nan) if msg.get("x") is None else np.asarray(msg["x"], dtype=np.float64)
    P = np.full((6, 6), np.nan) if msg.get("P") is None else np.asarray(msg["P"], dtype=np.float64)
    t = msg.get("t")
    return Track(track_id=int(msg["track_id"]), t=float(msg["t_k"] if t is None else t), x=x,
                 P=P, xi=float("nan") if msg.get("xi") is None else float(msg["xi"]),
                 xi_bar=float("nan") if msg.get("xi_bar") is None else float(msg["xi_bar"]),
                 status=TrackStatus(msg["status"]),
                 utc=None if msg.get("utc_ns") is None else Utc(int(msg["utc_ns"])))


class TrackPublisher:
    """Puts track messages on zenoh (declares one publisher per key, once).

    Args:
        session: open zenoh session (caller owns it). site: site name.
    """

    def __init__(self, session: zenoh.Session, site: str) -> None:
        self._session = session
        self.site = site
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()

    def publish(self, array_id: str, step: StepResult) -> dict[str, Any]:
        """Publish the step's message; returns it."""
        msg = track_message(self.site, array_id, step)
        key = msg["key"]
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                # not express: zenoh batches what is queued (about a millisecond at most),
                # one send per track was the larger cost at 64 arrays (docs/performance.md)
                pub = self._pubs[key] = self._session.declare_publisher(key)
        pub.put(json.dumps(msg, allow_nan=False))
        return msg

    def close(self) -> None:
        with self._lock:
            for p in self._pubs.values():
                try:
                    p.undeclare()
                except zenoh.ZError:
                    continue
            self._pubs.clear()


class TrackListener:
    """Collects every track message of a site (thread-safe list of dicts).

    Args:
        session: open zenoh session. site: site name.
        on_message: optional callback per message (runs on a zenoh thread: keep it short).
        keep: keep the messages in `messages` (False: only call `on_message`).
    """

    def __init__(self, session: zenoh.Session, site: str,
                 on_message: Callable[[dict[str, Any]], None] | None = None,
                 keep: bool = True) -> None:
        self.messages: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._on_message = on_message
        self._keep = keep
        self._sub = session.declare_subscriber(tracks_key(site, "**"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if self._on_message is not None:
            self._on_message(msg)
        if self._keep:
            with self._lock:
                self.messages.append(msg)

    def snapshot(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.messages)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()
