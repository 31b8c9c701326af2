"""Interceptor cue: FOLLOW_TARGET and a virtual GLOBAL_POSITION_INT at the ADSB position."""

from __future__ import annotations

import numpy as np
from mavlink_helpers import P0, SITE, V0, UdpPeer, at, settle
from pymavlink.dialects.v20 import common as mavlink2

from gcs_plugin.cues.geo import array_to_enu
from gcs_plugin.cues.mavlink.config import InterceptorConfig, MavlinkConfig
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.track_stream import straight_flight


def _run(inter: InterceptorConfig, stream):
    peer = UdpPeer()
    cfg = MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}", interceptor=inter)
    sink = MavlinkCueSink(cfg, SITE)
    try:
        for a, tr in stream.items:
            sink.on_track(a, tr, tr.utc)
            sink.tick(tr.utc)
            peer.poll()
        for k in range(30):
            sink.tick(at(10.0 + 0.1 * k))
        settle(peer)
    finally:
        sink.close()
        peer.close()
    return peer


def test_follow_target_and_virtual_system_match_adsb():
    stream = straight_flight(SITE, P0, V0, duration_s=3.0, tentative_s=0.5, sigma_m=0.4)
    peer = _run(InterceptorConfig(follow_target=True, virtual_systems=True,
                                  virtual_sysid_base=210, rate_hz=4.0), stream)
    adsb = peer.of_type("ADSB_VEHICLE")
    ft = peer.of_type("FOLLOW_TARGET")
    gpi = peer.of_type("GLOBAL_POSITION_INT")
    assert len(adsb) == len(ft) == len(gpi) >= 10
    ve, vn, vu = array_to_enu(V0, SITE)
    for a, f, g in zip(adsb, ft, gpi, strict=True):
        assert (f.lat, f.lon) == (a.lat, a.lon) == (g.lat, g.lon)
        assert abs(f.alt * 1000 - a.altitude) <= 1 and g.alt == a.altitude
        assert f.get_srcSystem() == g.get_srcSystem() == 210
        assert f.est_capabilities == 0b011
        assert np.allclose(f.vel, [vn, ve, -vu], atol=1e-5)
        assert np.allclose(f.position_cov, [0.16, 0.16, 0.16], atol=1e-5)
        assert g.vz == round(-vu * 100) < 0  # climbing: vz positive down is negative
        assert (g.vx, g.vy) == (round(vn * 100), round(ve * 100))
        assert g.relative_alt == round((g.alt / 1000 - SITE.alt_amsl) * 1000)
    vhb = [h for h in peer.of_type("HEARTBEAT") if h.get_srcSystem() == 210]
    assert vhb and all(h.autopilot == mavlink2.MAV_AUTOPILOT_INVALID for h in vhb)
    # the virtual system falls silent once the track is deleted (t > 3.1 s)
    last = max(i for i, m in enumerate(peer.msgs) if m.get_srcSystem() == 210)
    after = peer.msgs[last + 1:]
    assert len(after) >= 3  # 1 Hz heartbeats of the cue system over the 3 s of ticks
    assert all(m.get_srcSystem() == 200 and m.get_type() == "HEARTBEAT" for m in after)


def test_follow_target_only_comes_from_the_cue_system_and_nothing_when_off():
    stream = straight_flight(SITE, P0, V0, duration_s=1.0, tentative_s=0.0)
    peer = _run(InterceptorConfig(follow_target=True), stream)
    ft = peer.of_type("FOLLOW_TARGET")
    assert ft and all(f.get_srcSystem() == 200 for f in ft)
    assert not peer.of_type("GLOBAL_POSITION_INT")
    peer = _run(InterceptorConfig(), stream)
    assert not peer.of_type("FOLLOW_TARGET") and not peer.of_type("GLOBAL_POSITION_INT")
