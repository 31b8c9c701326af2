"""MavlinkCueSink on loopback: MAVSDK transponder as the GCS, pymavlink as a raw listener."""

from __future__ import annotations

import time

import mavsdk
import numpy as np
import pytest
from mavlink_helpers import (
    P0,
    SITE,
    V0,
    UdpPeer,
    at,
    flight_truth,
    settle,
    subscribe_transponder,
    vehicle_heartbeat,
)
from pymavlink.dialects.v20 import common as mavlink2

from gcs_plugin.cues.geo import enu_to_geodetic, geodetic_to_enu
from gcs_plugin.cues.mavlink.config import MavlinkConfig
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.track_stream import straight_flight
from gcs_plugin.types import TrackStatus

SIGMA = 0.3


def _play(sink, stream, peer=None, realtime_s: float = 0.0):
    for array_id, tr in stream.items:
        sink.on_track(array_id, tr, tr.utc + 0.15)
        sink.tick(tr.utc + 0.15)
        if peer is not None:
            peer.poll()
        if realtime_s:
            time.sleep(realtime_s)


def test_mavsdk_transponder_reads_back_what_was_sent_and_it_matches_truth():
    peer_port = None
    cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    gcs = mavsdk.Mavsdk(cfg)
    # bind a free port for MAVSDK: find one with a throwaway peer
    probe = UdpPeer()
    peer_port = probe.port
    probe.close()
    assert gcs.add_any_connection(f"udpin://127.0.0.1:{peer_port}") == \
        mavsdk.ConnectionResult.SUCCESS
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer_port}", simulated=True),
                          SITE)
    got = []
    stream = straight_flight(SITE, P0, V0, duration_s=4.0, sigma_m=SIGMA, noise_seed=3)
    sent = []
    try:
        # heartbeats first so that MAVSDK discovers the system, then subscribe
        _tp = subscribe_transponder(  # kept alive: it holds the subscription
            gcs, sink.tick, at(-2.0), 40, got)
        orig_send = sink.link.send

        def spy(msg, *a, **kw):
            if msg.get_type() == "ADSB_VEHICLE":
                sent.append(msg)
            return orig_send(msg, *a, **kw)

        sink.link.send = spy  # type: ignore[method-assign]
        _play(sink, stream, realtime_s=0.01)
        time.sleep(0.3)
    finally:
        sink.close()
        gcs.destroy()
    assert len(sent) >= 10
    assert len(got) >= len(sent) - 2  # UDP on loopback: at most a couple lost
    by_pos = {(m.lat, m.lon): m for m in sent}
    truth_t = {}
    for _a, tr in stream.items:
        if tr.status == TrackStatus.CONFIRMED:
            lat, lon, alt = enu_to_geodetic(tr.x[:3], SITE)
            truth_t[(round(float(lat) * 1e7), round(float(lon) * 1e7))] = tr.t
    for v in got:
        key = (round(v.latitude_deg * 1e7), round(v.longitude_deg * 1e7))
        m = by_pos[key]
        assert abs(v.latitude_deg - m.lat * 1e-7) < 1e-7
        assert abs(v.longitude_deg - m.lon * 1e-7) < 1e-7
        assert abs(v.absolute_altitude_m - m.altitude / 1000.0) < 0.01
        assert v.icao_address == 0xF0C000 and v.callsign == "CUAS0001"
        assert int(v.emitter_type) == mavlink2.ADSB_EMITTER_TYPE_UAV
        # within the track's error of the truth at the estimate's time
        t = truth_t[key]
        p = geodetic_to_enu(v.latitude_deg, v.longitude_deg, v.absolute_altitude_m, SITE)
        err = np.abs(p - flight_truth(t))
        assert np.all(err < 4 * SIGMA + 0.02), (t, err)
        assert abs(v.horizontal_velocity_m_s - np.hypot(V0[0], V0[1])) < 0.01
        assert abs(v.vertical_velocity_m_s - V0[2]) < 0.01


