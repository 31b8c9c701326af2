"""MAVLink 2 signing: signed cues verify with the key; unsigned input is ignored when required."""

from __future__ import annotations

import time

import pytest
from mavlink_helpers import P0, SITE, V0, UdpPeer, at, settle, vehicle_heartbeat
from pymavlink.dialects.v20 import common as mavlink2

from gcs_plugin.cues.mavlink.config import MavlinkConfig
from gcs_plugin.cues.mavlink.signing import key_from_passphrase, load_signing_key, write_signing_key
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.track_stream import straight_flight

KEY = key_from_passphrase("cuas test passphrase")


def _sink(tmp_path, port, require_signed, use_vehicle_sysid=True):
    key_file = write_signing_key(tmp_path / "mav.key", KEY)
    cfg = MavlinkConfig(url=f"udpout:127.0.0.1:{port}", signing_key_file=key_file,
                        require_signed=require_signed, use_vehicle_sysid=use_vehicle_sysid)
    return MavlinkCueSink(cfg, SITE)


def test_signed_cues_verify_and_a_wrong_key_rejects_them(tmp_path):
    good = UdpPeer(key=KEY, require_signed=True)
    bad = UdpPeer(key=key_from_passphrase("other"), require_signed=True)
    sink_a = _sink(tmp_path, good.port, require_signed=False)
    sink_b = _sink(tmp_path, bad.port, require_signed=False)
    stream = straight_flight(SITE, P0, V0, duration_s=1.0, tentative_s=0.0)
    try:
        for a, tr in stream.items:
            for s in (sink_a, sink_b):
                s.on_track(a, tr, tr.utc)
        settle(good)
        settle(bad)
    finally:
        sink_a.close()
        sink_b.close()
        good.close()
        bad.close()
    assert good.of_type("ADSB_VEHICLE") and good.of_type("HEARTBEAT")
    assert good.mav.signing.goodsig_count == len(good.msgs) > 0
    assert good.mav.signing.badsig_count == 0
    # every packet on the wire carries the 13-byte signature (incompat flag 0x01)
    assert all(p[2] & 0x01 and len(p) == 10 + p[1] + 2 + 13 for p in good.raw)
    assert bad.msgs == [] and bad.mav.signing.badsig_count == len(bad.raw) > 0


def test_unsigned_input_is_ignored_when_signing_is_required(tmp_path):
    peer = UdpPeer(sysid=1, compid=1, key=KEY)
    sink = _sink(tmp_path, peer.port, require_signed=True)
    try:
        sink.tick(at(0.0))
        settle(peer, 0.1)
        peer.send(vehicle_heartbeat(), sign=False)
        time.sleep(0.05)
        sink.tick(at(0.1))
        assert sink.vehicle_sysid is None
        assert sink.link.rejected == 1
        peer.send(vehicle_heartbeat(), sign=True)
        time.sleep(0.05)
        sink.tick(at(0.2))
        assert sink.vehicle_sysid == 1
    finally:
        sink.close()
        peer.close()


def test_unsigned_input_is_accepted_when_not_required(tmp_path):
    peer = UdpPeer(sysid=3, compid=1, key=KEY)
    sink = _sink(tmp_path, peer.port, require_signed=False)
    try:
        sink.tick(at(0.0))
        settle(peer, 0.1)
        peer.send(vehicle_heartbeat(), sign=False)
        time.sleep(0.05)
        sink.tick(at(0.1))
        assert sink.vehicle_sysid == 3
    finally:
        sink.close()
        peer.close()


def test_key_files(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexf = tmp_path / "hex.key"
    hexf.write_text(KEY.hex() + "\n")
    assert load_signing_key(raw) == KEY == load_signing_key(hexf)
    short = tmp_path / "short.key"
    short.write_bytes(b"abc")
    with pytest.raises(ValueError, match="32 raw bytes"):
        load_signing_key(short)
    with pytest.raises(FileNotFoundError):
        load_signing_key(tmp_path / "none.key")
    with pytest.raises(ValueError, match="signing_key_file"):
        MavlinkConfig(require_signed=True)
    assert mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN == 13
