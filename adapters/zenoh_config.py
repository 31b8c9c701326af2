"""Zenoh session configuration: peer mode, explicit endpoints, no multicast scouting.

A zenoh peer with no `listen/endpoints` listens on `tcp/[::]:0` (every
interface); so this module always writes the listen list explicitly, and an
empty list means "listen nowhere". Multicast scouting is off unless asked for.

Endpoints are zenoh locators `proto/host:port` (e.g. `tcp/127.0.0.1:7447`).
"""

from __future__ import annotations

import ipaddress
import json
import socket
from dataclasses import dataclass, replace

import zenoh

MODES = ("peer", "client", "router")
PROTOCOLS = ("tcp", "udp", "quic", "tls", "unixsock-stream", "ws")


def parse_endpoint(endpoint: str) -> tuple[str, str, int]:
    """Split `proto/host:port` into (proto, host, port); ValueError naming the endpoint.

    IPv6 hosts are written in brackets: `tcp/[::1]:7447`.
    """
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"zenoh endpoint {endpoint!r}: expected 'proto/host:port'")
    proto, _, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    if proto not in PROTOCOLS:
        raise ValueError(f"zenoh endpoint {endpoint!r}: protocol {proto!r} not one of {PROTOCOLS}")
    host, sep, port_s = addr.rpartition(":")
    if not sep or not host:
        raise ValueError(f"zenoh endpoint {endpoint!r}: expected 'proto/host:port'")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"zenoh endpoint {endpoint!r}: port {port_s!r} is not an integer"
                         ) from None
    if not 0 <= port <= 65535:
        raise ValueError(f"zenoh endpoint {endpoint!r}: port {port} outside 0..65535")
    return proto, host.strip("[]"), port


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether the endpoint's host is a loopback address (127.0.0.0/8, ::1, localhost)."""
    _, host, _ = parse_endpoint(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ZenohSettings:
    """How one process opens its zenoh session.

    Attributes:
        mode: "peer" (default), "client" or "router".
        listen: endpoints this process listens on; empty = listen nowhere.
        connect: endpoints this process connects to (retried in the background).
        multicast_scouting: enable UDP multicast scouting (off: nothing but `listen` is bound).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r}: expected one of {MODES}")
        for ep in (*self.listen, *self.connect):
            parse_endpoint(ep)
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))

    def as_node(self) -> ZenohSettings:
        """The settings a mic node (publisher) derives from the plugin's: listen nowhere,
        connect to everything the plugin listens on or connects to."""
        seen = dict.fromkeys((*self.listen, *self.connect))
        return replace(self, listen=(), connect=tuple(seen))

    def with_overrides(self, listen: list[str] | None = None,
                       connect: list[str] | None = None) -> ZenohSettings:
        """Replace listen and/or connect lists (None keeps the current one)."""
        return replace(self,
                       listen=self.listen if listen is None else tuple(listen),
                       connect=self.connect if connect is None else tuple(connect))

    def loopback_only(self) -> bool:
        """True if every listen endpoint is loopback and multicast scouting is off."""
        return (not self.multicast_scouting) and all(is_loopback_endpoint(e) for e in self.listen)


def make_zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the zenoh.Config for `settings` (listen list always explicit)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session; ValueError naming the endpoints if zenoh refuses."""
    try:
        return zenoh.open(make_zenoh_config(settings))
    except zenoh.ZError as exc:
        raise ValueError(f"cannot open zenoh session (listen={list(settings.listen)}, "
                         f"connect={list(settings.connect)}): {exc}") from exc


def free_loopback_endpoint() -> str:
    """A `tcp/127.0.0.1:<port>` endpoint on a port that is free right now (tests, harness)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def loopback_pair() -> tuple[ZenohSettings, ZenohSettings]:
    """(listener, connector) settings on a fresh loopback port, multicast scouting off."""
    ep = free_loopback_endpoint()
    return ZenohSettings(listen=(ep,)), ZenohSettings(connect=(ep,))