def test_wire_fields_rate_heartbeat_and_lifecycle():
    peer = UdpPeer()
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}", simulated=True),
                          SITE)
    stream = straight_flight(SITE, P0, V0, duration_s=5.0, tentative_s=0.5)
    try:
        _play(sink, stream, peer)
        # after deletion: ticks go on, only heartbeats follow
        for k in range(30):
            sink.tick(at(6.0 + 0.1 * k))
        settle(peer)
    finally:
        sink.close()
        peer.close()
    hbs = peer.of_type("HEARTBEAT")
    adsb = peer.of_type("ADSB_VEHICLE")
    assert all(h.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
               and h.autopilot == mavlink2.MAV_AUTOPILOT_INVALID for h in hbs)
    assert all(h.get_srcSystem() == 200 and h.get_srcComponent() == 191 for h in hbs)
    # heartbeats at 1 Hz of caller time: 0.15 .. 8.95 s -> 9
    assert len(hbs) == 9
    # 4 Hz while confirmed: t in [0.5, 5.0] -> 4.5 s -> 18 or 19 messages
    assert 18 <= len(adsb) <= 19
    first = adsb[0]
    lat, lon, alt = enu_to_geodetic(flight_truth(0.5), SITE)
    assert first.lat == round(float(lat) * 1e7) and first.lon == round(float(lon) * 1e7)
    assert first.altitude == round(float(alt) * 1000)
    assert first.altitude_type == mavlink2.ADSB_ALTITUDE_TYPE_GEOMETRIC
    ve, vn = (V0[0] * np.cos(np.radians(30)) + V0[1] * np.sin(np.radians(30)),
              -V0[0] * np.sin(np.radians(30)) + V0[1] * np.cos(np.radians(30)))
    assert first.heading == round(np.degrees(np.arctan2(ve, vn)) % 360 * 100)
    assert first.hor_velocity == round(np.hypot(ve, vn) * 100)
    assert first.ver_velocity == 50
    assert first.tslc == 0
    want = (mavlink2.ADSB_FLAGS_VALID_COORDS | mavlink2.ADSB_FLAGS_VALID_ALTITUDE
            | mavlink2.ADSB_FLAGS_VALID_HEADING | mavlink2.ADSB_FLAGS_VALID_VELOCITY
            | mavlink2.ADSB_FLAGS_VALID_CALLSIGN | mavlink2.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
            | mavlink2.ADSB_FLAGS_SIMULATED)
    assert all(m.flags == want for m in adsb)
    assert first.callsign == "CUAS0001"
    # nothing after the DELETED row (t = 5.1 s): the last ADSB is for t <= 5.0
    last_adsb_idx = max(i for i, m in enumerate(peer.msgs) if m.get_type() == "ADSB_VEHICLE")
    assert all(m.get_type() == "HEARTBEAT" for m in peer.msgs[last_adsb_idx + 1:])


def test_no_adsb_for_tentative_tracks_or_a_session_with_no_drone():
    peer = UdpPeer()
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}"), SITE)
    stream = straight_flight(SITE, P0, V0, duration_s=2.0, tentative_s=10.0)  # never confirmed
    try:
        _play(sink, stream, peer)
        for k in range(20):  # then a stretch with no tracks at all
            sink.tick(at(3.0 + 0.1 * k))
        settle(peer)
    finally:
        sink.close()
        peer.close()
    assert peer.of_type("HEARTBEAT")
    assert {m.get_type() for m in peer.msgs} == {"HEARTBEAT"}


