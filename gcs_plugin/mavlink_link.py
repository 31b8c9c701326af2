"""One MAVLink 2 link: transport, packing as one or more (system, component), tlog, signing.

Every cue module (ADSB, gimbal, interceptor, heartbeats) sends through a
`MavlinkLink`, so every packet is signed the same way and lands in the same
tlog. Packing is pymavlink's v2 `MAVLink` object (one per source id pair:
the cue system and, for the interceptor, one virtual system per target);
`send` never blocks. `poll` returns what arrived, already signature-checked.

Transports: `MavutilTransport` opens a pymavlink connection string
(udpout/udpin/tcp/tcpin/serial); the MAVProxy module uses its own transport
that writes to MAVProxy's outputs.
"""

from __future__ import annotations

import abc
import contextlib
from collections import Counter
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from adapters.clock import Utc
from gcs_plugin.signing import SigningConfig, apply_signing
from gcs_plugin.tlog import TlogWriter

__all__ = ["MavlinkLink", "MavutilTransport", "NullTransport", "Transport", "mavlink2"]


class Transport(abc.ABC):
    """Bytes out, bytes in; never blocks."""

    @abc.abstractmethod
    def write(self, packet: bytes) -> None:
        """Send one packet (drop it if the peer is not there)."""

    def read(self) -> bytes:
        """Whatever bytes have arrived (b"" if none)."""
        return b""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the port. Idempotent."""


class NullTransport(Transport):
    """Sends nowhere (a replay that only writes cues.tlog)."""

    def write(self, packet: bytes) -> None:
        return None


class MavutilTransport(Transport):
    """A pymavlink connection string as a transport.

    Args:
        url: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial device.
        baud: serial baud rate.
    """

    def __init__(self, url: str, baud: int = 57600) -> None:
        from pymavlink import mavutil

        try:
            self._conn: Any = mavutil.mavlink_connection(url, baud=baud, dialect="common",
                                                         autoreconnect=True)
        except OSError as exc:
            raise ValueError(f"cannot open MAVLink connection {url!r}: {exc}") from exc
        self.url = url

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
        chunks: list[bytes] = []
        for _ in range(64):
            try:
                data = self._conn.recv(65535)
            except OSError:
                break
            if not data:
                break
            chunks.append(bytes(data))
        return b"".join(chunks)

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
    (incoming packets dropped for a missing or bad signature).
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
        data = self.transport.read()
        if not data:
            return []
        out: list[Any] = []
        msgs = self._rx.parse_buffer(data) or []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self.rejected += 1
                continue
            out.append(m)
        return out

    def close(self) -> None:
        """Close the transport and the tlog. Idempotent."""
        self.transport.close()
        if self._tlog is not None:
            self._tlog.close()
