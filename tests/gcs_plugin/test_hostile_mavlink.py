"""Hostile MAVLink input on real loopback UDP sockets: foreign addresses, wrong keys.

127.0.0.2 is another address of the loopback range: a datagram from a socket bound there
is what another host's datagram looks like to the plugin.
"""

from __future__ import annotations

import socket
import time

from mavlink_helpers import SITE, UdpPeer, at, free_udp_port, settle, vehicle_heartbeat
from pymavlink.dialects.v20 import common as mavlink2

from gcs_plugin.cues.mavlink.config import MavlinkConfig, parse_mavlink_config
from gcs_plugin.cues.mavlink.link import MavutilTransport
from gcs_plugin.cues.mavlink.signing import key_from_passphrase, write_signing_key
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink

KEY = key_from_passphrase("cuas hostile test")


def _packet(sysid: int, key: bytes | None = None) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return bytes(vehicle_heartbeat().pack(mav))


def _from(host: str, packet: bytes, to: tuple[str, int]) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, 0))
        s.sendto(packet, to)
    finally:
        s.close()


def _tick(sink: MavlinkCueSink, t: float) -> None:
    time.sleep(0.05)
    sink.tick(at(t))


def test_udpout_reply_socket_is_bound_to_loopback_for_a_loopback_target():
    port = free_udp_port()
    tr = MavutilTransport(f"udpout:127.0.0.1:{port}")
    try:
        host, local = tr.local_address
        assert host == "127.0.0.1" and local > 0  # bound before anything was sent
    finally:
        tr.close()
    far = MavutilTransport("udpout:192.0.2.1:14550")  # TEST-NET-1: nothing is sent to it
    try:
        assert far.local_address is None or far.local_address[0] != "127.0.0.1"
    finally:
        far.close()


def test_a_heartbeat_from_another_address_does_not_set_the_vehicle_sysid():
    peer = UdpPeer(sysid=1, compid=1)
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}",
                                        use_vehicle_sysid=True), SITE)
    try:
        sink.tick(at(0.0))
        settle(peer, 0.1)
        addr = sink.link.transport.local_address
        assert addr[0] == "127.0.0.1"
        _from("127.0.0.2", _packet(66), addr)
        _tick(sink, 0.1)
        assert sink.vehicle_sysid is None
        c = sink.counters()["mavlink"]
        assert c["foreign_dropped"] == 1 and c["vehicle_sysid"] is None
        # the same heartbeat from the target (a different port on 127.0.0.1 is not it)
        _from("127.0.0.1", _packet(66), addr)
        _tick(sink, 0.2)
        assert sink.vehicle_sysid is None and sink.counters()["mavlink"]["foreign_dropped"] == 2
        peer.send(vehicle_heartbeat())
        _tick(sink, 0.3)
        assert sink.vehicle_sysid == 1
    finally:
        sink.close()
        peer.close()


def test_udpin_latches_only_from_the_configured_vehicle_address():
    port = free_udp_port()
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    cfg = parse_mavlink_config({"url": f"udpin:127.0.0.1:{port}", "use_vehicle_sysid": True,
                                "vehicle_address": f"127.0.0.1:{vehicle.getsockname()[1]}"})
    sink = MavlinkCueSink(cfg, SITE)
    try:
        _from("127.0.0.2", _packet(66), ("127.0.0.1", port))
        _tick(sink, 0.0)
        assert sink.vehicle_sysid is None and sink.sysid_refused == 1
        vehicle.sendto(_packet(3), ("127.0.0.1", port))
        _tick(sink, 0.1)
        assert sink.vehicle_sysid == 3
        assert sink.counters()["mavlink"]["sysid_refused"] == 1
    finally:
        sink.close()
        vehicle.close()


def test_udpin_without_a_vehicle_address_latches_nothing():
    port = free_udp_port()
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}", use_vehicle_sysid=True),
                          SITE)
    try:
        _from("127.0.0.1", _packet(3), ("127.0.0.1", port))
        _tick(sink, 0.0)
        assert sink.vehicle_sysid is None and sink.sysid_refused == 1
    finally:
        sink.close()


def test_a_configured_vehicle_sysid_is_used_from_the_start_and_never_changes():
    peer = UdpPeer(sysid=1, compid=1)
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}", vehicle_sysid=7,
                                        use_vehicle_sysid=True), SITE)
    try:
        sink.tick(at(0.0))
        settle(peer, 0.1)
        peer.send(vehicle_heartbeat())
        _tick(sink, 1.0)
        settle(peer, 0.1)
        assert sink.vehicle_sysid == 7
        hb = peer.of_type("HEARTBEAT")
        assert len(hb) >= 2 and all(m.get_srcSystem() == 7 for m in hb)
    finally:
        sink.close()
        peer.close()


def _signed_sink(tmp_path, port: int, **kw) -> MavlinkCueSink:
    key_file = write_signing_key(tmp_path / "mav.key", KEY)
    table = {"url": f"udpout:127.0.0.1:{port}", "signing_key_file": str(key_file),
             "use_vehicle_sysid": True, **kw}
    return MavlinkCueSink(parse_mavlink_config(table), SITE)


def test_with_a_key_signatures_are_required_by_default(tmp_path):
    key_file = write_signing_key(tmp_path / "k.key", KEY)
    assert parse_mavlink_config({"signing_key_file": str(key_file)}).require_signed is True
    assert parse_mavlink_config({}).require_signed is False
    assert parse_mavlink_config({"signing_key_file": str(key_file),
                                 "require_signed": False}).require_signed is False
    peer = UdpPeer(sysid=1, compid=1, key=KEY)
    sink = _signed_sink(tmp_path, peer.port)
    try:
        sink.tick(at(0.0))
        settle(peer, 0.1)
        peer.send(vehicle_heartbeat(), sign=False)
        _tick(sink, 0.1)
        assert sink.vehicle_sysid is None and sink.counters()["mavlink"]["signing_rejected"] == 1
    finally:
        sink.close()
        peer.close()


def test_a_wrong_key_changes_nothing_and_is_counted(tmp_path):
    for kw in ({}, {"require_signed": False}):
        peer = UdpPeer(sysid=9, compid=1, key=key_from_passphrase("not ours"))
        sink = _signed_sink(tmp_path, peer.port, **kw)
        try:
            sink.tick(at(0.0))
            settle(peer, 0.1)
            for k in range(3):
                peer.send(vehicle_heartbeat(), sign=True)
                _tick(sink, 0.1 * (k + 1))
            assert sink.vehicle_sysid is None, kw
            assert sink.counters()["mavlink"]["signing_rejected"] == 3, kw
            if kw:  # require_signed = false still takes unsigned input
                peer.send(vehicle_heartbeat(), sign=False)
                _tick(sink, 0.5)
                assert sink.vehicle_sysid == 9
        finally:
            sink.close()
            peer.close()
