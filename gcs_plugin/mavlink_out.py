"""`MavlinkCueSink`: tracks in, MAVLink 2 cues out (ADSB_VEHICLE, gimbal, interceptor, HEARTBEAT).

What goes on the wire, all through one `MavlinkLink` (signed when a key is
configured, every packet also written to the tlog):

- HEARTBEAT at `heartbeat_hz`: type MAV_TYPE_ONBOARD_CONTROLLER, autopilot
  MAV_AUTOPILOT_INVALID, state ACTIVE. MAV_AUTOPILOT_INVALID is what the
  heartbeat microservice asks of every component that is not a flight
  controller, so no GCS mistakes us for a vehicle (and in vehicle-sysid mode
  we join the vehicle's system as its companion component, not as a second
  autopilot). MAV_TYPE_GCS is avoided: GCSes and routers treat that as another
  operator station (MAVProxy, for one, would not show our messages).
- ADSB_VEHICLE per CONFIRMED track at `adsb_rate_hz` (nothing for tentative,
  coasting or deleted tracks): ICAO address and callsign from
  `TargetIdentities`, emitter ADSB_EMITTER_TYPE_UAV, lat/lon degE7 and altitude
  mm AMSL (ADSB_ALTITUDE_TYPE_GEOMETRIC) of the estimate at its own time
  (pymap3d, the site's yaw applied), heading = course over ground cdeg,
  hor_velocity cm/s, ver_velocity cm/s positive up, tslc = floor(now_s - t)
  of the estimate, squawk 0. Flags: VALID_COORDS, VALID_ALTITUDE,
  VALID_VELOCITY, VERTICAL_VELOCITY_VALID, VALID_CALLSIGN always (the Kalman
  state has them); VALID_HEADING only when the ground speed is >= 0.5 m/s
  (below that the course is noise); SIMULATED when the input is simulated.
- The gimbal cue (gcs_plugin.gimbal) per camera and the interceptor cue
  (gcs_plugin.interceptor) when configured.

Time: `now_s` of on_track/tick is the caller's clock (wall time live, t_out in
a replay) and drives every rate; the tlog stamps come from `wall_clock`.
In use_vehicle_sysid mode, the system id switches to that of the first
vehicle heard (a HEARTBEAT whose autopilot is not MAV_AUTOPILOT_INVALID and
whose type is not GCS/onboard controller/gimbal/ADSB).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from adapters.session import Site
from gcs_plugin.cue_sink import CueSink
from gcs_plugin.geo import GeoFix, track_to_fix
from gcs_plugin.gimbal import GimbalCue
from gcs_plugin.interceptor import InterceptorCue
from gcs_plugin.mavlink_config import CameraConfig, MavlinkConfig
from gcs_plugin.mavlink_link import MavlinkLink, MavutilTransport, Transport, mavlink2
from gcs_plugin.mavlink_units import cm_s, deg_e7, heading_cdeg, mm, tslc_s
from gcs_plugin.signing import SigningConfig, load_signing_key
from gcs_plugin.target_ids import TargetId, TargetIdentities
from gcs_plugin.tlog import TlogWriter
from gcs_plugin.types import Track, TrackStatus

__all__ = ["ADSB_BASE_FLAGS", "REPLAY_EPOCH_S", "MavlinkCueSink", "adsb_message"]

REPLAY_EPOCH_S = 1_735_689_600.0  # 2025-01-01T00:00:00Z: t = 0 of a replay's cues.tlog

MIN_HEADING_SPEED_M_S = 0.5
ADSB_BASE_FLAGS = (mavlink2.ADSB_FLAGS_VALID_COORDS | mavlink2.ADSB_FLAGS_VALID_ALTITUDE
                   | mavlink2.ADSB_FLAGS_VALID_VELOCITY | mavlink2.ADSB_FLAGS_VALID_CALLSIGN
                   | mavlink2.ADSB_FLAGS_VERTICAL_VELOCITY_VALID)
_NOT_VEHICLES = {mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                 mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB, mavlink2.MAV_TYPE_CAMERA}


def adsb_message(tid: TargetId, fix: GeoFix, now_s: float, simulated: bool) -> Any:
    """The ADSB_VEHICLE message of one fix (see the module docstring for every field)."""
    ve, vn, vu = (float(v) for v in fix.vel_enu_m_s)
    ground_speed = math.hypot(ve, vn)
    flags = ADSB_BASE_FLAGS
    if ground_speed >= MIN_HEADING_SPEED_M_S:
        flags |= mavlink2.ADSB_FLAGS_VALID_HEADING
    if simulated:
        flags |= mavlink2.ADSB_FLAGS_SIMULATED
    return mavlink2.MAVLink_adsb_vehicle_message(
        tid.icao, deg_e7(fix.lat_deg), deg_e7(fix.lon_deg),
        mavlink2.ADSB_ALTITUDE_TYPE_GEOMETRIC, mm(fix.alt_amsl_m),
        heading_cdeg(ve, vn) if ground_speed >= MIN_HEADING_SPEED_M_S else 0,
        cm_s(ground_speed, unsigned=True), cm_s(vu), tid.callsign.encode("ascii"),
        mavlink2.ADSB_EMITTER_TYPE_UAV, tslc_s(now_s - fix.t_s), flags, 0)


class MavlinkCueSink(CueSink):
    """A CueSink that speaks MAVLink 2.

    Args:
        config: the [mavlink] configuration.
        site: the array's site, or a mapping array_id -> Site for several arrays.
        cameras: pan-tilt cameras to cue.
        tlog_path: write every sent packet here (None: no tlog).
        wall_clock: s since the Unix epoch, for tlog stamps and signing timestamps.
        transport: where packets go (default: a pymavlink connection to config.url).
        identities: shared ICAO/callsign allocation (default: one from config).
        replay_epoch_s: if given, tlog stamps are replay_epoch_s + now_s (the caller time of
            the message) instead of the wall clock, so a replay's tlog is deterministic.
    """

    def __init__(self, config: MavlinkConfig, site: Site | Mapping[str, Site],
                 cameras: Sequence[CameraConfig] = (), tlog_path: str | Path | None = None,
                 wall_clock: Callable[[], float] = time.time,
                 transport: Transport | None = None,
                 identities: TargetIdentities | None = None,
                 replay_epoch_s: float | None = None) -> None:
        self.config = config
        self._now_s = 0.0
        if replay_epoch_s is not None:
            epoch = float(replay_epoch_s)
            wall_clock = lambda: epoch + max(self._now_s, 0.0)  # noqa: E731
        self._sites = site
        signing = None
        if config.signing_key_file is not None:
            signing = SigningConfig(key=load_signing_key(config.signing_key_file),
                                    require_signed=config.require_signed,
                                    link_id=config.signing_link_id)
        tlog = TlogWriter(tlog_path) if tlog_path is not None else None
        try:
            tr = transport if transport is not None else MavutilTransport(config.url, config.baud)
        except Exception:
            if tlog is not None:
                tlog.close()
            raise
        self.link = MavlinkLink(tr, config.source_system, config.source_component, tlog=tlog,
                                signing=signing, wall_clock=wall_clock)
        self.identities = identities or TargetIdentities(config.icao_base, config.icao_count,
                                                         config.callsign_prefix)
        self.gimbals = [GimbalCue(c, self.link) for c in cameras]
        self._interceptor: InterceptorCue | None = None
        self._confirmed: dict[tuple[str, int], Track] = {}
        self._next_adsb: dict[tuple[str, int], float] = {}
        self._next_hb_s = -math.inf
        self._last_now_s = -math.inf
        self.vehicle_sysid: int | None = None
        self.adsb_sent = 0
        self._closed = False

    def site_for(self, array_id: str) -> Site:
        """The site of an array (ValueError naming the array if unknown)."""
        if isinstance(self._sites, Site):
            return self._sites
        try:
            return self._sites[array_id]
        except KeyError:
            raise ValueError(f"no site configured for array {array_id!r} "
                             f"(known: {sorted(self._sites)})") from None

    def _poll(self) -> None:
        for msg in self.link.poll():
            if msg.get_type() == "HEARTBEAT" and self.config.use_vehicle_sysid \
                    and self.vehicle_sysid is None \
                    and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID \
                    and msg.type not in _NOT_VEHICLES:
                self.vehicle_sysid = int(msg.get_srcSystem())
                self.link.source_system = self.vehicle_sysid
            for g in self.gimbals:
                g.handle(msg)

    def _heartbeat_if_due(self, now_s: float) -> None:
        if now_s < self._next_hb_s:
            return
        period = 1.0 / self.config.heartbeat_hz
        self._next_hb_s = now_s + period if now_s - self._next_hb_s > period \
            else self._next_hb_s + period
        self.link.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3))

    def _interceptor_cue(self, now_s: float) -> InterceptorCue | None:
        ic = self.config.interceptor
        if not (ic.follow_target or ic.virtual_systems):
            return None
        if self._interceptor is None:
            self._interceptor = InterceptorCue(ic, self.link, self.config.heartbeat_hz, now_s)
        return self._interceptor

    def _forget(self, key: tuple[str, int]) -> None:
        self._confirmed.pop(key, None)
        self._next_adsb.pop(key, None)
        if self._interceptor is not None:
            self._interceptor.drop(key)

    def on_track(self, array_id: str, track: Track, now_s: float) -> None:
        if self._closed:
            return
        self._now_s = now_s
        self._poll()
        self._heartbeat_if_due(now_s)
        key = (array_id, int(track.track_id))
        if track.status != TrackStatus.CONFIRMED:
            self._forget(key)
            return
        self._confirmed[key] = track
        site = self.site_for(array_id)
        tid = self.identities.get(array_id, track.track_id)
        fix = track_to_fix(track, site)
        due = self._next_adsb.get(key, -math.inf)
        if now_s >= due:
            period = 1.0 / self.config.adsb_rate_hz
            self._next_adsb[key] = now_s + period if now_s - due > period else due + period
            self.link.send(adsb_message(tid, fix, now_s, self.config.simulated))
            self.adsb_sent += 1
        inter = self._interceptor_cue(now_s)
        if inter is not None:
            inter.update(key, tid, fix, site.alt_amsl, now_s)
        self._cue_gimbals(now_s)

    def _cue_gimbals(self, now_s: float) -> None:
        if not self.gimbals or not self._confirmed:
            return
        for g in self.gimbals:
            lead_to = now_s + g.camera.latency_s
            fixes = [(key, track_to_fix(tr, self.site_for(key[0]), at_s=max(lead_to, tr.t)))
                     for key, tr in sorted(self._confirmed.items())]
            g.update(fixes, now_s)

    def tick(self, now_s: float) -> None:
        if self._closed:
            return
        self._now_s = now_s
        self._poll()
        self._heartbeat_if_due(now_s)
        if self._interceptor is not None:
            self._interceptor.tick(now_s)
        self._last_now_s = now_s

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        now = self._last_now_s if np.isfinite(self._last_now_s) else 0.0
        for g in self.gimbals:
            g.release(now)
        self.link.close()
