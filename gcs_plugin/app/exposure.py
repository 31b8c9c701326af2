"""What of a site reaches beyond this machine: every listener on a non-loopback address
(zenoh, SBS-1, MAVLink udpin/tcpin), every connection out to another host, and the
check that refuses an unauthenticated listener unless `[zenoh] allow_insecure_remote`.

Zenoh can authenticate (mutual TLS, `[zenoh.tls]`); SBS-1 and MAVLink cannot (MAVLink 2
signing authenticates messages, not who may connect), so a non-loopback SBS-1 or MAVLink
listener is always unauthenticated. The one switch `[zenoh] allow_insecure_remote = true`
accepts all of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from adapters.zenoh_config import ZenohSettings, is_loopback_host, parse_endpoint


class SiteConfig(Protocol):
    """What of gcs_plugin.app.config.SiteConfig the checks read (config calls them, so
    this module cannot import it)."""

    @property
    def zenoh(self) -> ZenohSettings: ...
    @property
    def sbs(self) -> Any: ...
    @property
    def mavlink(self) -> Any: ...
    @property
    def arrays(self) -> Sequence[Any]: ...

MAVLINK_LISTENERS = ("udpin", "udp", "tcpin", "udpbcast")
"""pymavlink URL schemes that bind a socket other hosts can send to."""
MAVLINK_CLIENTS = ("udpout", "tcp")
"""pymavlink URL schemes that send to (connect to) HOST:PORT."""


@dataclass(frozen=True)
class Exposure:
    """One thing other hosts can reach.

    Attributes:
        service: "zenoh", "sbs" or "mavlink".
        endpoint: as configured (`tcp/0.0.0.0:7447`, `0.0.0.0:30003`, `udpin:0.0.0.0:14550`).
        authenticated: only holders of a site certificate get in (zenoh mutual TLS).
    """

    service: str
    endpoint: str
    authenticated: bool

    def describe(self) -> str:
        """`zenoh tcp/0.0.0.0:7447 (no TLS)`."""
        how = "mutual TLS" if self.authenticated else "no TLS"
        return f"{self.service} {self.endpoint} ({how})"


def _mavlink_host(url: str) -> tuple[str, str] | None:
    """(scheme, host) of a network MAVLink URL, None for a serial device."""
    parts = url.split(":")
    if len(parts) != 3:
        return None
    return parts[0], parts[1]


def site_exposures(cfg: SiteConfig) -> list[Exposure]:
    """Every listener of `cfg` on a non-loopback address (zenoh listen endpoints and
    multicast scouting, the SBS-1 feed when enabled, a MAVLink udpin/udp/tcpin/udpbcast)."""
    out = [Exposure("zenoh", what, auth) for what, auth in cfg.zenoh.exposures()]
    if cfg.sbs is not None and cfg.sbs.enabled and not is_loopback_host(cfg.sbs.host):
        out.append(Exposure("sbs", f"{cfg.sbs.host}:{cfg.sbs.port}", False))
    if cfg.mavlink is not None:
        sh = _mavlink_host(cfg.mavlink.url)
        if sh is not None and sh[0] in MAVLINK_LISTENERS and not is_loopback_host(sh[1]):
            out.append(Exposure("mavlink", cfg.mavlink.url, False))
    return out


def remote_peers(cfg: SiteConfig) -> list[str]:
    """Connections `cfg` opens to other hosts: zenoh connect endpoints, a MAVLink
    udpout/tcp target off loopback (whose reply socket then takes datagrams too)."""
    out = [f"zenoh {ep}" for ep in cfg.zenoh.connect if not is_loopback_host(parse_endpoint(ep)[1])]
    if cfg.mavlink is not None:
        sh = _mavlink_host(cfg.mavlink.url)
        if sh is not None and sh[0] in MAVLINK_CLIENTS and not is_loopback_host(sh[1]):
            out.append(f"mavlink {cfg.mavlink.url}")
    return out


def loopback_only(cfg: SiteConfig) -> bool:
    """True only when nothing listens off loopback and nothing connects off it."""
    return not site_exposures(cfg) and not remote_peers(cfg)


def check_site_security(cfg: SiteConfig) -> None:
    """Refuse an unauthenticated exposure without the opt-in, and an access table that
    does not name the configured arrays.

    Raises:
        ValueError: one line naming every unauthenticated listener and the way out.
    """
    bad = [e.describe() for e in site_exposures(cfg) if not e.authenticated]
    if bad and not cfg.zenoh.allow_insecure_remote:
        raise ValueError(f"reachable from the network without authentication: {', '.join(bad)} "
                         "(bind 127.0.0.1, use zenoh tls/ endpoints with [zenoh.tls], or set "
                         "[zenoh] allow_insecure_remote = true to accept)")
    access = cfg.zenoh.access
    if access is not None:
        ids = [a.array_id for a in cfg.arrays]
        named = [a for a, _ in access.nodes]
        unknown = [a for a in named if a not in ids]
        if unknown:
            raise ValueError(f"[zenoh.access].nodes: {unknown} not configured arrays "
                             f"(arrays: {ids})")
        missing = [a for a in ids if a not in named]
        if missing:
            raise ValueError(f"[zenoh.access].nodes: no certificate name for array(s) "
                             f"{missing} (nobody could publish them)")
