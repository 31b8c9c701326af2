"""One MAVLink 2 link: transport, packing as one or more (system, component), tlog, signing.

Every cue module (ADSB, gimbal, interceptor, heartbeats) sends through a
`MavlinkLink`, so every packet is signed the same way and lands in the same
tlog. Packing is pymavlink's v2 `MAVLink` object (one per source id pair:
the cue system and, for the interceptor, one virtual system per target);
`send` never blocks. `poll` returns what arrived, already signature-checked.

Transports: `MavutilTransport` opens a pymavlink connection string
(udpout/udpin/tcp/tcpin/serial); the MAVProxy module uses its own transport
that writes to MAVProxy's outputs.

Inbound (what anyone who can reach our port may send):
- udpout: the reply socket is bound to 127.0.0.1 when the target is a loopback address
  (pymavlink leaves it unbound, so the first send binds it to 0.0.0.0), and only
  datagrams from the target address are read; others are dropped and counted
  (`MavutilTransport.foreign_dropped`).
- Every packet read says whether it came from the configured peer (`Transport.read_from`):
  the udpout target; the other end of a tcp client or serial link; for udpin/udp/tcpin
  only the `peer` address given (`[mavlink] vehicle_address`). The cue sink latches a
  vehicle system id only from the peer.
"""

from __future__ import annotations

import abc
import contextlib
import ipaddress
import socket
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from adapters.clock import Utc
from gcs_plugin.cues.mavlink.signing import SigningConfig, apply_signing
from gcs_plugin.cues.mavlink.tlog import TlogWriter

__all__ = ["MavlinkLink", "MavutilTransport", "NullTransport", "Transport", "mavlink2"]


class Transport(abc.ABC):
    """Bytes out, bytes in; never blocks."""

    @abc.abstractmethod
    def write(self, packet: bytes) -> None:
        """Send one packet (drop it if the peer is not there)."""

    def read(self) -> bytes:
        """Whatever bytes have arrived (b"" if none)."""
        return b""

    def read_from(self) -> list[tuple[bytes, bool]]:
        """What arrived, each piece with whether it came from the configured peer (default:
        `read()`, from the peer: a transport with one peer, like MAVProxy's master)."""
        data = self.read()
        return [(data, True)] if data else []

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the port. Idempotent."""


class NullTransport(Transport):
    """Sends nowhere (a replay that only writes cues.tlog)."""

    def write(self, packet: bytes) -> None:
        return None


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _parse_peer(peer: str) -> tuple[str, int | None]:
    """"HOST" or "HOST:PORT" -> (IPv4 address, port or None); ValueError naming it."""
    host, _, port = peer.partition(":")
    try:
        ip = socket.gethostbyname(host)
        return ip, (int(port) if port else None)
    except (OSError, ValueError, UnicodeError):
        raise ValueError(f"MAVLink peer address {peer!r}: expected HOST or HOST:PORT") from None


class MavutilTransport(Transport):
    """A pymavlink connection string as a transport.

    Args:
        url: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial device.
        baud: serial baud rate.
        peer: "HOST" or "HOST:PORT" whose packets count as from the configured peer on a
            udpin/udp/tcpin link (None: none there). A udpout's peer is its target, a tcp
            client's or serial link's the other end.

    Counters: `foreign_dropped`: udpout datagrams from an address other than the target.
    """

    def __init__(self, url: str, baud: int = 57600, peer: str | None = None) -> None:
        # function-local (start-up time): mavutil (serial ports, dialect loading) loads only
        # when a link is opened; encoding needs only the dialect imported at the top
        from pymavlink import mavutil

        self.kind = url.split(":", 1)[0] if ":" in url else "serial"
        self._peer = _parse_peer(peer) if peer is not None else None
        self._target: tuple[str, int] | None = None
        if self.kind == "udpout":
            host, _, port = url[len("udpout:"):].rpartition(":")
            try:
                self._target = (socket.gethostbyname(host), int(port))
            except (OSError, ValueError, UnicodeError) as exc:
                raise ValueError(f"cannot open MAVLink connection {url!r}: {exc}") from exc
        try:
            self._conn: Any = mavutil.mavlink_connection(url, baud=baud, dialect="common",
                                                         autoreconnect=True)
            if self._target is not None and _is_loopback(self._target[0]):
                # replies only from this machine (pymavlink's first sendto binds 0.0.0.0)
                self._conn.port.bind(("127.0.0.1", 0))
        except OSError as exc:
            raise ValueError(f"cannot open MAVLink connection {url!r}: {exc}") from exc
        self.url = url
        self.foreign_dropped = 0

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound local (host, port) of a UDP/TCP connection (None for serial or before a
        udpout to a non-loopback target has sent)."""
        port = getattr(self._conn, "port", None)
        try:
            addr = port.getsockname() if port is not None else None
        except (AttributeError, OSError):
            return None
        return (str(addr[0]), int(addr[1])) if isinstance(addr, tuple) else None

    @property
    def local_port(self) -> int | None:
        """The bound local port of a UDP/TCP connection (None for serial)."""
        port = getattr(self._conn, "port", None)
        try:
            return int(port.getsockname()[1]) if port is not None else None
        except (AttributeError, OSError):
            return None

    def write(self, packet: bytes) -> None:
        with contextlib.suppress(OSError):  # peer gone; the next packet tries again
            self._conn.write(packet)

    def read(self) -> bytes:
        return b"".join(data for data, _ in self.read_from())

    def _from_peer(self, addr: Any) -> bool:
        if self._peer is None or not isinstance(addr, tuple):
            return False
        return addr[0] == self._peer[0] and self._peer[1] in (None, addr[1])

    def _recv_udp(self) -> tuple[bytes, Any] | None:
        try:
            data, addr = self._conn.port.recvfrom(65535)
        except OSError:  # nothing waiting (or ICMP port unreachable of a udpout)
            return None
        if self._conn.udp_server:  # udpin: pymavlink replies to every client heard
            self._conn.clients.add(addr)
            self._conn.clients_last_alive[addr] = time.time()
        return bytes(data), addr

    def read_from(self) -> list[tuple[bytes, bool]]:
        out: list[tuple[bytes, bool]] = []
        udp = self.kind in ("udpout", "udpin", "udp")
        for _ in range(64):
            if udp:
                got = self._recv_udp()
                if got is None:
                    break
                data, addr = got
                if self._target is not None:
                    if addr != self._target:
                        self.foreign_dropped += 1
                        continue
                    out.append((data, True))
                else:
                    out.append((data, self._from_peer(addr)))
                continue
            try:
                data = self._conn.recv(65535)
            except OSError:
                break
            if not data:
                break
            # tcp client / serial: the one other end; tcpin/udpbcast: whoever connected
            out.append((bytes(data), self.kind not in ("tcpin", "udpbcast")))
        return out

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


