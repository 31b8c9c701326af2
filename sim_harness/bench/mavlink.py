"""`cuas bench --suite mavlink`: cost of the MAVLink cue path per track update.

Figures (medians over repeats, in one run):
- `on_track` of a confirmed track with ADSB due every call (geo conversion,
  ADSB_VEHICLE packing, signing off, tlog off, null transport), against the
  baseline of packing one prebuilt ADSB_VEHICLE with pymavlink alone;
- the same with MAVLink 2 signing on (baseline: unsigned on_track).

Profiled (cProfile): about 80 % of on_track is pymap3d's scalar
enu2geodetic/ecef2geodetic; packing and signing are a few percent.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from adapters.clock import DEFAULT_SESSION_UTC_START
from adapters.session import Site
from gcs_plugin.cues.mavlink.config import MavlinkConfig
from gcs_plugin.cues.mavlink.link import NullTransport
from gcs_plugin.cues.mavlink.signing import key_from_passphrase, write_signing_key
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.types import Track, TrackStatus
from sim_harness.bench.rows import BenchRow

_SITE = Site(name="bench", lat=47.397742, lon=8.545594, alt_amsl=488.0, yaw_deg=30.0)


def _per_call_us(fn, n: int, repeats: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(n):
            fn(k)
        times.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(times)


def _sink_us(cfg: MavlinkConfig, n: int, repeats: int) -> float:
    sink = MavlinkCueSink(cfg, _SITE, transport=NullTransport())
    P = np.eye(6) * 0.1
    x = np.array([10.0, 20.0, 30.0, 5.0, 1.0, 0.5])

    def call(k: int) -> None:
        t = k * 1.0  # 1 s apart: ADSB due on every call at 4 Hz
        utc = DEFAULT_SESSION_UTC_START + t
        sink.on_track("rig1", Track(1, t, x, P, 0.9, 0.9, TrackStatus.CONFIRMED, utc=utc), utc)

    try:
        return _per_call_us(call, n, repeats)
    finally:
        sink.close()


def bench(quick: bool) -> list[BenchRow]:
    n, repeats = (200, 3) if quick else (2000, 7)
    mav = mavlink2.MAVLink(None, srcSystem=200, srcComponent=191)
    msg = mavlink2.MAVLink_adsb_vehicle_message(0xF0C000, 473977420, 85455940, 1, 521000, 9000,
                                                500, 50, b"CUAS0001", 14, 0, 0x1DF, 0)
    base = _per_call_us(lambda k: msg.pack(mav), n, repeats)
    plain = _sink_us(MavlinkConfig(), n, repeats)
    with tempfile.TemporaryDirectory() as d:
        key = write_signing_key(Path(d) / "k.key", key_from_passphrase("bench"))
        signed = _sink_us(MavlinkConfig(signing_key_file=key), n, repeats)
    return [
        BenchRow("mavlink", "on_track confirmed -> ADSB_VEHICLE (unsigned)", plain, "us",
                 "pymavlink pack of one ADSB_VEHICLE", base,
                 "< 5000 us (10 Hz x 20 tracks in 10% of a core)", plain < 5000.0),
        BenchRow("mavlink", "on_track confirmed -> ADSB_VEHICLE (signed)", signed, "us",
                 "unsigned on_track", plain, "< 5000 us", signed < 5000.0),
    ]
