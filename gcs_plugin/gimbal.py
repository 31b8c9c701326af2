"""Gimbal cue: point each configured pan-tilt camera at the highest-priority confirmed track.

Per camera (Gimbal Protocol v2, messages to its gimbal manager):

1. take control with MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE (1001, COMMAND_LONG,
   param1/2 = our system/component as primary control, param3/4 = -1 leave
   secondary unchanged, param7 = gimbal device id), repeated at 1 Hz until the
   manager answers COMMAND_ACK ACCEPTED or its GIMBAL_MANAGER_STATUS names us
   as primary control (if the status later names someone else, we ask again);
2. then GIMBAL_MANAGER_SET_PITCHYAW (#287) at the camera's rate: pitch (rad,
   positive up) and yaw (rad, positive clockwise seen from above) from the
   camera to the target predicted `latency_s` ahead of `now_s` with the track
   velocity (constant-velocity lead). Yaw is relative to the mount's forward
   axis (flag GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME, the frame of a fixed
   mount whose bearing `mount_yaw_deg` is configured), wrapped to (-180, 180];
3. on close, hand control back (param1/2 = -3: remove control if in control).

Priority: the confirmed track nearest to the camera (3D range), ties by
(array_id, track_id). Nothing is sent without a confirmed track.

Why pymavlink and not MAVSDK's gimbal plugin: MAVSDK (PyPI 4.x, ctypes over
the C++ library) speaks the manager protocol, but it owns its own
connection, system id and wall-clock timers; its packets cannot go through
our link, so they would not be signed with our key by our link, could not be
written to cues.tlog, and a replay's injected clock could not drive their
rate. The three messages above are all a manager needs, so we send them with
the same pymavlink link as every other cue (tests use a pymavlink manager).

Glossary: K confirmed tracks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymap3d

from gcs_plugin.geo import GeoFix
from gcs_plugin.mavlink_config import CameraConfig
from gcs_plugin.mavlink_link import MavlinkLink, mavlink2

__all__ = ["GimbalCue", "PitchYaw", "pitch_yaw_to"]

_CONFIGURE_PERIOD_S = 1.0
_CMD_CONFIGURE = mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE


@dataclass(frozen=True)
class PitchYaw:
    """Where the camera should look.

    Attributes:
        pitch_deg: elevation above the horizontal, deg (positive up).
        yaw_deg: azimuth relative to the mount's forward axis, deg in (-180, 180], clockwise.
        bearing_deg: azimuth from true north, deg in [0, 360).
        range_m: slant range camera -> target, m.
    """

    pitch_deg: float
    yaw_deg: float
    bearing_deg: float
    range_m: float


def pitch_yaw_to(camera: CameraConfig, lat_deg: float, lon_deg: float,
                 alt_amsl_m: float) -> PitchYaw:
    """Pitch/yaw from the camera to a WGS84 point (pymap3d ENU at the camera)."""
    e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_amsl_m, camera.lat, camera.lon,
                                   camera.alt_amsl, deg=True)
    e, n, u = float(e), float(n), float(u)
    horiz = math.hypot(e, n)
    bearing = math.degrees(math.atan2(e, n)) % 360.0
    yaw = (bearing - camera.mount_yaw_deg) % 360.0
    if yaw > 180.0:
        yaw -= 360.0
    return PitchYaw(pitch_deg=math.degrees(math.atan2(u, horiz)), yaw_deg=yaw,
                    bearing_deg=bearing, range_m=math.sqrt(horiz * horiz + u * u))


class GimbalCue:
    """Control of one camera's gimbal manager.

    Args:
        camera: the camera and its manager's ids.
        link: the MAVLink link (its current source ids are "us").
    """

    def __init__(self, camera: CameraConfig, link: MavlinkLink) -> None:
        self.camera = camera
        self._link = link
        self.in_control = False
        self._last_configure_s = -math.inf
        self._next_cmd_s = -math.inf
        self.commands_sent = 0
        self.last_command: PitchYaw | None = None

    def _from_manager(self, msg: Any) -> bool:
        return bool(msg.get_srcSystem() == self.camera.target_system
                    and msg.get_srcComponent() == self.camera.target_component)

    def handle(self, msg: Any) -> None:
        """Take in a received message (ACK of our configure, manager status)."""
        if not self._from_manager(msg):
            return
        kind = msg.get_type()
        if kind == "COMMAND_ACK" and msg.command == _CMD_CONFIGURE:
            if msg.result == mavlink2.MAV_RESULT_ACCEPTED:
                self.in_control = True
        elif kind == "GIMBAL_MANAGER_STATUS":
            dev = self.camera.gimbal_device_id
            if dev not in (0, msg.gimbal_device_id):
                return
            self.in_control = (msg.primary_control_sysid == self._link.source_system
                               and msg.primary_control_compid == self._link.source_component)

    def _configure(self, now_s: float, sysid: float, compid: float) -> None:
        cam = self.camera
        self._link.send(mavlink2.MAVLink_command_long_message(
            cam.target_system, cam.target_component, _CMD_CONFIGURE, 0,
            sysid, compid, -1.0, -1.0, 0.0, 0.0, float(cam.gimbal_device_id)))
        self._last_configure_s = now_s

    def update(self, fixes: list[tuple[tuple[str, int], GeoFix]], now_s: float) -> None:
        """Cue from the confirmed tracks' fixes, each predicted to now_s + latency_s.

        Args:
            fixes: K (key, fix) pairs; fix positions are the lead-predicted positions.
            now_s: caller time, s.
        """
        if not fixes:
            return
        if not self.in_control:
            if now_s - self._last_configure_s >= _CONFIGURE_PERIOD_S:
                self._configure(now_s, float(self._link.source_system),
                                float(self._link.source_component))
            return
        if now_s < self._next_cmd_s:
            return
        period = 1.0 / self.camera.rate_hz
        self._next_cmd_s = now_s + period if now_s - self._next_cmd_s > period \
            else self._next_cmd_s + period
        aims = [(pitch_yaw_to(self.camera, f.lat_deg, f.lon_deg, f.alt_amsl_m), key)
                for key, f in fixes]
        aim = min(aims, key=lambda a: (a[0].range_m, a[1]))[0]
        cam = self.camera
        self._link.send(mavlink2.MAVLink_gimbal_manager_set_pitchyaw_message(
            cam.target_system, cam.target_component,
            mavlink2.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME, cam.gimbal_device_id,
            math.radians(aim.pitch_deg), math.radians(aim.yaw_deg), float(np.nan),
            float(np.nan)))
        self.commands_sent += 1
        self.last_command = aim

    def release(self, now_s: float) -> None:
        """Hand control back if we hold it."""
        if self.in_control:
            self._configure(now_s, -3.0, -3.0)
            self.in_control = False
