"""`wait_until`: poll a condition in a test that waits on threads, sockets or peers.

Imported by test modules as `from polling import wait_until` (pytest puts tests/ on sys.path
for its conftest.py)."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_until(pred: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Poll pred every 10 ms until it holds or `timeout` s pass; returns its last value."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.01)
    return pred()
