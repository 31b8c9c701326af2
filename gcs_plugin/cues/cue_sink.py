"""Where tracks go: the `CueSink` interface.

The live runner and `cuas replay` hand every step's track to one or more
sinks (MAVLink out, SBS-1 feed, zenoh track publisher, a logging sink).
Sinks never block: they queue or drop and count.

Time is injected, as one `Utc` (adapters.clock): `now` is the caller's UTC
instant: `Utc.now()` live, the session's UTC of the step's output time t_out
in a replay (gcs_plugin.loop.pipeline.StepResult.utc_out). Each track carries its
own `Track.utc`, so every time a sink derives (tslc = floor(now - track.utc),
the gimbal lead, SBS-1 date/time, FOLLOW_TARGET times, tlog stamps) comes from
that one clock, and a replay drives rate limits and heartbeats
deterministically. Passing stream seconds or Unix seconds as `now` is a
TypeError.

Streams: `on_stream(array_id, simulated)` tells the sinks whether an array's
input is simulated (the mic node's `info` reply, or the session's meta.toml);
sinks that mark simulated targets (ADSB_FLAGS_SIMULATED, the SBS-1 callsign)
use it. `counters()` returns what a sink sent, for the final JSON line of
`cuas run`. `select(choice)` is the operator's choice of the track the cameras follow
(gcs_plugin.cues.cue_select; None: the nearest); sinks that cue no camera ignore it.
"""

from __future__ import annotations

import abc
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from adapters.clock import Utc
from adapters.logs import log_event
from gcs_plugin.types import Track, TrackStatus

if TYPE_CHECKING:
    from gcs_plugin.cues.cue_select import CueSelection


class CueSink(abc.ABC):
    """Receives tracks; implementations decide what to emit for which status."""

    @abc.abstractmethod
    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
        """A track was updated (any status, DELETED included) at caller instant `now`."""

    def tick(self, now: Utc) -> None:  # noqa: B027 - optional hook
        """Periodic housekeeping (heartbeats, timeouts) at caller instant `now`."""

    def on_stream(self, array_id: str, simulated: bool) -> None:  # noqa: B027 - optional hook
        """An array's stream is (or is not) simulated input (before or between its tracks)."""

    def counters(self) -> dict[str, Any]:
        """What this sink sent so far, by name (empty for sinks that count nothing)."""
        return {}

    def select(self, choice: CueSelection | None) -> None:  # noqa: B027 - optional hook
        """The operator's choice of the track the cameras follow (None: the nearest)."""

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

    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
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

    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
        for s in self._sinks:
            s.on_track(array_id, track, now)

    def tick(self, now: Utc) -> None:
        for s in self._sinks:
            s.tick(now)

    def on_stream(self, array_id: str, simulated: bool) -> None:
        for s in self._sinks:
            s.on_stream(array_id, simulated)

    def select(self, choice: CueSelection | None) -> None:
        for s in self._sinks:
            s.select(choice)

    def counters(self) -> dict[str, Any]:
        """The counters of every sink that has some, merged (sinks name their own keys)."""
        out: dict[str, Any] = {}
        for s in self._sinks:
            out.update(s.counters())
        return out

    def close(self) -> None:
        for s in self._sinks:
            s.close()