def test_heading_flag_cleared_when_hovering_and_simulated_flag_off():
    peer = UdpPeer()
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}"), SITE)
    stream = straight_flight(SITE, P0, np.array([0.1, 0.0, 0.0]), duration_s=1.0,
                             tentative_s=0.0)
    try:
        _play(sink, stream, peer)
        settle(peer)
    finally:
        sink.close()
        peer.close()
    adsb = peer.of_type("ADSB_VEHICLE")
    assert adsb
    for m in adsb:
        assert not m.flags & mavlink2.ADSB_FLAGS_VALID_HEADING
        assert not m.flags & mavlink2.ADSB_FLAGS_SIMULATED
        assert m.flags & mavlink2.ADSB_FLAGS_VALID_COORDS


def test_use_vehicle_sysid_takes_the_first_vehicle_heard():
    peer = UdpPeer(sysid=1, compid=1)
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}",
                                        use_vehicle_sysid=True), SITE)
    stream = straight_flight(SITE, P0, V0, duration_s=2.0, tentative_s=0.0)
    try:
        sink.tick(at(0.0))
        settle(peer, 0.1)
        # a GCS heartbeat is not a vehicle
        peer.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS,
                                                     mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        time.sleep(0.05)
        sink.tick(at(0.05))
        assert sink.vehicle_sysid is None
        peer.send(vehicle_heartbeat())
        time.sleep(0.05)
        _play(sink, stream, peer)
        settle(peer)
    finally:
        sink.close()
        peer.close()
    assert sink.vehicle_sysid == 1
    adsb = peer.of_type("ADSB_VEHICLE")
    assert adsb and all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in adsb)


def test_unknown_array_site_is_a_clear_error():
    peer = UdpPeer()
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}"), {"rig1": SITE})
    stream = straight_flight(SITE, P0, V0, duration_s=0.5, tentative_s=0.0, array_id="rig9")
    try:
        with pytest.raises(ValueError, match="rig9"):
            _play(sink, stream)
    finally:
        sink.close()
        peer.close()


def test_tslc_is_the_age_on_the_one_clock_and_a_float_now_is_refused():
    """tslc = floor(now - track UTC): the caller's clock and the track's are both Utc."""
    peer = UdpPeer()
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}",
                                        adsb_rate_hz=100.0), SITE)
    stream = straight_flight(SITE, P0, V0, duration_s=1.0, tentative_s=0.0)
    (a, tr0), (_, tr1), (_, tr2) = stream.items[:3]
    try:
        sink.on_track(a, tr0, tr0.utc + 0.4)
        sink.on_track(a, tr1, tr1.utc + 1.7)   # an estimate 1.7 s old when sent
        sink.on_track(a, tr2, tr2.utc + 20.0)
        with pytest.raises(TypeError, match="Utc"):
            sink.on_track(a, tr2, 1_767_225_600.0)  # Unix seconds: refused
        with pytest.raises(TypeError, match="Utc"):
            sink.tick(tr2.t)  # stream seconds: refused
        settle(peer)
    finally:
        sink.close()
        peer.close()
    assert [m.tslc for m in peer.of_type("ADSB_VEHICLE")] == [0, 1, 20]


def test_simulated_flag_follows_the_stream_and_counters_count():
    peer = UdpPeer()
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}"), SITE)
    stream = straight_flight(SITE, P0, V0, duration_s=1.0, tentative_s=0.0)
    try:
        a, tr = stream.items[0]
        sink.on_track(a, tr, tr.utc)  # stream not (yet) known as simulated
        sink.on_stream(a, True)       # its mic node's info says simulated
        _, tr = stream.items[5]
        sink.on_track(a, tr, tr.utc)
        settle(peer)
        counters = sink.counters()["mavlink"]
    finally:
        sink.close()
        peer.close()
    flags = [m.flags & mavlink2.ADSB_FLAGS_SIMULATED for m in peer.of_type("ADSB_VEHICLE")]
    assert flags == [0, mavlink2.ADSB_FLAGS_SIMULATED]
    assert counters["sent_by_type"] == {"ADSB_VEHICLE": 2, "HEARTBEAT": 1}
    assert counters["adsb_sent"] == 2 and counters["signing_rejected"] == 0
