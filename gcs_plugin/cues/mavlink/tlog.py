"""Telemetry logs (.tlog): every MAVLink packet we send, with its time.

Format (what MAVProxy, QGroundControl and Mission Planner write): a sequence
of records, each an 8-byte big-endian unsigned timestamp in microseconds since
the Unix epoch, followed by one raw MAVLink packet. `pymavlink.mavutil.
mavlink_connection(path)` and `mavlogdump.py` read it back.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

from adapters.clock import Utc

__all__ = ["TlogWriter", "read_tlog"]

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends (timestamp, packet) records to a .tlog file.

    Args:
        path: file to create (truncated if it exists); parent directories are created.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: Any = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self.records = 0

    def write(self, packet: bytes, stamp: Utc) -> None:
        """Write one packet stamped with the UTC instant `stamp` (at or after the epoch)."""
        if self._fh is None:
            raise ValueError(f"{self.path}: tlog already closed")
        if not isinstance(stamp, Utc):
            raise TypeError(f"tlog stamp must be a Utc, got {stamp!r}")
        if stamp.ns < 0:
            raise ValueError(f"tlog stamp must be at or after 1970-01-01Z, got {stamp.ns} ns")
        self._fh.write(_STAMP.pack(stamp.ns // 1000) + bytes(packet))
        self.records += 1

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        """Flush and close. Idempotent."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_tlog(path: str | Path, types: list[str] | None = None) -> list[tuple[float, Any]]:
    """Read a .tlog with pymavlink: [(timestamp_s, message), ...] in file order.

    Args:
        path: the .tlog file.
        types: message type names to keep (e.g. ["ADSB_VEHICLE"]); None keeps all.
    Raises:
        FileNotFoundError: no such file.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such tlog")
    # function-local (start-up time): mavutil loads only when a tlog is read back
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(p), dialect="common")
    out: list[tuple[float, Any]] = []
    try:
        while True:
            msg = conn.recv_match(type=types, blocking=False)
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            out.append((float(getattr(msg, "_timestamp", 0.0)), msg))
    finally:
        conn.close()
    return out
