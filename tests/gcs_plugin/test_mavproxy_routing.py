"""Inside MAVProxy, vehicle-bound cues go to the master and GCS-bound ones to the outputs.

1. `route_of` on packets packed by pymavlink: the routing table of gcs_plugin.cues.mavlink.routing.
2. Real processes: mavproxy.py with `module load gcs_plugin.mavproxy_cuas; cuas play FILE
   CONFIG` (a camera and FOLLOW_TARGET configured), a pymavlink vehicle on the master side
   with a fake gimbal manager (component 154) that acknowledges
   MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, and a pymavlink GCS on MAVProxy's --out.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mavlink_helpers import P0, SITE, V0, UdpPeer, free_udp_port, vehicle_heartbeat
from pymavlink.dialects.v20 import common as mavlink2

from gcs_plugin.cues.geo import enu_to_geodetic
from gcs_plugin.cues.mavlink.config import CameraConfig
from gcs_plugin.cues.mavlink.gimbal import pitch_yaw_to
from gcs_plugin.cues.mavlink.routing import Route, message_id, route_of
from gcs_plugin.cues.track_stream import straight_flight, write_track_stream

REPO = Path(__file__).resolve().parents[2]
VEHICLE_BOUND = {"COMMAND_LONG", "COMMAND_INT", "GIMBAL_MANAGER_SET_PITCHYAW", "FOLLOW_TARGET"}
CAMERA = CameraConfig(name="ptz1", lat=SITE.lat + 0.0001, lon=SITE.lon, alt_amsl=SITE.alt_amsl + 2,
                      mount_yaw_deg=0.0, target_system=1, target_component=154, rate_hz=5.0)


def _packet(msg: Any, sysid: int = 200, compid: int = 191, v1: bool = False) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if v1:
        mav.WIRE_PROTOCOL_VERSION = "1.0"
    return bytes(msg.pack(mav, force_mavlink1=v1))


def test_route_of_sends_each_message_to_its_link() -> None:
    nan = float("nan")
    cases = [
        (mavlink2.MAVLink_command_long_message(1, 154, 1001, 0, 200, 191, -1, -1, 0, 0, 0),
            Route.MASTER),
        (mavlink2.MAVLink_command_int_message(1, 1, 0, mavlink2.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0,
                                             0, 0, 0, 0, 473977000, 85456000, 500.0), Route.MASTER),
        (mavlink2.MAVLink_gimbal_manager_set_pitchyaw_message(1, 154, 0, 0, 0.1, 0.2, nan, nan),
            Route.MASTER),
        (mavlink2.MAVLink_follow_target_message(0, 3, 1, 2, 3.0, [0.0] * 3, [0.0] * 3,
                                               [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3, 1),
            Route.MASTER),
        (mavlink2.MAVLink_adsb_vehicle_message(0xF0C000, 1, 2, 1, 3, 0, 0, 0, b"CUAS0001", 14,
                                              0, 0, 0), Route.OUTPUTS),
        (vehicle_heartbeat(), Route.MASTER | Route.OUTPUTS),
        (mavlink2.MAVLink_global_position_int_message(0, 1, 2, 3, 4, 0, 0, 0, 0),
            Route.MASTER | Route.OUTPUTS),
        (mavlink2.MAVLink_statustext_message(6, b"hello"), Route.OUTPUTS),
    ]
    for msg, route in cases:
        packet = _packet(msg)
        assert message_id(packet) == msg.get_msgId()
        assert route_of(packet, adsb_to_vehicle=False) == route, msg.get_type()
    adsb = _packet(mavlink2.MAVLink_adsb_vehicle_message(1, 1, 2, 1, 3, 0, 0, 0, b"X", 14, 0, 0,
                                                         0))
    assert route_of(adsb, adsb_to_vehicle=True) == Route.MASTER | Route.OUTPUTS
    assert message_id(_packet(vehicle_heartbeat(), v1=True)) == 0
    with pytest.raises(ValueError, match="not a MAVLink packet"):
        message_id(b"\x00\x01\x02")


def _mavproxy() -> list[str]:
    exe = Path(sys.executable).parent / "mavproxy.py"
    found = exe if exe.is_file() else shutil.which("mavproxy.py")
    assert found, "mavproxy.py is not installed (pip install MAVProxy)"
    return [sys.executable, str(found)]


def _site_toml(path: Path, unused_port: int) -> Path:
    path.write_text(f"""
[site]
name = "{SITE.name}"
lat = {SITE.lat}
lon = {SITE.lon}
alt_amsl = {SITE.alt_amsl}
yaw_deg = {SITE.yaw_deg}

[[arrays]]
id = "rig1"
preset = "mmaud-rig"
fs = 48000

[mavlink]
url = "udpout:127.0.0.1:{unused_port}"
source_system = 200
source_component = 191

[mavlink.interceptor]
follow_target = true

