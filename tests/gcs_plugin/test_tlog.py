"""cues.tlog: every sent packet, readable by pymavlink's mavutil and by mavlogdump."""

from __future__ import annotations

import struct
import subprocess
import sys

import pytest
from mavlink_helpers import P0, SITE, V0, UdpPeer, settle

from adapters.clock import Utc
from gcs_plugin.cues.mavlink.config import InterceptorConfig, MavlinkConfig
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.mavlink.tlog import TlogWriter, read_tlog
from gcs_plugin.cues.track_stream import straight_flight


def test_tlog_round_trips_every_sent_packet(tmp_path):
    peer = UdpPeer()
    path = tmp_path / "cues.tlog"
    cfg = MavlinkConfig(url=f"udpout:127.0.0.1:{peer.port}",
                        interceptor=InterceptorConfig(follow_target=True, virtual_systems=True))
    sink = MavlinkCueSink(cfg, SITE, tlog_path=path)
    stream = straight_flight(SITE, P0, V0, duration_s=2.0, tentative_s=0.2,
                             utc0=Utc.from_s(1_700_000_000.0))
    try:
        for a, tr in stream.items:
            sink.on_track(a, tr, tr.utc)
            sink.tick(tr.utc)
        settle(peer)
    finally:
        sink.close()
        peer.close()
    raw = path.read_bytes()
    # records: 8-byte big-endian us stamp + one packet, stamps increasing
    off, stamps, packets = 0, [], []
    while off < len(raw):
        (us,) = struct.unpack(">Q", raw[off:off + 8])
        assert raw[off + 8] == 0xFD  # MAVLink 2 magic
        plen = raw[off + 9]
        n = 10 + plen + 2  # header + payload + crc (unsigned)
        stamps.append(us)
        packets.append(raw[off + 8:off + 8 + n])
        off += 8 + n
    assert stamps == sorted(stamps) and stamps[0] >= 1_700_000_000 * 10**6
    # every stamp is the `now` of the call that sent the packet (the tracks' UTC here)
    assert set(stamps) <= {tr.utc.ns // 1000 for _, tr in stream.items}
    assert packets == peer.raw  # exactly what went on the wire, in order
    msgs = read_tlog(path)
    assert len(msgs) == len(packets) == sink.link.sent
    kinds = {m.get_type() for _, m in msgs}
    assert {"HEARTBEAT", "ADSB_VEHICLE", "FOLLOW_TARGET", "GLOBAL_POSITION_INT"} <= kinds
    assert abs(msgs[0][0] - stamps[0] / 1e6) < 1e-6
    out = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
                          "ADSB_VEHICLE", str(path)], capture_output=True, text=True, timeout=60)
    lines = [ln for ln in out.stdout.splitlines() if "ADSB_VEHICLE" in ln]
    assert out.returncode == 0, out.stderr
    assert len(lines) == sum(1 for _, m in msgs if m.get_type() == "ADSB_VEHICLE")
    assert "CUAS0001" in lines[0]


def test_tlog_writer_rejects_bad_time_and_closed_file(tmp_path):
    w = TlogWriter(tmp_path / "x.tlog")
    try:
        w.write(b"\xfd", Utc(1_000_000_000))
        with pytest.raises(ValueError, match="1970"):
            w.write(b"\xfd", Utc(-1_000))
        with pytest.raises(TypeError, match="Utc"):
            w.write(b"\xfd", 1.0)
    finally:
        w.close()
    with pytest.raises(ValueError, match="closed"):
        w.write(b"\xfd", Utc(2_000_000_000))
    assert (tmp_path / "x.tlog").read_bytes() == struct.pack(">Q", 1_000_000) + b"\xfd"
