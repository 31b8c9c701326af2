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
  hor_velocity cm/s, ver_velocity cm/s positive up, tslc = floor(now -
  track.utc) whole seconds (both UTC: live, a step's track is 0..1 s old when
  sent), squawk 0. Flags: VALID_COORDS, VALID_ALTITUDE, VALID_VELOCITY,
  VERTICAL_VELOCITY_VALID, VALID_CALLSIGN always (the Kalman state has them);
  VALID_HEADING only when the ground speed is >= 0.5 m/s (below that the
  course is noise); SIMULATED when the input is simulated: [mavlink]
  simulated = true forces it for every array, and an array whose stream says
  it is simulated (`on_stream`: the mic node's `info` reply, a session's
  meta.toml in a replay) gets it too.
- The gimbal cue (gcs_plugin.cues.mavlink.gimbal) per camera and the interceptor cue
  (gcs_plugin.cues.mavlink.interceptor) when configured. Several drones: one ADSB_VEHICLE
  target per confirmed track (its own ICAO address and callsign); the cameras follow
  the operator's choice (`select`, gcs_plugin.cues.cue_select) while that track is
  confirmed, else the nearest confirmed track.

Time: `now` of on_track/tick is the caller's UTC instant (`Utc.now()` live,
the session's UTC of t_out in a replay); it drives every rate, tslc, the
gimbal lead, FOLLOW_TARGET/GLOBAL_POSITION_INT times, and it is the tlog stamp
of every packet sent in that call, so a replay's cues.tlog is deterministic and
on the session's UTC timeline (signing timestamps follow the system clock, as
receivers demand: see gcs_plugin.cues.mavlink.link).
In use_vehicle_sysid mode, the system id switches to that of the first
vehicle heard (a HEARTBEAT whose autopilot is not MAV_AUTOPILOT_INVALID and
whose type is not GCS/onboard controller/gimbal/ADSB) from the configured peer
(gcs_plugin.cues.mavlink.link: the udpout target, a tcp/serial link's other end, or
[mavlink] vehicle_address); a vehicle heartbeat from anywhere else is counted
(`sysid_refused`) and changes nothing. [mavlink] vehicle_sysid fixes the id
from the start and nothing heard changes it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from adapters.clock import Utc
from adapters.session import Site
from gcs_plugin.cues.cue_select import CueSelection
from gcs_plugin.cues.cue_sink import CueSink
from gcs_plugin.cues.geo import GeoFix, track_to_fix
from gcs_plugin.cues.mavlink.config import CameraConfig, MavlinkConfig
from gcs_plugin.cues.mavlink.gimbal import GimbalCue
from gcs_plugin.cues.mavlink.interceptor import InterceptorCue
from gcs_plugin.cues.mavlink.link import MavlinkLink, MavutilTransport, Transport, mavlink2
from gcs_plugin.cues.mavlink.signing import SigningConfig, load_signing_key
from gcs_plugin.cues.mavlink.tlog import TlogWriter
from gcs_plugin.cues.mavlink.units import cm_s, deg_e7, heading_cdeg, mm, tslc_s
from gcs_plugin.cues.target_ids import TargetId, TargetIdentities
from gcs_plugin.types import Track, TrackStatus

__all__ = ["ADSB_BASE_FLAGS", "MavlinkCueSink", "adsb_message"]

MIN_HEADING_SPEED_M_S = 0.5
ADSB_BASE_FLAGS = (mavlink2.ADSB_FLAGS_VALID_COORDS | mavlink2.ADSB_FLAGS_VALID_ALTITUDE
                   | mavlink2.ADSB_FLAGS_VALID_VELOCITY | mavlink2.ADSB_FLAGS_VALID_CALLSIGN
                   | mavlink2.ADSB_FLAGS_VERTICAL_VELOCITY_VALID)
_NOT_VEHICLES = {mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                 mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB, mavlink2.MAV_TYPE_CAMERA}


