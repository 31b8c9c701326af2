"""Stable identities for tracks on the GCS map: ICAO address, callsign, track number.

A track (array_id, track_id) gets the next number n = 0, 1, 2, ... the first
time it is asked for, and keeps it: ICAO address = icao_base + (n mod
icao_count), callsign = prefix + 4-digit (n + 1) (e.g. "CUAS0001"). The ADSB,
SBS-1 and interceptor cues share one `TargetIdentities`, so a GCS sees the
same address from every feed.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TargetId", "TargetIdentities"]


@dataclass(frozen=True)
class TargetId:
    """Identity of one track: number n (0-based), ICAO address (24-bit), callsign (<= 8 chars)."""

    number: int
    icao: int
    callsign: str

    @property
    def icao_hex(self) -> str:
        """The address as 6 upper-case hex digits (SBS-1 HexIdent)."""
        return f"{self.icao:06X}"


class TargetIdentities:
    """Hands out identities from a range.

    Args:
        icao_base: first address (24-bit).
        icao_count: number of addresses (reused round-robin after that many tracks).
        callsign_prefix: 1-4 characters.
    """

    def __init__(self, icao_base: int = 0xF0C000, icao_count: int = 256,
                 callsign_prefix: str = "CUAS") -> None:
        if icao_base < 0 or icao_count < 1 or icao_base + icao_count > 0x1000000:
            raise ValueError(f"ICAO range 0x{icao_base:X} + {icao_count} is outside 24 bits")
        if not 1 <= len(callsign_prefix) <= 4:
            raise ValueError(f"callsign_prefix must be 1-4 characters, got {callsign_prefix!r}")
        self._base = icao_base
        self._count = icao_count
        self._prefix = callsign_prefix
        self._ids: dict[tuple[str, int], TargetId] = {}

    def get(self, array_id: str, track_id: int) -> TargetId:
        """The identity of a track (assigned on first call)."""
        key = (array_id, int(track_id))
        tid = self._ids.get(key)
        if tid is None:
            n = len(self._ids)
            tid = TargetId(number=n, icao=self._base + n % self._count,
                           callsign=f"{self._prefix}{(n + 1) % 10000:04d}")
            self._ids[key] = tid
        return tid

    def find(self, icao: int | None = None, callsign: str | None = None
             ) -> tuple[str, int] | None:
        """The (array_id, track_id) that holds this address or callsign, None if no track
        has it. An address reused round-robin names its newest track."""
        hits = [k for k, t in self._ids.items()
                if (icao is not None and t.icao == icao)
                or (callsign is not None and t.callsign == callsign)]
        return max(hits, key=lambda k: self._ids[k].number) if hits else None
