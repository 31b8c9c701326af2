"""Interceptor cue: FOLLOW_TARGET per confirmed track, and optionally a virtual system per target.

FOLLOW_TARGET (#144), one per confirmed track at the configured rate:
lat/lon degE7, alt m AMSL, vel [vn, ve, vd] m/s (NED, as ArduPilot's
AP_Follow reads it), est_capabilities = POS | VEL, position_cov = the
diagonal of the position covariance in NED [var_n, var_e, var_d] m^2, and
custom_state = the track number. The position is the track estimate at its
own time, the same point ADSB_VEHICLE carries.

Virtual systems (optional): target n is system id virtual_sysid_base +
(n mod virtual_sysid_count), component 1; it sends HEARTBEAT (MAV_TYPE_GENERIC,
MAV_AUTOPILOT_INVALID: a position source, not a vehicle to connect to) at the
heartbeat rate and GLOBAL_POSITION_INT (lat/lon degE7, alt mm AMSL,
relative_alt mm above the array, vx/vy/vz cm/s NED with vz positive down,
hdg cdeg) - what ArduPilot's Follow mode (FOLL_SYSID) and a mount told
MAV_CMD_DO_SET_ROI_SYSID track. With virtual systems on, that target's
FOLLOW_TARGET also comes from its virtual system id, so one id = one target.
A virtual system falls silent when its track is no longer confirmed.

Time: `now` is the sink's UTC instant; FOLLOW_TARGET.timestamp and
GLOBAL_POSITION_INT.time_boot_ms are milliseconds since the cue's own "boot"
(the UTC instant of its first message), from that one clock.
"""

from __future__ import annotations

import math

from adapters.clock import Utc
from gcs_plugin.cues.geo import GeoFix
from gcs_plugin.cues.mavlink.config import InterceptorConfig
from gcs_plugin.cues.mavlink.link import MavlinkLink, mavlink2
from gcs_plugin.cues.mavlink.units import (
    UINT16_MAX,
    cm_s,
    deg_e7,
    heading_cdeg,
    mm,
    ms_since,
)
from gcs_plugin.cues.target_ids import TargetId

__all__ = ["InterceptorCue", "VIRTUAL_COMPONENT"]

VIRTUAL_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1: where GLOBAL_POSITION_INT of a system comes from
_MIN_HEADING_SPEED_M_S = 0.5


class InterceptorCue:
    """FOLLOW_TARGET and virtual-system messages for confirmed tracks.

    Args:
        cfg: interceptor options.
        link: the MAVLink link.
        heartbeat_hz: rate of the virtual systems' heartbeats.
        t0: the UTC instant that counts as "boot" for the time_boot_ms fields.
    """

    def __init__(self, cfg: InterceptorConfig, link: MavlinkLink, heartbeat_hz: float,
                 t0: Utc) -> None:
        self.cfg = cfg
        self._link = link
        self._hb_period_s = 1.0 / heartbeat_hz
        self._t0 = t0
        self._next_due: dict[tuple[str, int], Utc] = {}
        self._next_hb: dict[int, Utc] = {}
        self._active: dict[tuple[str, int], int] = {}  # key -> virtual sysid

    def virtual_sysid(self, tid: TargetId) -> int:
        """The virtual system id of a target."""
        return self.cfg.virtual_sysid_base + tid.number % self.cfg.virtual_sysid_count

    def update(self, key: tuple[str, int], tid: TargetId, fix: GeoFix, site_alt_amsl_m: float,
               now: Utc) -> None:
        """A confirmed track's fix (estimate time); sends when due at cfg.rate_hz."""
        if not (self.cfg.follow_target or self.cfg.virtual_systems):
            return
        due = self._next_due.get(key)
        if due is not None and now < due:
            return
        period = 1.0 / self.cfg.rate_hz
        self._next_due[key] = now + period if due is None or now.seconds_since(due) > period \
            else due + period
        vsys = self.virtual_sysid(tid) if self.cfg.virtual_systems else None
        if vsys is not None and key not in self._active:
            self._active[key] = vsys
            self._heartbeat(vsys, now)
        ve, vn, vu = (float(v) for v in fix.vel_enu_m_s)
        boot_ms = ms_since(now, self._t0)
        if self.cfg.follow_target:
            cov = fix.pos_cov_enu_m2
            self._link.send(mavlink2.MAVLink_follow_target_message(
                boot_ms, 0b011, deg_e7(fix.lat_deg), deg_e7(fix.lon_deg), float(fix.alt_amsl_m),
                [vn, ve, -vu], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                [float(cov[1, 1]), float(cov[0, 0]), float(cov[2, 2])], tid.number),
                source_system=vsys, source_component=VIRTUAL_COMPONENT if vsys else None)
        if vsys is not None:
            moving = math.hypot(ve, vn) >= _MIN_HEADING_SPEED_M_S
            self._link.send(mavlink2.MAVLink_global_position_int_message(
                boot_ms, deg_e7(fix.lat_deg), deg_e7(fix.lon_deg), mm(fix.alt_amsl_m),
                mm(fix.alt_amsl_m - site_alt_amsl_m), cm_s(vn), cm_s(ve), cm_s(-vu),
                heading_cdeg(ve, vn) if moving else UINT16_MAX),
                source_system=vsys, source_component=VIRTUAL_COMPONENT)

    def drop(self, key: tuple[str, int]) -> None:
        """The track is no longer confirmed: stop its messages and its virtual system."""
        self._next_due.pop(key, None)
        vsys = self._active.pop(key, None)
        if vsys is not None and vsys not in self._active.values():
            self._next_hb.pop(vsys, None)

    def _heartbeat(self, vsys: int, now: Utc) -> None:
        self._link.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3), source_system=vsys, source_component=VIRTUAL_COMPONENT)
        self._next_hb[vsys] = now + self._hb_period_s

    def tick(self, now: Utc) -> None:
        """Heartbeats of the active virtual systems."""
        for vsys in sorted(set(self._active.values())):
            nxt = self._next_hb.get(vsys)
            if nxt is None or now >= nxt:
                self._heartbeat(vsys, now)
