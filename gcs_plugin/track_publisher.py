"""Tracks on zenoh: one JSON message per step on `cuas/<site>/tracks/<array>-<track_id>`.

Message fields (JSON object; numbers are float64 written exactly, NaN as null):

    site, array, track_id (0 = no track yet), key
    t_k        step centre time, s on the array clock
    estimate   raw position estimate x_hat [x, y, z] ENU m, null if not localized
    x          tracked state [x, y, z, vx, vy, vz] (m, m/s), null while there is no track
    status     "none" | "tentative" | "confirmed" | "coasting" | "deleted"
    W, alpha   the window used (s) and the feature weight
    Q, D, C_clo, xi, xi_bar   cues and temporal consistency
    localized, gap            whether the localizer ran / the window had missing samples
    t_out, L_i                output time and compute, s
    wall_time_ns              UTC ns when the message was made

`TrackListener` subscribes to every track of a site and keeps the messages
(tests, the e2e harness, a quick look: `python -m sim_harness.e2e --listen`).
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from typing import Any

import numpy as np
import zenoh

from adapters.zenoh_publisher import tracks_key
from gcs_plugin.pipeline import StepResult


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
        "wall_time_ns": time.time_ns(),
    }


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
                pub = self._pubs[key] = self._session.declare_publisher(key, express=True)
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
    """Collects every track message of a site (thread-safe list of dicts)."""

    def __init__(self, session: zenoh.Session, site: str) -> None:
        self.messages: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(tracks_key(site, "**"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.messages.append(msg)

    def snapshot(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.messages)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()