class MavlinkLink:
    """Packs, signs, sends and logs messages; parses and verifies what arrives.

    Args:
        transport: where bytes go.
        source_system, source_component: default source ids.
        tlog: writer that receives every packet sent (or None).
        signing: signing of outgoing and policy for incoming messages (or None).
        clock: the UTC instant of "now" for tlog stamps (the cue sink's injected now;
            default the system clock). Signing timestamps always start from the system
            clock: a receiver refuses signatures older than its own clock, so a link's
            signing time is the wall clock's, even in a replay that sends on the network.

    Counters: `sent` (packets), `sent_by_type` (message name -> packets), `rejected`
    (incoming packets dropped for a missing or bad signature: with a key, a packet with a
    wrong signature is always dropped, an unsigned one unless require_signed is false).
    """

    def __init__(self, transport: Transport, source_system: int, source_component: int,
                 tlog: TlogWriter | None = None, signing: SigningConfig | None = None,
                 clock: Callable[[], Utc] = Utc.now) -> None:
        self.transport = transport
        self.source_system = source_system
        self.source_component = source_component
        self._tlog = tlog
        self._signing = signing
        self._clock = clock
        self._mavs: dict[tuple[int, int], Any] = {}
        self._rx = self._new_mav(source_system, source_component)
        self._rx.robust_parsing = True
        self.sent = 0
        self.sent_by_type: Counter[str] = Counter()
        self.rejected = 0

    def _new_mav(self, sysid: int, compid: int) -> Any:
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if self._signing is not None:
            apply_signing(mav, self._signing, Utc.now().unix_s)
        return mav

    def _mav(self, sysid: int, compid: int) -> Any:
        key = (sysid, compid)
        if key not in self._mavs:
            self._mavs[key] = self._new_mav(sysid, compid)
        return self._mavs[key]

    def send(self, msg: Any, source_system: int | None = None,
             source_component: int | None = None) -> bytes:
        """Pack `msg` as MAVLink 2 from (source_system, source_component), send and log it.

        Returns the packet bytes.
        """
        mav = self._mav(self.source_system if source_system is None else source_system,
                        self.source_component if source_component is None else source_component)
        packet = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        self.transport.write(packet)
        if self._tlog is not None:
            self._tlog.write(packet, self._clock())
        self.sent += 1
        self.sent_by_type[msg.get_type()] += 1
        return packet

    def poll(self) -> list[Any]:
        """Messages that arrived since the last poll; unsigned/badly signed ones are dropped
        (and counted in `rejected`) when signing is required."""
        return [m for m, _ in self.poll_from()]

    def poll_from(self) -> list[tuple[Any, bool]]:
        """As `poll`, each message with whether it came from the configured peer
        (Transport.read_from)."""
        out: list[tuple[Any, bool]] = []
        for data, from_peer in self.transport.read_from():
            for m in self._rx.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    if "signature" in str(getattr(m, "reason", "")).lower():
                        self.rejected += 1
                    continue
                out.append((m, from_peer))
        return out

    def close(self) -> None:
        """Close the transport and the tlog. Idempotent."""
        self.transport.close()
        if self._tlog is not None:
            self._tlog.close()
