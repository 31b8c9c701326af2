"""Zenoh session configuration: peer mode, explicit endpoints, no multicast scouting,
optional mutual TLS and access control.

A zenoh peer with no `listen/endpoints` listens on `tcp/[::]:0` (every
interface); so this module always writes the listen list explicitly, and an
empty list means "listen nowhere". Multicast scouting is off unless asked for.

Endpoints are zenoh locators `proto/host:port` (e.g. `tcp/127.0.0.1:7447`).

Security (zenoh 1.x's own, `transport.link.tls.*` and `access_control`):
  - `ZenohTls`: mutual TLS. Every link is `tls/HOST:PORT`, both ends present a
    certificate signed by the site CA (`cuas certs`), plain tcp is not accepted
    (`transport.link.protocols = ["tls"]`).
  - `ZenohAccess`: zenoh access control, default deny on ingress: only the certificate
    named for an array may put its audio, answer its info query and hold its alive
    token; only the plugin's certificate may put `cuas/<site>/tracks/**` and hold the
    plugin's tokens. Subjects are certificate common names, so it needs `ZenohTls`.
  - A listener on a non-loopback address without TLS, and multicast scouting, are
    refused (ValueError) unless `allow_insecure_remote`.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from adapters.zenoh_keys import (
    alive_key,
    alive_token_key,
    audio_key,
    info_key,
    plugin_key,
    tracks_key,
)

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


def is_loopback_host(host: str) -> bool:
    """Whether `host` is a loopback address (127.0.0.0/8, ::1, [::1], localhost); a wildcard
    (0.0.0.0, ::), a LAN address or any other host name is not."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether the endpoint's host is a loopback address (127.0.0.0/8, ::1, localhost)."""
    return is_loopback_host(parse_endpoint(endpoint)[1])


AUTHENTICATED_PROTOCOLS = ("tls", "quic")
"""Protocols whose links carry zenoh's TLS (certificates from `ZenohTls`)."""
MULTICAST_SCOUTING = "udp/224.0.0.224:7446"
"""Zenoh's default multicast scouting group (bound on every interface when enabled)."""
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
"""Every message kind zenoh's access control filters."""


@dataclass(frozen=True)
class ZenohTls:
    """Mutual TLS for every zenoh link of this process (`[zenoh.tls]`).

    Attributes:
        root_ca_certificate: the site CA's certificate (PEM): peers must present a
            certificate it signed, on both ends of a link.
        certificate: this process's certificate (PEM), used to listen and to connect.
        private_key: its private key (PEM).
        verify_name_on_connect: check the listener's certificate names the host of the
            `tls/HOST:PORT` endpoint connected to (subjectAltName).
    """

    root_ca_certificate: Path
    certificate: Path
    private_key: Path
    verify_name_on_connect: bool = True

    def __post_init__(self) -> None:
        for name in ("root_ca_certificate", "certificate", "private_key"):
            path = Path(getattr(self, name))
            object.__setattr__(self, name, path)
            if not path.is_file():
                raise ValueError(f"tls.{name} = {str(path)!r}: no such file (make one with "
                                 "`cuas certs init/node`)")

    def as_json(self) -> dict[str, Any]:
        """zenoh's `transport.link.tls` object (mTLS on)."""
        return {"root_ca_certificate": str(self.root_ca_certificate),
                "listen_certificate": str(self.certificate),
                "listen_private_key": str(self.private_key),
                "connect_certificate": str(self.certificate),
                "connect_private_key": str(self.private_key),
                "enable_mtls": True,
                "verify_name_on_connect": self.verify_name_on_connect}


