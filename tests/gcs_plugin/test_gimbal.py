"""Gimbal cue against a fake gimbal manager made with pymavlink on loopback."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
from mavlink_helpers import P0, SITE, T0, V0, UdpPeer, at, flight_truth, settle
from pymavlink.dialects.v20 import common as mavlink2

from adapters.clock import Utc
from gcs_plugin.cues.geo import enu_to_geodetic
from gcs_plugin.cues.mavlink.config import CameraConfig, MavlinkConfig
from gcs_plugin.cues.mavlink.gimbal import pitch_yaw_to
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.track_stream import straight_flight

MANAGER_SYS, MANAGER_COMP = 42, mavlink2.MAV_COMP_ID_GIMBAL


class FakeGimbalManager(UdpPeer):
    """Announces itself, grants control on MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE (1001),
    records pitch/yaw."""

    def __init__(self, primary: tuple[int, int] = (0, 0)) -> None:
        super().__init__(sysid=MANAGER_SYS, compid=MANAGER_COMP)
        self.primary = primary
        self.pitchyaw: list[tuple[Utc, Any]] = []
        self.roi: list[tuple[Utc, Any]] = []

    def announce(self) -> None:
        self.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GIMBAL,
                                                     mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                     mavlink2.MAV_STATE_ACTIVE, 3))
        self.send(mavlink2.MAVLink_gimbal_manager_information_message(
            0, mavlink2.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS
            | mavlink2.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_AXIS, 1, 0, 0, -math.pi / 2,
            math.pi / 2, -math.pi, math.pi))
        self.status()

    def status(self) -> None:
        self.send(mavlink2.MAVLink_gimbal_manager_status_message(0, 0, 1, self.primary[0],
                                                                 self.primary[1], 0, 0))

    def serve(self, now: Utc) -> None:
        for m in self.poll():
            if m.get_type() == "COMMAND_LONG" and \
                    m.command == mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
                assert (m.target_system, m.target_component) == (MANAGER_SYS, MANAGER_COMP)
                self.primary = (int(m.param1), int(m.param2)) if m.param1 > 0 else (0, 0)
                self.send(mavlink2.MAVLink_command_ack_message(m.command,
                                                               mavlink2.MAV_RESULT_ACCEPTED))
                self.status()
            elif m.get_type() == "GIMBAL_MANAGER_SET_PITCHYAW":
                self.pitchyaw.append((now, m))
            elif m.get_type() == "COMMAND_INT":
                self.roi.append((now, m))


CAM = CameraConfig(name="cam1", lat=SITE.lat + 0.0002, lon=SITE.lon - 0.0003,
                   alt_amsl=SITE.alt_amsl + 5.0, mount_yaw_deg=250.0,
                   target_system=MANAGER_SYS, target_component=MANAGER_COMP, rate_hz=5.0,
                   latency_s=0.3)


def _run(stream, manager, cam=CAM):
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{manager.port}"), SITE,
                          cameras=[cam])
    try:
        sink.tick(at(-1.0))
        settle(manager, 0.05)
        manager.announce()
        for array_id, tr in stream.items:
            now = tr.utc + 0.1  # the command's send time, UTC
            sink.on_track(array_id, tr, now)
            time.sleep(0.003)
            manager.serve(now)
    finally:
        sink.close()
    settle(manager, 0.1)
    manager.serve(at(99.0))
    return sink


def test_pitch_yaw_point_at_the_led_target_after_taking_control():
    manager = FakeGimbalManager()
    stream = straight_flight(SITE, P0, V0, duration_s=4.0, tentative_s=0.5)
    try:
        sink = _run(stream, manager)
    finally:
        manager.close()
    configures = [m for m in manager.msgs if m.get_type() == "COMMAND_LONG"]
    assert configures[0].param1 == 200 and configures[0].param2 == 191
    assert configures[-1].param1 == -3  # control handed back on close
    first_py = next(i for i, m in enumerate(manager.msgs)
                    if m.get_type() == "GIMBAL_MANAGER_SET_PITCHYAW")
    first_cfg = next(i for i, m in enumerate(manager.msgs) if m.get_type() == "COMMAND_LONG")
    assert first_cfg < first_py
    assert len(manager.pitchyaw) >= 10
    # 5 Hz over ~3.5 s of control
    assert len(manager.pitchyaw) <= 5 * 3.6 + 1
    for now, m in manager.pitchyaw:
        assert m.flags & mavlink2.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME
        # where the target will be when the camera looks: now + latency (constant velocity)
        lat, lon, alt = enu_to_geodetic(flight_truth((now - T0) + CAM.latency_s), SITE)
        want = pitch_yaw_to(CAM, float(lat), float(lon), float(alt))
        yaw_err = (math.degrees(m.yaw) - want.yaw_deg + 180.0) % 360.0 - 180.0
        assert abs(math.degrees(m.pitch) - want.pitch_deg) < 0.5
        assert abs(yaw_err) < 0.5
        # the absolute bearing is mount yaw + commanded yaw
        bearing = (CAM.mount_yaw_deg + math.degrees(m.yaw)) % 360.0
        assert abs((bearing - want.bearing_deg + 180) % 360 - 180) < 0.5
    assert sink.gimbals[0].commands_sent == len(manager.pitchyaw)


def test_no_gimbal_cue_for_tentative_tracks_or_no_drone():
    manager = FakeGimbalManager()
    stream = straight_flight(SITE, P0, V0, duration_s=2.0, tentative_s=99.0)
    try:
        _run(stream, manager)
    finally:
        manager.close()
    kinds = {m.get_type() for m in manager.msgs}
    assert kinds == {"HEARTBEAT"}


def test_pitch_yaw_geometry_known_offsets():
    cam = CameraConfig(name="c", lat=SITE.lat, lon=SITE.lon, alt_amsl=100.0, mount_yaw_deg=90.0)
    # a point due north, 100 m away, 100 m up: pitch 45, bearing 0, yaw -90 from an east mount
    lat_n = SITE.lat + 100.0 / 111_200.0
    a = pitch_yaw_to(cam, lat_n, SITE.lon, 100.0 + 100.0)
    assert abs(a.bearing_deg - 0.0) < 0.01 or abs(a.bearing_deg - 360.0) < 0.01
    assert abs(a.pitch_deg - 45.0) < 0.2
    assert abs(a.yaw_deg + 90.0) < 0.01
    assert np.isclose(a.range_m, math.hypot(100.0, 100.0), rtol=3e-3)


def test_when_free_respects_an_operator_in_control_and_counts_refusals():
    operator = (250, 190)
    manager = FakeGimbalManager(primary=operator)
    stream = straight_flight(SITE, P0, V0, duration_s=3.0, tentative_s=0.5)
    try:
        sink = _run(stream, manager)
    finally:
        manager.close()
    g = sink.gimbals[0]
    assert not [m for m in manager.msgs if m.get_type() == "COMMAND_LONG"]
    assert not manager.pitchyaw
    # one refusal per second of confirmed track while the operator holds control (2.5 s)
    assert g.refusals == 3 and g.commands_sent == 0
    assert sink.counters()["mavlink"]["gimbal_refusals"] == 3


def test_always_takes_control_from_an_operator():
    manager = FakeGimbalManager(primary=(250, 190))
    cam = dataclasses.replace(CAM, take_control="always")
    stream = straight_flight(SITE, P0, V0, duration_s=3.0, tentative_s=0.5)
    try:
        sink = _run(stream, manager, cam)
    finally:
        manager.close()
    configures = [m for m in manager.msgs if m.get_type() == "COMMAND_LONG"]
    assert configures[0].param1 == 200 and sink.gimbals[0].refusals == 0
    assert len(manager.pitchyaw) >= 5


def test_roi_mode_sends_set_roi_location_to_the_vehicle_and_clears_it():
    manager = FakeGimbalManager()
    cam = dataclasses.replace(CAM, mode="roi", target_component=1)
    manager.mav.srcComponent = 1
    stream = straight_flight(SITE, P0, V0, duration_s=3.0, tentative_s=0.5)
    try:
        _run(stream, manager, cam)
    finally:
        manager.close()
    assert not [m for m in manager.msgs if m.get_type() == "COMMAND_LONG"]  # no handshake
    rois = [(now, m) for now, m in manager.roi if m.command == mavlink2.MAV_CMD_DO_SET_ROI_LOCATION]
    assert len(rois) >= 10
    for now, m in rois:
        assert (m.target_system, m.target_component) == (MANAGER_SYS, 1)
        assert m.frame == mavlink2.MAV_FRAME_GLOBAL
        lat, lon, alt = enu_to_geodetic(flight_truth((now - T0) + cam.latency_s), SITE)
        assert abs(m.x - float(lat) * 1e7) <= 1 and abs(m.y - float(lon) * 1e7) <= 1
        assert abs(m.z - float(alt)) < 1e-3
    last = [m for m in manager.msgs if m.get_type() == "COMMAND_INT"][-1]
    assert last.command == mavlink2.MAV_CMD_DO_SET_ROI_NONE  # cleared on close
