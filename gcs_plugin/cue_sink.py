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
from dataclasses import dataclass

from gcs_plugin.logs import log_event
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


STATUS_HOLD_S = 1.0
"""How long (s of the track's own time) a new track status must hold before it is logged."""


@dataclass
class _StatusLog:
    """What LoggingCueSink knows of one track: the status last logged, the current one, when
    the current one began (track time t, s) and the status changes not logged since."""

    logged: TrackStatus
    current: TrackStatus
    since_t: float
    changes: int = 0


class LoggingCueSink(CueSink):
    """Logs track status changes, debounced, and (DEBUG) confirmed positions; the default sink
    before MAVLink is configured. The one place a status change is logged (logger cuas.cues).

    One line per status that holds: ``event=track array=A track_id=N status=S t=T flaps=F``.
    A track's first status and DELETED (its final status) are logged at once; any other new
    status only once it has held `hold_s` of the track's own time (Track.t), with the t at
    which it began. ``flaps`` counts the status changes since the previous line that were
    not logged (they did not hold). At close, a status not logged yet is logged. So a track
    that flips confirmed/coasting faster than `hold_s` writes no line per flip.

    Args:
        logger: where lines go (default the logger ``cuas.cues``).
        hold_s: how long a new status must hold before it is logged, s (>= 0; default
            STATUS_HOLD_S = 1 s).
    """

    def __init__(self, logger: logging.Logger | None = None,
                 hold_s: float = STATUS_HOLD_S) -> None:
        if not float(hold_s) >= 0.0:
            raise ValueError(f"hold_s must be >= 0 s, got {hold_s!r}")
        self._log = logger or logging.getLogger("cuas.cues")
        self._hold_s = float(hold_s)
        self._tracks: dict[tuple[str, int], _StatusLog] = {}

    def _emit(self, array_id: str, track_id: int, status: TrackStatus, t: float,
              flaps: int) -> None:
        log_event(self._log, "track", array=array_id, track_id=track_id, status=status.value,
                  t=round(float(t), 3), flaps=flaps)

    def on_track(self, array_id: str, track: Track, now_s: float) -> None:
        tid = int(track.track_id)
        key = (array_id, tid)
        st = self._tracks.get(key)
        if st is None:
            self._emit(array_id, tid, track.status, track.t, 0)
            if track.status != TrackStatus.DELETED:
                self._tracks[key] = _StatusLog(track.status, track.status, float(track.t))
        elif track.status == TrackStatus.DELETED:
            self._emit(array_id, tid, track.status, track.t, st.changes)
            del self._tracks[key]
        else:
            if track.status != st.current:
                st.current, st.since_t = track.status, float(track.t)
                st.changes += 1
            if st.current != st.logged and float(track.t) - st.since_t >= self._hold_s:
                self._emit(array_id, tid, st.current, st.since_t, st.changes - 1)
                st.logged, st.changes = st.current, 0
        if track.status == TrackStatus.CONFIRMED:
            log_event(self._log, "confirmed_position", logging.DEBUG, array=array_id,
                      track_id=tid, t=round(float(track.t), 3),
                      x=track.x[:3].round(2).tolist())

    def close(self) -> None:
        """Log each track's current status if it was not logged yet (the final status)."""
        for (array_id, tid), st in sorted(self._tracks.items()):
            if st.current != st.logged:
                self._emit(array_id, tid, st.current, st.since_t, st.changes - 1)
        self._tracks.clear()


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