[[cameras]]
name = "{CAMERA.name}"
lat = {CAMERA.lat}
lon = {CAMERA.lon}
alt_amsl = {CAMERA.alt_amsl}
mount_yaw_deg = {CAMERA.mount_yaw_deg}
target_system = {CAMERA.target_system}
target_component = {CAMERA.target_component}
rate_hz = {CAMERA.rate_hz}
""")
    return path


class _Vehicle:
    """The vehicle behind MAVProxy's udpin master: an autopilot (1, 1) sending heartbeats and a
    gimbal manager (1, 154) that accepts MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, on one socket."""

    def __init__(self, master_port: int) -> None:
        self.peer = UdpPeer(sysid=1, compid=1)
        self.manager = mavlink2.MAVLink(None, srcSystem=1, srcComponent=154)
        self._to = ("127.0.0.1", master_port)
        self.acked = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.2
                with contextlib.suppress(OSError):  # MAVProxy not listening yet
                    self.peer.send(vehicle_heartbeat(), to=self._to)
            for m in self.peer.poll():
                if m.get_type() == "COMMAND_LONG" and \
                        m.command == mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and \
                        (m.target_system, m.target_component) == (1, 154):
                    ack = mavlink2.MAVLink_command_ack_message(
                        m.command, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, m.get_srcSystem(),
                        m.get_srcComponent())
                    self.peer.sock.sendto(ack.pack(self.manager), self._to)
                    self.acked += 1
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._th.join(5)
        self.peer.close()


def _run_mavproxy(tmp_path: Path, pre: str) -> tuple[_Vehicle, UdpPeer, str]:
    """MAVProxy with the module playing a 5 s straight flight with the camera config, until
    the vehicle got >= 5 pitch/yaw commands and the GCS >= 5 ADSB_VEHICLE (30 s at most)."""
    stream = write_track_stream(tmp_path / "tracks.jsonl",
                                straight_flight(SITE, P0, V0, duration_s=5.0, tentative_s=0.5))
    unused = UdpPeer()
    cfg = _site_toml(tmp_path / "site.toml", unused.port)
    master_port = free_udp_port()
    vehicle = _Vehicle(master_port)
    gcs = UdpPeer()
    env = dict(os.environ, PYTHONUNBUFFERED="1",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(_mavproxy() + [
        f"--master=udpin:127.0.0.1:{master_port}", f"--out=udpout:127.0.0.1:{gcs.port}",
        "--nowait", "--non-interactive",
        f"--cmd=set moddebug 2; module load gcs_plugin.mavproxy_cuas; "
        f"{pre}cuas play {stream} {cfg}"],
        cwd=tmp_path, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + 30.0
        while time.monotonic() < end:
            gcs.poll()
            if len(vehicle.peer.of_type("GIMBAL_MANAGER_SET_PITCHYAW")) >= 5 and \
                    len(gcs.of_type("ADSB_VEHICLE")) >= 5:
                break
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            time.sleep(0.05)
        time.sleep(0.3)
        gcs.poll()
    finally:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        vehicle.close()
        gcs.close()
        unused.poll()
        unused.close()
    assert unused.msgs == []  # [mavlink].url is not used inside MAVProxy
    return vehicle, gcs, out.decode(errors="replace")


def _direction_error_deg(pitch_deg: float, yaw_deg: float) -> float:
    """Smallest angle between a command and the camera's direction to the flight, over t."""
    best = math.inf
    for t in np.arange(0.0, 8.0, 0.02):
        lat, lon, alt = enu_to_geodetic(P0 + V0 * t, SITE)
        aim = pitch_yaw_to(CAMERA, float(lat), float(lon), float(alt))
        dyaw = (yaw_deg - aim.yaw_deg + 180.0) % 360.0 - 180.0
        best = min(best, math.hypot(pitch_deg - aim.pitch_deg, dyaw))
    return best


def test_mavproxy_gimbal_commands_reach_the_master_and_adsb_the_outputs(tmp_path: Path) -> None:
    vehicle, gcs, text = _run_mavproxy(tmp_path, pre="")
    assert "Loaded module gcs_plugin.mavproxy_cuas" in text, text
    at_vehicle = vehicle.peer.msgs
    configure = [m for m in at_vehicle if m.get_type() == "COMMAND_LONG"
                 and m.command == mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE]
    assert configure and vehicle.acked >= 1, text[-3000:]
    assert (configure[0].target_system, configure[0].target_component) == (1, 154)
    pitchyaw = vehicle.peer.of_type("GIMBAL_MANAGER_SET_PITCHYAW")
    assert len(pitchyaw) >= 5, text[-3000:]
    assert all((m.target_system, m.target_component) == (1, 154) for m in pitchyaw)
    # use_vehicle_sysid: once the vehicle was heard, we are its component 191
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 191) for m in pitchyaw)
    for m in pitchyaw:  # they point along the flight (the lead makes them a point of it)
        assert _direction_error_deg(math.degrees(m.pitch), math.degrees(m.yaw)) < 1.0
    assert len(vehicle.peer.of_type("FOLLOW_TARGET")) >= 3
    assert vehicle.peer.of_type("ADSB_VEHICLE") == []  # not opted in
    assert any(h.get_srcComponent() == 191 for h in vehicle.peer.of_type("HEARTBEAT"))
    adsb = gcs.of_type("ADSB_VEHICLE")
    assert len(adsb) >= 5 and adsb[0].callsign == "CUAS0001", text[-3000:]
    assert all(m.flags & mavlink2.ADSB_FLAGS_SIMULATED for m in adsb)
    assert [m for m in gcs.msgs if m.get_type() in VEHICLE_BOUND] == []
    assert any(h.get_srcComponent() == 191 for h in gcs.of_type("HEARTBEAT"))


def test_mavproxy_adsb_to_vehicle_setting_sends_adsb_to_the_master_too(tmp_path: Path) -> None:
    vehicle, gcs, text = _run_mavproxy(tmp_path, pre="cuas set adsb_to_vehicle 1; ")
    to_vehicle = vehicle.peer.of_type("ADSB_VEHICLE")
    assert len(to_vehicle) >= 5, text[-3000:]
    assert {m.callsign for m in to_vehicle} == {"CUAS0001"}
    assert len(gcs.of_type("ADSB_VEHICLE")) >= 5
    assert [m for m in gcs.msgs if m.get_type() in VEHICLE_BOUND] == []
