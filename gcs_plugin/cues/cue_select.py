"""The operator's choice of the track the cameras follow, over zenoh.

Key: `cuas/<site>/cue/select` (adapters.zenoh_keys.cue_select_key). Payload: one JSON
object naming a track in one of three ways, or clearing the choice:

    {"track": "fused-3"}        the `<track>` of its zenoh key cuas/<site>/tracks/<track>
                                (`<array>-<track_id>`; fused tracks are `fused-<id>`)
    {"icao": "F0C002"}          its ADSB_VEHICLE / SBS-1 address, 6 hex digits (or an int)
    {"callsign": "CUAS0002"}    its callsign
    {} or {"clear": true}       no choice: the nearest track again

The gimbal cue (gcs_plugin.cues.mavlink.gimbal) then points every camera at that track while
it is confirmed; when it is not (never seen, coasting, deleted, or an address no track has)
the cameras fall back to the nearest confirmed track, and take the chosen one again if it
comes back confirmed under the same identity (a choice stays until replaced or cleared).
A payload that does not parse is refused and counted, the choice unchanged.

`CueSelectSubscriber` declares the subscriber and hands each parsed choice to a callback
(`CueSink.select` of the runner's sinks).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from adapters.logs import log_event
from adapters.zenoh_keys import cue_select_key

__all__ = ["CueSelectSubscriber", "CueSelection", "SelectionError", "parse_selection",
           "track_key_of"]

_log = logging.getLogger(__name__)
MAX_PAYLOAD = 1024
"""A choice is a few dozen bytes; longer payloads are refused unread."""


class SelectionError(ValueError):
    """A cue/select payload that does not name a track."""


@dataclass(frozen=True)
class CueSelection:
    """One way of naming a track (exactly one attribute set).

    Attributes:
        track: (array_id, track_id) from a track key name `<array>-<track_id>`.
        icao: 24-bit ICAO address. callsign: callsign (<= 8 characters).
    """

    track: tuple[str, int] | None = None
    icao: int | None = None
    callsign: str | None = None

    def __post_init__(self) -> None:
        if sum(v is not None for v in (self.track, self.icao, self.callsign)) != 1:
            raise SelectionError(f"a selection names a track one way, got {self}")

    def describe(self) -> str:
        """The choice as the operator wrote it (counters, logs)."""
        if self.track is not None:
            return f"track {self.track[0]}-{self.track[1]}"
        if self.icao is not None:
            return f"icao {self.icao:06X}"
        return f"callsign {self.callsign}"


def track_key_of(name: str) -> tuple[str, int]:
    """(array_id, track_id) of a track key name `<array>-<track_id>` (the array id may hold
    '-': the last one splits)."""
    aid, sep, num = name.rpartition("-")
    if not sep or not aid or not num.isdigit():
        raise SelectionError(f"track {name!r}: expected <array>-<track_id>, e.g. 'fused-3'")
    return aid, int(num)


def parse_selection(payload: bytes) -> CueSelection | None:
    """The choice of one payload (module docstring); None clears it.

    Raises:
        SelectionError: not JSON, not an object, an unknown key, or a bad value.
    """
    if len(payload) > MAX_PAYLOAD:
        raise SelectionError(f"payload of {len(payload)} bytes (at most {MAX_PAYLOAD})")
    try:
        doc: Any = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SelectionError(f"not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise SelectionError(f"expected a JSON object, got {type(doc).__name__}")
    unknown = sorted(set(doc) - {"track", "icao", "callsign", "clear"})
    if unknown:
        raise SelectionError(f"unknown key(s) {unknown}: expected one of track, icao, "
                             "callsign, clear")
    named = [k for k in ("track", "icao", "callsign") if k in doc]
    if doc.get("clear") is True or not named:
        if named:
            raise SelectionError("clear together with a track")
        if "clear" in doc and doc["clear"] is not True:
            raise SelectionError(f"clear = {doc['clear']!r}: expected true")
        return None
    if len(named) > 1:
        raise SelectionError(f"name the track one way, got {named}")
    key, v = named[0], doc[named[0]]
    if key == "track":
        if not isinstance(v, str):
            raise SelectionError(f"track = {v!r}: expected a string like 'fused-3'")
        return CueSelection(track=track_key_of(v))
    if key == "icao":
        if isinstance(v, bool) or not isinstance(v, int | str):
            raise SelectionError(f"icao = {v!r}: expected 6 hex digits or an integer")
        try:
            icao = int(v, 16) if isinstance(v, str) else int(v)
        except ValueError:
            raise SelectionError(f"icao = {v!r}: expected 6 hex digits") from None
        if not 0 <= icao < 0x1000000:
            raise SelectionError(f"icao = {v!r}: outside 24 bits")
        return CueSelection(icao=icao)
    if not isinstance(v, str) or not 1 <= len(v.strip()) <= 8:
        raise SelectionError(f"callsign = {v!r}: expected 1-8 characters")
    return CueSelection(callsign=v.strip())


class CueSelectSubscriber:
    """Subscribes to `cuas/<site>/cue/select` and hands every parsed choice to `on_select`.

    Args:
        session: the runner's zenoh session (the caller owns it).
        site: the site name.
        on_select: called with the choice (None: cleared), on zenoh's callback thread.

    Counters: received, rejected (payloads that did not parse), last (the choice in force,
    as `CueSelection.describe` writes it, or None).
    """

    def __init__(self, session: zenoh.Session, site: str,
                 on_select: Callable[[CueSelection | None], None]) -> None:
        self._on_select = on_select
        self._lock = threading.Lock()
        self.received = 0
        self.rejected = 0
        self.last: str | None = None
        self._sub = session.declare_subscriber(cue_select_key(site), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.received += 1
        try:
            choice = parse_selection(sample.payload.to_bytes())
        except SelectionError as exc:
            with self._lock:
                self.rejected += 1
            log_event(_log, "cue_select_rejected", logging.WARNING, error=str(exc))
            return
        with self._lock:
            self.last = None if choice is None else choice.describe()
        log_event(_log, "cue_select", choice=self.last or "nearest")
        self._on_select(choice)

    def counters(self) -> dict[str, Any]:
        with self._lock:
            return {"received": self.received, "rejected": self.rejected, "last": self.last}

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()
