"""MAVProxy with `module load gcs_plugin.mavproxy_cuas` forwards ADSB_VEHICLE to its UDP output."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from mavlink_helpers import P0, SITE, V0, UdpPeer, free_udp_port

from gcs_plugin.cues.geo import enu_to_geodetic
from gcs_plugin.cues.track_stream import straight_flight, write_track_stream


def _mavproxy() -> list[str]:
    exe = Path(sys.executable).parent / "mavproxy.py"
    found = exe if exe.is_file() else shutil.which("mavproxy.py")
    assert found, "mavproxy.py is not installed (pip install MAVProxy)"
    return [sys.executable, str(found)]


def test_mavproxy_module_sends_adsb_to_outputs(tmp_path):
    stream_path = write_track_stream(tmp_path / "tracks.jsonl",
                                     straight_flight(SITE, P0, V0, duration_s=3.0,
                                                     tentative_s=0.5))
    listener = UdpPeer()
    master_port = free_udp_port()
    cmd = _mavproxy() + [
        f"--master=udpin:127.0.0.1:{master_port}", f"--out=udpout:127.0.0.1:{listener.port}",
        "--nowait", "--non-interactive",
        f"--cmd=module load gcs_plugin.mavproxy_cuas; cuas play {stream_path}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        end = time.monotonic() + 40.0
        while time.monotonic() < end and len(listener.of_type("ADSB_VEHICLE")) < 8:
            listener.poll()
            time.sleep(0.05)
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
    finally:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        listener.close()
    text = out.decode(errors="replace")
    assert "Loaded module gcs_plugin.mavproxy_cuas" in text, text
    adsb = listener.of_type("ADSB_VEHICLE")
    assert len(adsb) >= 8, text
    lat0, lon0, _ = enu_to_geodetic(P0 + V0 * 0.5, SITE)
    assert adsb[0].callsign == "CUAS0001" and adsb[0].ICAO_address == 0xF0C000
    # first confirmed update is at t = 0.5 s; positions move east-north-east from there
    assert (adsb[0].lat, adsb[0].lon) == (round(float(lat0) * 1e7), round(float(lon0) * 1e7))
    assert all(m.get_srcSystem() == 200 for m in adsb)
    assert any(h.get_srcSystem() == 200 for h in listener.of_type("HEARTBEAT"))
