"""Gimbal cue: point each configured camera at the highest-priority confirmed track.

Per camera, `mode = "pitchyaw"` (Gimbal Protocol v2, messages to its gimbal manager):

1. take control with MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE (1001, COMMAND_LONG,
   param1/2 = our system/component as primary control, param3/4 = -1 leave
   secondary unchanged, param7 = gimbal device id), repeated at 1 Hz until the
   manager answers COMMAND_ACK ACCEPTED or its GIMBAL_MANAGER_STATUS names us
   as primary control. The operator comes first: with `take_control =
   "when-free"` (default), while GIMBAL_MANAGER_STATUS names another primary
   controller (not us, not 0/0 = nobody) we do not ask, and count one refusal
   per second we held back (`refusals`); when that controller lets go we ask
   again. `take_control = "always"` asks even then (the manager decides);
2. then GIMBAL_MANAGER_SET_PITCHYAW (#287) at the camera's rate: pitch (rad,
   positive up) and yaw (rad, positive clockwise seen from above) from the
   camera to the target predicted to the command's send time plus `latency_s`
   (UTC: now + latency_s, constant-velocity lead from the track's own UTC). Yaw
   is relative to the mount's forward axis (flag
   GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME, the frame of a fixed mount whose
   bearing `mount_yaw_deg` is configured), wrapped to (-180, 180];
3. on close, hand control back (param1/2 = -3: remove control if in control).

`mode = "roi"` (a camera on a vehicle): MAV_CMD_DO_SET_ROI_LOCATION (195) as
COMMAND_INT to the vehicle (target_system/target_component) at the camera's
rate: frame MAV_FRAME_GLOBAL (altitude AMSL), param1 = gimbal device id,
x/y = lat/lon degE7 and z = altitude m AMSL of the same lead-predicted
target; the vehicle computes the pointing itself (it knows its own attitude)
and arbitrates control. On close, MAV_CMD_DO_SET_ROI_NONE (197).

Where the gimbal manager is: PX4 runs it in the autopilot (mount driver with
MNT_MODE_IN = 4, MAVLink gimbal protocol v2) and ArduPilot too (AP_Mount), so
both answer as component 1 of the vehicle's system: the default
target_system/target_component is 1/1. A separate manager (a companion
computer, or a gimbal that is its own manager, often component 154) is
configured with its own ids.

Priority: the track the operator chose (gcs_plugin.cues.cue_select: by track key, ICAO
address or callsign on `cuas/<site>/cue/select`) while it is confirmed; otherwise (no
choice, or the chosen track is not confirmed now: not yet, coasting, deleted) the confirmed
track nearest to the camera (3D range), ties by (array_id, track_id). A choice stays in
force until replaced or cleared, so a chosen track that comes back confirmed is taken again.
Nothing is sent without a confirmed track.

Why pymavlink and not MAVSDK's gimbal plugin: MAVSDK (PyPI 4.x, ctypes over
the C++ library) speaks the manager protocol, but it owns its own
connection, system id and wall-clock timers; its packets cannot go through
our link, so they would not be signed with our key by our link, could not be
written to cues.tlog, and a replay's injected clock could not drive their
rate. The messages above are all a manager needs, so we send them with the
same pymavlink link as every other cue (tests use a pymavlink manager).

Glossary: K confirmed tracks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymap3d

from adapters.clock import Utc
from gcs_plugin.cues.geo import GeoFix
from gcs_plugin.cues.mavlink.config import CameraConfig
from gcs_plugin.cues.mavlink.link import MavlinkLink, mavlink2
from gcs_plugin.cues.mavlink.units import deg_e7

__all__ = ["GimbalCue", "PitchYaw", "pitch_yaw_to"]

_CONFIGURE_PERIOD_S = 1.0
_CMD_CONFIGURE = mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE
_CMD_ROI = mavlink2.MAV_CMD_DO_SET_ROI_LOCATION
_CMD_ROI_NONE = mavlink2.MAV_CMD_DO_SET_ROI_NONE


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
    """Control of one camera's gimbal manager (or, in "roi" mode, of its vehicle's ROI).

    Args:
        camera: the camera and its manager's ids.
        link: the MAVLink link (its current source ids are "us").

    Counters: commands_sent (pitch/yaw or ROI commands), commands_on_choice (those aimed at
    the operator's chosen track), configures_sent, refusals (seconds we held back from
    taking control from another primary controller); last_target: the (array_id,
    track_id) of the newest command.
    """

    def __init__(self, camera: CameraConfig, link: MavlinkLink) -> None:
        self.camera = camera
        self._link = link
        self.in_control = False
        self.other_primary: tuple[int, int] | None = None
        self._last_configure: Utc | None = None
        self._last_refusal: Utc | None = None
        self._next_cmd: Utc | None = None
        self._roi_set = False
        self.commands_sent = 0
        self.configures_sent = 0
        self.refusals = 0
        self.commands_on_choice = 0
        self.last_command: PitchYaw | None = None
        self.last_target: tuple[str, int] | None = None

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
            primary = (int(msg.primary_control_sysid), int(msg.primary_control_compid))
            us = (self._link.source_system, self._link.source_component)
            self.in_control = primary == us
            self.other_primary = None if primary in (us, (0, 0)) else primary

    def _configure(self, now: Utc, sysid: float, compid: float) -> None:
        cam = self.camera
        self._link.send(mavlink2.MAVLink_command_long_message(
            cam.target_system, cam.target_component, _CMD_CONFIGURE, 0,
            sysid, compid, -1.0, -1.0, 0.0, 0.0, float(cam.gimbal_device_id)))
        self._last_configure = now
        self.configures_sent += 1

    def _due(self, now: Utc) -> bool:
        """Rate limit of the commands (a fixed schedule that skips ahead after a pause)."""
        if self._next_cmd is not None and now < self._next_cmd:
            return False
        period = 1.0 / self.camera.rate_hz
        nxt = self._next_cmd
        late = nxt is None or now.seconds_since(nxt) > period
        self._next_cmd = now + period if late or nxt is None else nxt + period
        return True

    def _take_control(self, now: Utc) -> None:
        """Ask for control at 1 Hz, unless someone else holds it and we respect that."""
        if self.other_primary is not None and self.camera.take_control == "when-free":
            last = self._last_refusal
            if last is None or now.seconds_since(last) >= _CONFIGURE_PERIOD_S:
                self.refusals += 1
                self._last_refusal = now
            return
        last = self._last_configure
        if last is None or now.seconds_since(last) >= _CONFIGURE_PERIOD_S:
            self._configure(now, float(self._link.source_system),
                            float(self._link.source_component))

    def update(self, fixes: list[tuple[tuple[str, int], GeoFix]], now: Utc,
               chosen: tuple[str, int] | None = None) -> None:
        """Cue from the confirmed tracks' fixes, each predicted to now + latency_s.

        Args:
            fixes: K (key, fix) pairs; fix positions are the lead-predicted positions.
            now: the caller's UTC instant (the command's send time).
            chosen: the operator's track (array_id, track_id): aimed at when among `fixes`,
                else the nearest (module docstring, Priority).
        """
        if not fixes:
            return
        cam = self.camera
        if cam.mode == "pitchyaw" and not self.in_control:
            self._take_control(now)
            return
        if not self._due(now):
            return
        aims = [(pitch_yaw_to(cam, f.lat_deg, f.lon_deg, f.alt_amsl_m), key, f)
                for key, f in fixes]
        picked = [a for a in aims if a[1] == chosen]
        aim, key, fix = picked[0] if picked else min(aims, key=lambda a: (a[0].range_m, a[1]))
        if cam.mode == "roi":
            self._link.send(mavlink2.MAVLink_command_int_message(
                cam.target_system, cam.target_component, mavlink2.MAV_FRAME_GLOBAL, _CMD_ROI,
                0, 0, float(cam.gimbal_device_id), 0.0, 0.0, 0.0, deg_e7(fix.lat_deg),
                deg_e7(fix.lon_deg), float(fix.alt_amsl_m)))
            self._roi_set = True
        else:
            self._link.send(mavlink2.MAVLink_gimbal_manager_set_pitchyaw_message(
                cam.target_system, cam.target_component,
                mavlink2.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME, cam.gimbal_device_id,
                math.radians(aim.pitch_deg), math.radians(aim.yaw_deg), float(np.nan),
                float(np.nan)))
        self.commands_sent += 1
        self.commands_on_choice += bool(picked)
        self.last_command = aim
        self.last_target = key

    def release(self, now: Utc) -> None:
        """Hand control back if we hold it (ROI mode: clear the ROI we set)."""
        if self.in_control:
            self._configure(now, -3.0, -3.0)
            self.in_control = False
        if self._roi_set:
            cam = self.camera
            self._link.send(mavlink2.MAVLink_command_int_message(
                cam.target_system, cam.target_component, mavlink2.MAV_FRAME_GLOBAL,
                _CMD_ROI_NONE, 0, 0, float(cam.gimbal_device_id), 0.0, 0.0, 0.0, 0, 0, 0.0))
            self._roi_set = False