def adsb_message(tid: TargetId, fix: GeoFix, now: Utc, simulated: bool) -> Any:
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
        mavlink2.ADSB_EMITTER_TYPE_UAV, tslc_s(now.seconds_since(fix.utc)), flags, 0)


class MavlinkCueSink(CueSink):
    """A CueSink that speaks MAVLink 2.

    Args:
        config: the [mavlink] configuration.
        site: the array's site, or a mapping array_id -> Site for several arrays.
        cameras: pan-tilt cameras to cue.
        tlog_path: write every sent packet here (None: no tlog).
        transport: where packets go (default: a pymavlink connection to config.url).
        identities: shared ICAO/callsign allocation (default: one from config).

    Tlog stamps are the `now` of the call that sends the packet (signing timestamps are the
    system clock's: see MavlinkLink).
    """

    def __init__(self, config: MavlinkConfig, site: Site | Mapping[str, Site],
                 cameras: Sequence[CameraConfig] = (), tlog_path: str | Path | None = None,
                 transport: Transport | None = None,
                 identities: TargetIdentities | None = None) -> None:
        self.config = config
        self._now: Utc | None = None
        self._sites = site
        signing = None
        if config.signing_key_file is not None:
            signing = SigningConfig(key=load_signing_key(config.signing_key_file),
                                    require_signed=bool(config.require_signed),
                                    link_id=config.signing_link_id)
        tlog = TlogWriter(tlog_path) if tlog_path is not None else None
        try:
            tr = transport if transport is not None else MavutilTransport(
                config.url, config.baud, peer=config.vehicle_address)
        except Exception:
            if tlog is not None:
                tlog.close()
            raise
        self.link = MavlinkLink(tr, config.source_system, config.source_component, tlog=tlog,
                                signing=signing, clock=self._clock)
        self.identities = identities or TargetIdentities(config.icao_base, config.icao_count,
                                                         config.callsign_prefix)
        self.gimbals = [GimbalCue(c, self.link) for c in cameras]
        self._interceptor: InterceptorCue | None = None
        self._confirmed: dict[tuple[str, int], Track] = {}
        self._next_adsb: dict[tuple[str, int], Utc] = {}
        self._next_hb: Utc | None = None
        self._simulated: dict[str, bool] = {}
        self.vehicle_sysid: int | None = config.vehicle_sysid
        if self.vehicle_sysid is not None:
            self.link.source_system = self.vehicle_sysid
        self.sysid_refused = 0
        self.adsb_sent = 0
        self._choice: CueSelection | None = None
        self._closed = False

    def _clock(self) -> Utc:
        return self._now if self._now is not None else Utc.now()

    def simulated(self, array_id: str) -> bool:
        """Whether the tracks of this array go out with ADSB_FLAGS_SIMULATED."""
        return self.config.simulated or self._simulated.get(array_id, False)

    def on_stream(self, array_id: str, simulated: bool) -> None:
        self._simulated[array_id] = bool(simulated)

    def counters(self) -> dict[str, Any]:
        """{"mavlink": sent, sent_by_type, signing_rejected, foreign_dropped (udpout
        datagrams not from the target), sysid_refused (vehicle heartbeats not from the
        configured peer), vehicle_sysid, adsb_sent, gimbals: per camera commands /
        configures / refusals / in_control}."""
        return {"mavlink": {
            "sent": self.link.sent, "sent_by_type": dict(sorted(self.link.sent_by_type.items())),
            "signing_rejected": self.link.rejected,
            "foreign_dropped": int(getattr(self.link.transport, "foreign_dropped", 0)),
            "sysid_refused": self.sysid_refused, "vehicle_sysid": self.vehicle_sysid,
            "adsb_sent": self.adsb_sent,
            "gimbal_refusals": sum(g.refusals for g in self.gimbals),
            "cue_choice": None if self._choice is None else self._choice.describe(),
            "gimbals": {g.camera.name: {"commands": g.commands_sent,
                                        "commands_on_choice": g.commands_on_choice,
                                        "configures": g.configures_sent,
                                        "refusals": g.refusals, "in_control": g.in_control}
                        for g in self.gimbals}}}

    def select(self, choice: CueSelection | None) -> None:
        """The operator's choice of the track the cameras follow (None: the nearest)."""
        self._choice = choice

    def chosen_key(self) -> tuple[str, int] | None:
        """The (array_id, track_id) the choice names now (an address or callsign looked up
        in the identities handed out), or None."""
        c = self._choice
        if c is None:
            return None
        if c.track is not None:
            return c.track
        return self.identities.find(icao=c.icao, callsign=c.callsign)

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
        for msg, from_peer in self.link.poll_from():
            if msg.get_type() == "HEARTBEAT" and self.config.use_vehicle_sysid \
                    and self.vehicle_sysid is None \
                    and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID \
                    and msg.type not in _NOT_VEHICLES:
                if from_peer:
                    self.vehicle_sysid = int(msg.get_srcSystem())
                    self.link.source_system = self.vehicle_sysid
                else:
                    self.sysid_refused += 1
            for g in self.gimbals:
                g.handle(msg)

    def _heartbeat_if_due(self, now: Utc) -> None:
        nxt = self._next_hb
        if nxt is not None and now < nxt:
            return
        period = 1.0 / self.config.heartbeat_hz
        late = nxt is None or now.seconds_since(nxt) > period
        self._next_hb = now + period if late or nxt is None else nxt + period
        self.link.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3))

    def _interceptor_cue(self, now: Utc) -> InterceptorCue | None:
        ic = self.config.interceptor
        if not (ic.follow_target or ic.virtual_systems):
            return None
        if self._interceptor is None:
            self._interceptor = InterceptorCue(ic, self.link, self.config.heartbeat_hz, now)
        return self._interceptor

    def _forget(self, key: tuple[str, int]) -> None:
        self._confirmed.pop(key, None)
        self._next_adsb.pop(key, None)
        if self._interceptor is not None:
            self._interceptor.drop(key)

    def _set_now(self, now: Utc) -> None:
        if not isinstance(now, Utc):
            raise TypeError(f"now must be a Utc instant, got {now!r}")
        self._now = now

    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
        if self._closed:
            return
        self._set_now(now)
        self._poll()
        self._heartbeat_if_due(now)
        key = (array_id, int(track.track_id))
        if track.status != TrackStatus.CONFIRMED:
            self._forget(key)
            return
        self._confirmed[key] = track
        site = self.site_for(array_id)
        tid = self.identities.get(array_id, track.track_id)
        fix = track_to_fix(track, site)
        due = self._next_adsb.get(key)
        if due is None or now >= due:
            period = 1.0 / self.config.adsb_rate_hz
            self._next_adsb[key] = now + period if due is None or now.seconds_since(due) > period \
                else due + period
            self.link.send(adsb_message(tid, fix, now, self.simulated(array_id)))
            self.adsb_sent += 1
        inter = self._interceptor_cue(now)
        if inter is not None:
            inter.update(key, tid, fix, site.alt_amsl, now)
        self._cue_gimbals(now)

    def _cue_gimbals(self, now: Utc) -> None:
        """Each camera aims at the tracks predicted to now (its send time) + its latency."""
        if not self.gimbals or not self._confirmed:
            return
        for g in self.gimbals:
            lead_to = now + g.camera.latency_s
            fixes = [(key, track_to_fix(tr, self.site_for(key[0]),
                                        at=max(lead_to, tr.require_utc())))
                     for key, tr in sorted(self._confirmed.items())]
            g.update(fixes, now, self.chosen_key())

    def tick(self, now: Utc) -> None:
        if self._closed:
            return
        self._set_now(now)
        self._poll()
        self._heartbeat_if_due(now)
        if self._interceptor is not None:
            self._interceptor.tick(now)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        now = self._clock()
        for g in self.gimbals:
            g.release(now)
        self.link.close()
