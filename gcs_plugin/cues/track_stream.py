"""Track streams as JSON lines: what the MAVProxy module (and tests) can play without audio.

File format (UTF-8, one JSON object per line):

    {"kind": "header", "site": {"name", "lat", "lon", "alt_amsl", "yaw_deg"}, "simulated": bool}
    {"kind": "track", "array_id": str, "track_id": int, "t": s, "x": [6 floats],
     "P": [36 floats, row-major], "xi": float, "xi_bar": float, "status": "confirmed",
     "utc_ns": int (the state's UTC, ns; optional: default DEFAULT_SESSION_UTC_START + t)}

A player that replays a stream live (the MAVProxy module's `cuas play`) moves
the whole stream onto its own clock (`rebase`), so tslc and the gimbal lead are
those of a live feed.

`straight_flight` synthesises the stream of a target flying a straight line
at constant velocity (exact states, a fixed covariance, a tentative phase
then confirmed, then deleted): a known truth for tests and demos when no
recorded session is at hand. It is labelled synthetic wherever it is used.

Glossary: K tracks in a stream.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from adapters.clock import DEFAULT_SESSION_UTC_START, Utc
from adapters.session import Site
from gcs_plugin.loop.policy import STEP_RATE_HZ
from gcs_plugin.types import Track, TrackStatus

__all__ = ["TrackStream", "read_track_stream", "rebase", "straight_flight",
           "write_track_stream"]


@dataclass(frozen=True)
class TrackStream:
    """A site and its time-ordered tracks.

    Attributes:
        site: where the array is.
        simulated: whether the tracks come from simulated input.
        items: K (array_id, track) pairs in time order.
    """

    site: Site
    simulated: bool
    items: tuple[tuple[str, Track], ...]


def write_track_stream(path: str | Path, stream: TrackStream) -> Path:
    """Write a stream as JSON lines. Returns the path."""
    p = Path(path)
    s = stream.site
    lines = [json.dumps({"kind": "header", "simulated": stream.simulated,
                         "site": {"name": s.name, "lat": s.lat, "lon": s.lon,
                                  "alt_amsl": s.alt_amsl, "yaw_deg": s.yaw_deg}})]
    for array_id, tr in stream.items:
        lines.append(json.dumps({
            "kind": "track", "array_id": array_id, "track_id": int(tr.track_id),
            "t": float(tr.t), "x": np.asarray(tr.x, float).tolist(),
            "P": np.asarray(tr.P, float).reshape(-1).tolist(), "xi": float(tr.xi),
            "xi_bar": float(tr.xi_bar), "status": tr.status.value,
            "utc_ns": tr.require_utc().ns}))
    p.write_text("\n".join(lines) + "\n")
    return p


def read_track_stream(path: str | Path) -> TrackStream:
    """Read a JSON-lines track stream.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a line is malformed (the message names the line number).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such track stream")
    site: Site | None = None
    simulated = False
    items: list[tuple[str, Track]] = []
    for n, line in enumerate(p.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
            if obj.get("kind") == "header":
                st = obj["site"]
                site = Site(name=str(st["name"]), lat=float(st["lat"]), lon=float(st["lon"]),
                            alt_amsl=float(st["alt_amsl"]), yaw_deg=float(st.get("yaw_deg", 0)))
                simulated = bool(obj.get("simulated", False))
            elif obj.get("kind") == "track":
                x = np.asarray(obj["x"], dtype=np.float64)
                P = np.asarray(obj["P"], dtype=np.float64).reshape(6, 6)
                if x.shape != (6,):
                    raise ValueError(f"x must have 6 values, got {x.shape}")
                items.append((str(obj["array_id"]), Track(
                    track_id=int(obj["track_id"]), t=float(obj["t"]), x=x, P=P,
                    xi=float(obj["xi"]), xi_bar=float(obj["xi_bar"]),
                    status=TrackStatus(obj["status"]),
                    utc=Utc(int(obj["utc_ns"])) if "utc_ns" in obj
                    else DEFAULT_SESSION_UTC_START + float(obj["t"]))))
            else:
                raise ValueError(f"kind must be 'header' or 'track', got {obj.get('kind')!r}")
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
            raise ValueError(f"{p}:{n}: malformed track stream line ({exc})") from exc
    if site is None:
        raise ValueError(f"{p}: no header line with the site")
    return TrackStream(site=site, simulated=simulated, items=tuple(items))


def rebase(stream: TrackStream, utc_first: Utc) -> TrackStream:
    """The same stream with every track's UTC moved so that the first is `utc_first`
    (stream times and spacing kept)."""
    if not stream.items:
        return stream
    shift = utc_first.seconds_since(stream.items[0][1].require_utc())
    return TrackStream(site=stream.site, simulated=stream.simulated, items=tuple(
        (a, replace(tr, utc=tr.require_utc() + shift)) for a, tr in stream.items))


def straight_flight(site: Site, p0: np.ndarray, v: np.ndarray, duration_s: float,
                    rate_hz: float = STEP_RATE_HZ, tentative_s: float = 0.5, sigma_m: float = 0.3,
                    array_id: str = "rig1", track_id: int = 1,
                    simulated: bool = True, noise_seed: int | None = None,
                    utc0: Utc = DEFAULT_SESSION_UTC_START) -> TrackStream:
    """Synthetic stream: position p0 + v t (array frame, m and m/s) for t in [0, duration_s].

    The first `tentative_s` seconds are TENTATIVE, the rest CONFIRMED, and a final
    DELETED row ends the track. P = diag(sigma_m^2 x3, 0.25 x3). With `noise_seed`,
    each state's position gets N(0, sigma_m^2) noise per axis (an estimate with the
    error its covariance claims); without it the states are the truth. Track UTC =
    utc0 + t.
    """
    rng = np.random.default_rng(noise_seed) if noise_seed is not None else None
    if duration_s <= 0 or rate_hz <= 0:
        raise ValueError(f"duration_s and rate_hz must be > 0, got {duration_s}, {rate_hz}")
    p0 = np.asarray(p0, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    P = np.diag([sigma_m**2] * 3 + [0.25] * 3)
    n = int(round(duration_s * rate_hz)) + 1
    items: list[tuple[str, Track]] = []
    for k in range(n):
        t = k / rate_hz
        status = TrackStatus.TENTATIVE if t < tentative_s else TrackStatus.CONFIRMED
        noise = rng.normal(0.0, sigma_m, 3) if rng is not None else np.zeros(3)
        items.append((array_id, Track(track_id=track_id, t=t,
                                      x=np.concatenate([p0 + v * t + noise, v]),
                                      P=P, xi=0.9, xi_bar=0.9, status=status,
                                      utc=utc0 + t)))
    t_end = n / rate_hz
    items.append((array_id, Track(track_id=track_id, t=t_end,
                                  x=np.concatenate([p0 + v * t_end, v]), P=P, xi=0.0,
                                  xi_bar=0.0, status=TrackStatus.DELETED,
                                  utc=utc0 + t_end)))
    return TrackStream(site=site, simulated=simulated, items=tuple(items))
