"""The one clock of the system: UTC instants as their own type, stream time as plain seconds.

Two clocks exist and must never be mixed:

- *stream time* ``t`` (float seconds): sample index / fs since an array's stream started.
  Steps (t_k), tracks (Track.t) and fixes (GeoFix.t_s) carry it; it is what the paper's
  metrics use.
- *UTC* (`Utc`): an absolute instant, integer nanoseconds since the Unix epoch. Every cue
  sink gets "now" as a `Utc`; tslc, the gimbal lead, SBS-1 timestamps, interceptor times
  and tlog stamps are derived from it and from the track's own `Utc`.

`Utc` is not a float, so ``utc - stream_seconds`` or ``stream_seconds < utc`` is a
TypeError (and a mypy error): a sink cannot silently compare Unix seconds with stream
seconds. ``Utc - Utc`` is a float of seconds, ``Utc + float`` a `Utc`.

`StreamClock` maps one stream's time to UTC: UTC at sample 0 (from a chunk's
``capture_time_ns`` minus its ``first_sample / fs``, or from a session's ``utc_start``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import UTC, datetime

__all__ = ["DEFAULT_SESSION_UTC_START", "StreamClock", "Utc"]


@dataclass(frozen=True, order=True)
class Utc:
    """An instant in UTC.

    Attributes:
        ns: nanoseconds since 1970-01-01T00:00:00Z (int).
    """

    ns: int

    def __post_init__(self) -> None:
        if isinstance(self.ns, bool) or not isinstance(self.ns, int):
            raise TypeError(f"Utc.ns must be an int of nanoseconds, got {self.ns!r}")

    @classmethod
    def now(cls) -> Utc:
        """The system clock's current UTC instant."""
        return cls(time.time_ns())

    @classmethod
    def from_s(cls, unix_s: float) -> Utc:
        """From float seconds since the Unix epoch."""
        return cls(int(round(float(unix_s) * 1e9)))

    @classmethod
    def parse(cls, text: str) -> Utc:
        """From an RFC 3339 / ISO 8601 string ("2026-12-17T11:26:07.026Z"); naive = UTC.

        Raises:
            ValueError: the text is not such a time (named).
        """
        try:
            dt = datetime.fromisoformat(str(text).strip().replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(f"{text!r}: not an RFC 3339 UTC time "
                             "(e.g. 2026-12-17T11:26:07Z)") from None
        if dt.tzinfo is None:
            dt = dt.replace(tzinfo=UTC)
        delta = dt - datetime(1970, 1, 1, tzinfo=UTC)
        return cls((delta.days * 86_400 + delta.seconds) * 1_000_000_000
                   + delta.microseconds * 1000)

    @property
    def unix_s(self) -> float:
        """Float seconds since the Unix epoch (for wire fields that want them)."""
        return self.ns / 1e9

    def isoformat(self, digits: int = 3) -> str:
        """RFC 3339 with `digits` fractional digits and a Z: "2026-12-17T11:26:07.026Z"."""
        sec, frac = divmod(self.ns, 1_000_000_000)
        base = datetime.fromtimestamp(sec, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S")
        if digits <= 0:
            return base + "Z"
        return f"{base}.{frac:09d}"[:len(base) + 1 + digits] + "Z"

    def __add__(self, seconds: float) -> Utc:
        if isinstance(seconds, Utc) or not isinstance(seconds, int | float):
            return NotImplemented
        return Utc(self.ns + int(round(float(seconds) * 1e9)))

    def __sub__(self, other: Utc | float) -> float | Utc:  # type: ignore[override]
        if isinstance(other, Utc):
            return (self.ns - other.ns) / 1e9
        if isinstance(other, int | float) and not isinstance(other, bool):
            return Utc(self.ns - int(round(float(other) * 1e9)))
        return NotImplemented

    def seconds_since(self, earlier: Utc) -> float:
        """self - earlier in seconds (typed: both must be `Utc`)."""
        if not isinstance(earlier, Utc):
            raise TypeError(f"seconds_since needs a Utc, got {earlier!r}")
        return (self.ns - earlier.ns) / 1e9

    def __str__(self) -> str:
        return self.isoformat()


DEFAULT_SESSION_UTC_START = Utc.parse("2025-01-01T00:00:00Z")
"""UTC of sample 0 for a session whose meta.toml records no `utc_start` (documented default)."""


@dataclass(frozen=True)
class StreamClock:
    """Maps one stream's time (s since sample 0) to UTC.

    Attributes:
        utc0: UTC of sample 0.
    """

    utc0: Utc

    @classmethod
    def from_chunk(cls, capture_time_ns: int, first_sample: int, fs: int) -> StreamClock:
        """From a chunk: its first frame's UTC capture time minus its sample offset."""
        if fs <= 0:
            raise ValueError(f"fs must be positive, got {fs}")
        return cls(Utc(int(capture_time_ns) - int(round(first_sample * 1e9 / fs))))

    def utc(self, t_s: float) -> Utc:
        """UTC of stream time `t_s` (s)."""
        return self.utc0 + float(t_s)

    def stream_time(self, utc: Utc) -> float:
        """Stream time (s) of a UTC instant."""
        return utc.seconds_since(self.utc0)
