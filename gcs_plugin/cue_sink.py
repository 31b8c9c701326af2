"""Where tracks go: the `CueSink` interface.

The live runner and `cuas replay` hand every step's track to one or more
sinks (MAVLink out, SBS-1 feed, zenoh track publisher, a logging sink).
Sinks never block: they queue or drop and count. Time is injected: `now_s`
is the caller's clock (wall clock live, output time t_out in a replay), so a
replay drives rate limits and heartbeats deterministically.
"""

from __future__ import annotations

import abc
import logging

from gcs_plugin.types import Track, TrackStatus


class CueSink(abc.ABC):
    """Receives tracks; implementations decide what to emit for which status."""

    @abc.abstractmethod
    def on_track(self, array_id: str, track: Track, now_s: float) -> None:
        """A track was updated (any status, DELETED included) at caller time `now_s` (s)."""

    def tick(self, now_s: float) -> None:  # noqa: B027 - optional hook
        """Periodic housekeeping (heartbeats, timeouts) at caller time `now_s` (s)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release sockets and files. Idempotent."""


class LoggingCueSink(CueSink):
    """Logs confirmed tracks and status changes; the default sink before MAVLink is configured."""

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self._log = logger or logging.getLogger("cuas.cues")
        self._last_status: dict[tuple[str, int], TrackStatus] = {}

    def on_track(self, array_id: str, track: Track, now_s: float) -> None:
        key = (array_id, track.track_id)
        if self._last_status.get(key) != track.status:
            self._log.info("array=%s track=%d status=%s t=%.2f", array_id, track.track_id,
                           track.status.value, track.t)
            self._last_status[key] = track.status
        if track.status == TrackStatus.CONFIRMED:
            self._log.debug("array=%s track=%d x=%s", array_id, track.track_id,
                            track.x[:3].round(2).tolist())


class MultiCueSink(CueSink):
    """Fans one stream of tracks out to several sinks."""

    def __init__(self, sinks: list[CueSink]) -> None:
        self._sinks = list(sinks)

    def on_track(self, array_id: str, track: Track, now_s: float) -> None:
        for s in self._sinks:
            s.on_track(array_id, track, now_s)

    def tick(self, now_s: float) -> None:
        for s in self._sinks:
            s.tick(now_s)

    def close(self) -> None:
        for s in self._sinks:
            s.close()
