"""Shared helpers of the MAVLink tests: a loopback UDP peer that parses MAVLink 2 with pymavlink."""

from __future__ import annotations

import socket
import time
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from adapters.clock import DEFAULT_SESSION_UTC_START, Utc
from adapters.session import Site

SITE = Site(name="testfield", lat=47.397742, lon=8.545594, alt_amsl=488.0, yaw_deg=30.0)
T0 = DEFAULT_SESSION_UTC_START
"""UTC of t = 0 of straight_flight streams (their tracks' utc = T0 + t)."""


def at(t_s: float) -> Utc:
    """The UTC instant of stream time t_s (s) of a straight_flight stream."""
    return T0 + float(t_s)


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


class UdpPeer:
    """A MAVLink peer on 127.0.0.1: receives on its own port, replies to whoever spoke last.

    Args:
        sysid, compid: ids of what it sends.
        key: signing key of its parser and sender (None: no signing).
        require_signed: reject unsigned messages (with a key).
    """

    def __init__(self, sysid: int = 250, compid: int = 190, key: bytes | None = None,
                 require_signed: bool = False) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 7
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.mav.signing.allow_unsigned_callback = (lambda m, i: not require_signed)
        self.peer: tuple[str, int] | None = None
        self.msgs: list[Any] = []
        self.raw: list[bytes] = []

    def poll(self) -> list[Any]:
        new: list[Any] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            self.peer = addr
            self.raw.append(data)
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    new.append(m)
        self.msgs.extend(new)
        return new

    def send(self, msg: Any, sign: bool = True, to: tuple[str, int] | None = None) -> None:
        dest = to or self.peer
        if dest is None:
            raise RuntimeError("peer has not heard anyone yet")
        old = self.mav.signing.sign_outgoing
        self.mav.signing.sign_outgoing = bool(sign and self.mav.signing.secret_key is not None)
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.signing.sign_outgoing = old
        self.sock.sendto(buf, dest)

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.msgs if m.get_type() == name]

    def close(self) -> None:
        self.sock.close()


def settle(peer: UdpPeer, seconds: float = 0.2) -> None:
    """Let loopback datagrams arrive, then poll."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        peer.poll()
        time.sleep(0.01)
    peer.poll()


def vehicle_heartbeat() -> Any:
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR,
                                             mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                             mavlink2.MAV_STATE_STANDBY, 3)


def flight_truth(t: float) -> np.ndarray:
    """Array-frame truth of the synthetic flight used in the tests, m."""
    return np.array([-50.0, 20.0, 30.0]) + np.array([5.0, 1.0, 0.5]) * t


P0 = np.array([-50.0, 20.0, 30.0])
V0 = np.array([5.0, 1.0, 0.5])


def subscribe_transponder(gcs: Any, tick: Any, t0: Utc, tries: int, got: list[Any]) -> Any:
    """Heartbeats (tick(t0 + 0.05 k), t0 a UTC instant, 20 ms apart) until the MAVSDK `gcs`
    knows our system, which must be the single system 200; then subscribe its Transponder so
    that every AdsbVehicle MAVSDK reads is appended to `got`. Returns the Transponder (keep
    it alive)."""
    from mavsdk.plugins.transponder import Transponder

    for k in range(tries):
        tick(t0 + k * 0.05)
        time.sleep(0.02)
        if gcs.get_systems():
            break
    systems = gcs.get_systems()
    assert [s.get_system_id() for s in systems] == [200]
    tp = Transponder(systems[0])
    tp.subscribe_transponder(lambda v, _ud: got.append(v))
    time.sleep(0.1)
    return tp
