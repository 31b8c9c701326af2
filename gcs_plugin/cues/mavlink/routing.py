"""Inside MAVProxy: which link each cue message takes (the vehicle or the ground stations).

MAVProxy has one *master* link (the vehicle: autopilot, gimbal manager,
companion) and any number of *outputs* (QGroundControl, Mission Planner, other
GCSes). `MavproxyRouter` is the `Transport` our `MavlinkLink` writes to inside
MAVProxy; it reads each packet's message id from the MAVLink header and writes
it where it is meant for:

| message                                      | master (vehicle)     | outputs (GCS) |
|----------------------------------------------|----------------------|---------------|
| COMMAND_LONG (DO_GIMBAL_MANAGER_CONFIGURE)   | yes                  | no            |
| COMMAND_INT (DO_SET_ROI_LOCATION)            | yes                  | no            |
| GIMBAL_MANAGER_SET_PITCHYAW                  | yes                  | no            |
| FOLLOW_TARGET                                | yes                  | no            |
| ADSB_VEHICLE                                 | with adsb_to_vehicle | yes           |
| HEARTBEAT (ours and virtual target systems') | yes                  | yes           |
| GLOBAL_POSITION_INT (virtual target systems) | yes                  | yes           |
| any other message                            | no                   | yes           |

Why: gimbal manager commands, ROI and FOLLOW_TARGET address the vehicle (its
gimbal manager or its Follow mode), and the replies (COMMAND_ACK,
GIMBAL_MANAGER_STATUS) come back from the master, so the camera handshake
completes. ADSB_VEHICLE is for the GCS maps; the vehicle gets it too only when
opted in for its own avoidance (ArduPilot AP_Avoidance / PX4 traffic
avoidance read MAVLink ADSB_VEHICLE), since on a radio link it costs
bandwidth. Our HEARTBEAT goes both ways: the heartbeat microservice asks every
component to announce itself on every link, and the vehicle's router learns
where our component is. Virtual target systems (HEARTBEAT + GLOBAL_POSITION_INT)
go both ways: a GCS shows them on its map, and a vehicle's Follow mode
(FOLL_SYSID) or a mount told MAV_CMD_DO_SET_ROI_SYSID reads them. MAVProxy
itself does not echo what we write to the master onto its outputs (or back),
so nothing is sent twice on one link.

The master is MAVProxy's currently selected master link (`mpstate.master()`);
with no master a vehicle-bound packet is dropped (not counted); on a udpin
master pymavlink drops it until the vehicle has spoken.
"""

from __future__ import annotations

import contextlib
import enum
from collections.abc import Callable, Sequence
from typing import Any

from gcs_plugin.cues.mavlink.link import Transport, mavlink2

__all__ = ["MavproxyRouter", "Route", "message_id", "route_of"]

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE


class Route(enum.Flag):
    """Where one packet goes."""

    MASTER = enum.auto()
    OUTPUTS = enum.auto()


_TO_MASTER = frozenset({
    mavlink2.MAVLINK_MSG_ID_COMMAND_LONG,
    mavlink2.MAVLINK_MSG_ID_COMMAND_INT,
    mavlink2.MAVLINK_MSG_ID_GIMBAL_MANAGER_SET_PITCHYAW,
    mavlink2.MAVLINK_MSG_ID_FOLLOW_TARGET,
})
_TO_BOTH = frozenset({
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
})


def message_id(packet: bytes) -> int:
    """The message id in a MAVLink 1 or 2 packet's header.

    Raises:
        ValueError: the bytes do not start with a MAVLink header (their first bytes named).
    """
    if len(packet) >= 10 and packet[0] == _MAGIC_V2:
        return int.from_bytes(packet[7:10], "little")
    if len(packet) >= 6 and packet[0] == _MAGIC_V1:
        return int(packet[5])
    raise ValueError(f"not a MAVLink packet: starts with {packet[:10].hex()!r}")


def route_of(packet: bytes, adsb_to_vehicle: bool) -> Route:
    """The links one packet takes (see the module docstring's table)."""
    msgid = message_id(packet)
    if msgid in _TO_MASTER:
        return Route.MASTER
    if msgid in _TO_BOTH:
        return Route.MASTER | Route.OUTPUTS
    if msgid == mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE and adsb_to_vehicle:
        return Route.MASTER | Route.OUTPUTS
    return Route.OUTPUTS


class MavproxyRouter(Transport):
    """Writes each packet to MAVProxy's master, its outputs or both; reads what the module
    was handed from the master (`feed`).

    Args:
        master: returns MAVProxy's current master link (a pymavlink mavfile) or None.
        outputs: returns MAVProxy's output links.
        adsb_to_vehicle: also send ADSB_VEHICLE to the master (the vehicle's own avoidance).

    Attributes:
        to_master, to_outputs: packets written per side (the outputs count is per packet,
            not per output link).
    """

    def __init__(self, master: Callable[[], Any | None], outputs: Callable[[], Sequence[Any]],
                 adsb_to_vehicle: bool = False) -> None:
        self._master = master
        self._outputs = outputs
        self.adsb_to_vehicle = bool(adsb_to_vehicle)
        self._rx = bytearray()
        self.to_master = 0
        self.to_outputs = 0

    @classmethod
    def of_mpstate(cls, mpstate: Any, adsb_to_vehicle: bool = False) -> MavproxyRouter:
        """The router of a MAVProxy state (`mpstate.master()`, `mpstate.mav_outputs`)."""
        def master() -> Any | None:
            get = getattr(mpstate, "master", None)
            return get() if callable(get) else None

        return cls(master, lambda: list(getattr(mpstate, "mav_outputs", [])), adsb_to_vehicle)

    def feed(self, packet: bytes) -> None:
        """Queue bytes of a master message for the sink's parser."""
        self._rx.extend(packet)

    def write(self, packet: bytes) -> None:
        route = route_of(packet, self.adsb_to_vehicle)
        if Route.MASTER in route:
            master = self._master()
            if master is not None:
                with contextlib.suppress(OSError):
                    master.write(packet)
                self.to_master += 1
        if Route.OUTPUTS in route:
            for out in self._outputs():
                with contextlib.suppress(OSError):
                    out.write(packet)
            self.to_outputs += 1

    def read(self) -> bytes:
        data = bytes(self._rx)
        self._rx.clear()
        return data
