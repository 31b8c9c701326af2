"""SBS-1 feed: a real TCP client parses MSG,1/3/4 lines; clients come and go."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from mavlink_helpers import P0, SITE, V0, at

from adapters.clock import Utc
from gcs_plugin.cues.geo import array_to_enu, enu_to_geodetic
from gcs_plugin.cues.sbs import SbsCueSink, parse_sbs_line
from gcs_plugin.cues.track_stream import straight_flight


def _read_lines(sock: socket.socket, sink: SbsCueSink, seconds: float) -> list[str]:
    sock.settimeout(0.02)
    buf = b""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sink.tick(at(0.0))
        try:
            data = sock.recv(65536)
            if not data:
                break
            buf += data
        except TimeoutError:
            pass
    return [ln for ln in buf.decode("ascii").split("\r\n") if ln]


def test_sbs_client_parses_position_and_velocity():
    sink = SbsCueSink(SITE, port=0, rate_hz=2.0)
    # the first confirmed track (t = 0.5 s) is sent at now = its UTC: 2023-11-14T22:13:20.250Z
    stream = straight_flight(SITE, P0, V0, duration_s=3.0, tentative_s=0.5,
                             utc0=Utc.from_s(1_700_000_000.25 - 0.5))
    client = socket.create_connection(("127.0.0.1", sink.port), timeout=2)
    try:
        sink.tick(at(0.0))
        for a, tr in stream.items:
            sink.on_track(a, tr, tr.utc)
        lines = _read_lines(client, sink, 0.3)
    finally:
        client.close()
        sink.close()
    rows = [parse_sbs_line(ln) for ln in lines]
    kinds = [r["type"] for r in rows]
    assert kinds[0] == "1" and rows[0]["callsign"] == "CUAS0001"
    assert kinds.count("3") == kinds.count("4") == 6  # 2 Hz over t in [0.5, 3.0]
    assert {r["hex"] for r in rows} == {"F0C000"}
    assert rows[0]["date_gen"] == "2023/11/14" and rows[0]["time_gen"] == "22:13:20.250"
    pos = [r for r in rows if r["type"] == "3"]
    lat, lon, alt = enu_to_geodetic(P0 + V0 * 0.5, SITE)
    assert abs(float(pos[0]["lat"]) - float(lat)) < 1e-7
    assert abs(float(pos[0]["lon"]) - float(lon)) < 1e-7
    assert abs(float(pos[0]["altitude_ft"]) * 0.3048 - float(alt)) < 0.3048
    vel = [r for r in rows if r["type"] == "4"][0]
    ve, vn, vu = array_to_enu(V0, SITE)
    assert abs(float(vel["ground_speed_kt"]) * 1852 / 3600 - np.hypot(ve, vn)) < 0.06
    assert abs(float(vel["track_deg"]) - np.degrees(np.arctan2(ve, vn)) % 360) < 0.06
    assert abs(float(vel["vertical_rate_fpm"]) - vu / 0.3048 * 60) < 0.6


def test_clients_come_and_go_and_tentative_gives_nothing():
    sink = SbsCueSink(SITE, port=0, rate_hz=10.0)
    try:
        quiet = straight_flight(SITE, P0, V0, duration_s=1.0, tentative_s=99.0)
        c1 = socket.create_connection(("127.0.0.1", sink.port), timeout=2)
        sink.tick(at(0.0))
        for a, tr in quiet.items:
            sink.on_track(a, tr, tr.utc)
        assert _read_lines(c1, sink, 0.1) == []
        c1.close()
        stream = straight_flight(SITE, P0, V0, duration_s=1.0, tentative_s=0.0, track_id=2)
        for a, tr in stream.items[:3]:
            sink.on_track(a, tr, tr.utc)  # c1 is gone: must not raise
        c2 = socket.create_connection(("127.0.0.1", sink.port), timeout=2)
        sink.tick(at(0.0))
        for a, tr in stream.items[3:]:
            sink.on_track(a, tr, tr.utc)
        lines = _read_lines(c2, sink, 0.2)
        c2.close()
        assert sink.n_clients <= 1
    finally:
        sink.close()
    assert lines and all(parse_sbs_line(ln)["type"] in ("3", "4") for ln in lines)


def test_bad_lines_and_bad_settings():
    with pytest.raises(ValueError, match="22 fields"):
        parse_sbs_line("MSG,3,1")
    with pytest.raises(ValueError, match="rate_hz"):
        SbsCueSink(SITE, port=0, rate_hz=0.0)


def test_simulated_stream_says_so_in_the_callsign_and_counters_count():
    sink = SbsCueSink(SITE, port=0, rate_hz=2.0)
    stream = straight_flight(SITE, P0, V0, duration_s=1.0, tentative_s=0.0)
    client = socket.create_connection(("127.0.0.1", sink.port), timeout=2)
    try:
        sink.tick(at(0.0))
        sink.on_stream("rig1", True)
        for a, tr in stream.items:
            sink.on_track(a, tr, tr.utc)
        lines = _read_lines(client, sink, 0.3)
        counters = sink.counters()["sbs"]
    finally:
        client.close()
        sink.close()
    rows = [parse_sbs_line(ln) for ln in lines]
    assert rows[0]["type"] == "1" and rows[0]["callsign"] == "SIM0001"
    assert counters["clients_accepted"] == 1 and counters["clients"] == 1
    assert counters["lines_sent"] == len(rows)
