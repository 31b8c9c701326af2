"""How the long-running commands stop: SIGINT/SIGTERM set one event they wait on."""

from __future__ import annotations

import signal
import threading
from types import FrameType


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (handlers installed now, on the main thread).

    `cuas run`, `publish`, `record` and `capture` wait on it, so either signal ends them
    cleanly (final counters printed, files closed).
    """
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    return stop