@dataclass(frozen=True)
class ZenohAccess:
    """Zenoh access control for one site (`[zenoh.access]`): who may put what.

    Attributes:
        site: the site name (the `cuas/<site>/...` chunk of the keys it guards).
        nodes: (array id, certificate common name of its mic node) pairs: only that
            certificate may put `cuas/<site>/array/<id>/audio`, reply on `.../info` and
            declare the `.../alive/<source>` token.
        plugin: certificate common name of the plugin (`cuas run`, its workers,
            `cuas record`): the only one that may put `cuas/<site>/tracks/**` and declare
            `cuas/<site>/plugin/**` tokens.
    """

    site: str
    nodes: tuple[tuple[str, str], ...]
    plugin: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "nodes", tuple((str(a), str(c)) for a, c in self.nodes))
        ids = [a for a, _ in self.nodes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"access.nodes: array ids repeated in {ids}")
        for a, cn in (*self.nodes, ("plugin", self.plugin)):
            if not isinstance(cn, str) or not cn.strip():
                raise ValueError(f"access: certificate name for {a!r} = {cn!r}: expected "
                                 "the common name of a certificate")

    def acl_json(self) -> dict[str, Any]:
        """zenoh's `access_control` object: default deny; declarations and queries from
        any authenticated peer; everything egress; data ingress only as listed."""
        s = self.site
        rules: list[dict[str, Any]] = [
            {"id": "cuas-declare", "permission": "allow", "flows": ["ingress", "egress"],
             "messages": ["declare_subscriber", "declare_queryable", "query",
                          "declare_liveliness_subscriber", "liveliness_query"],
             "key_exprs": ["**"]},
            {"id": "cuas-egress", "permission": "allow", "flows": ["egress"],
             "messages": list(ACL_MESSAGES), "key_exprs": ["**"]},
            {"id": "cuas-plugin", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "delete", "reply", "liveliness_token"],
             "key_exprs": [tracks_key(s, "**"), plugin_key(s, "**")]},
        ]
        subjects: list[dict[str, Any]] = [
            {"id": "cuas-anyone"},
            {"id": "cuas-plugin", "cert_common_names": [self.plugin]},
        ]
        policies: list[dict[str, Any]] = [
            {"id": "cuas-anyone", "rules": ["cuas-declare", "cuas-egress"],
             "subjects": ["cuas-anyone"]},
            {"id": "cuas-plugin", "rules": ["cuas-plugin"], "subjects": ["cuas-plugin"]},
        ]
        for i, (array_id, cn) in enumerate(self.nodes):
            rid = f"cuas-node-{i}"
            rules.append({"id": rid, "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "delete", "reply", "liveliness_token"],
                          "key_exprs": [audio_key(s, array_id), info_key(s, array_id),
                                        alive_key(s, array_id),
                                        alive_token_key(s, array_id, "**")]})
            subjects.append({"id": rid, "cert_common_names": [cn]})
            policies.append({"id": rid, "rules": [rid], "subjects": [rid]})
        return {"enabled": True, "default_permission": "deny", "rules": rules,
                "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class ZenohSettings:
    """How one process opens its zenoh session.

    Attributes:
        mode: "peer" (default), "client" or "router".
        listen: endpoints this process listens on; empty = listen nowhere.
        connect: endpoints this process connects to (retried in the background).
        multicast_scouting: enable UDP multicast scouting (off: nothing but `listen` is bound).
        tls: mutual TLS for every link (then every endpoint must be tls/ or quic/), or None.
        access: access control by certificate name (needs `tls`), or None.
        allow_insecure_remote: accept what `exposures()` reports as unauthenticated
            (plaintext listeners on non-loopback addresses, multicast scouting); without it
            they raise ValueError.

    Raises:
        ValueError: a bad endpoint, a plaintext endpoint with `tls`, a tls/ endpoint
            without it, `access` without `tls`, or an unauthenticated exposure.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls: ZenohTls | None = None
    access: ZenohAccess | None = field(default=None)
    allow_insecure_remote: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r}: expected one of {MODES}")
        for ep in (*self.listen, *self.connect):
            proto, _, _ = parse_endpoint(ep)
            if self.tls is None and proto in AUTHENTICATED_PROTOCOLS:
                raise ValueError(f"zenoh endpoint {ep!r}: {proto}/ needs certificates "
                                 "([zenoh.tls]: root_ca_certificate, certificate, private_key)")
            if self.tls is not None and proto not in AUTHENTICATED_PROTOCOLS:
                raise ValueError(f"zenoh endpoint {ep!r}: with [zenoh.tls] every endpoint must "
                                 f"be tls/HOST:PORT (a {proto}/ link is not authenticated)")
        if self.access is not None and self.tls is None:
            raise ValueError("zenoh access control needs [zenoh.tls] (its subjects are "
                             "certificate common names)")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        bad = self.unauthenticated_exposures()
        if bad and not self.allow_insecure_remote:
            raise ValueError(f"zenoh would be reachable from the network without TLS: "
                             f"{', '.join(bad)} (listen on 127.0.0.1, use tls/ endpoints with "
                             "[zenoh.tls] (`cuas certs`), or set [zenoh] allow_insecure_remote "
                             "= true)")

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

    def exposures(self) -> list[tuple[str, bool]]:
        """What other hosts can reach: (what, authenticated) for each non-loopback listen
        endpoint and, when enabled, the multicast scouting group (never authenticated)."""
        out = [(ep, parse_endpoint(ep)[0] in AUTHENTICATED_PROTOCOLS)
               for ep in self.listen if not is_loopback_endpoint(ep)]
        if self.multicast_scouting:
            out.append((f"{MULTICAST_SCOUTING} (multicast scouting)", False))
        return out

    def unauthenticated_exposures(self) -> list[str]:
        """The `exposures()` that anyone on the network can use without a certificate."""
        return [what for what, authenticated in self.exposures() if not authenticated]

    def loopback_only(self) -> bool:
        """True if every listen and connect endpoint is loopback and multicast scouting
        is off."""
        return (not self.multicast_scouting) and all(
            is_loopback_endpoint(e) for e in (*self.listen, *self.connect))


def make_zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the zenoh.Config for `settings` (listen list always explicit)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    if settings.tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(settings.tls.as_json()))
        conf.insert_json5("transport/link/protocols", json.dumps(list(AUTHENTICATED_PROTOCOLS)))
    if settings.access is not None:
        conf.insert_json5("access_control", json.dumps(settings.access.acl_json()))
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
