"""`cuas record --config site.toml --out DIR [--duration S]`: zenoh audio -> sessions.

Subscribes to every configured array (or those named with `--array`) and
writes one session directory per array stream under DIR (see
gcs_plugin.recorder). Stops on SIGINT/SIGTERM or after `--duration`, then
prints one JSON line: the sessions written and the source counters.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from tqdm import tqdm

from adapters.types import ArrayGeometry
from adapters.zenoh_config import ZenohSettings, open_session
from adapters.zenoh_source import Delivery, SourceArray, ZenohSource
from gcs_plugin.config import SiteConfig, load_config
from gcs_plugin.logs import log_event
from gcs_plugin.recorder import SessionRecorder

_log = logging.getLogger("cuas.record")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, help="site.toml")
    parser.add_argument("--out", type=Path, required=True, help="directory for the sessions")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    parser.add_argument("--array", action="append", default=None,
                        help="record only this array (repeatable; default: all configured)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="listen on ENDPOINT instead of [zenoh].listen (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="connect to ENDPOINT instead of [zenoh].connect (repeatable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def record(cfg: SiteConfig, out: Path, stop: threading.Event, duration_s: float | None = None,
           zenoh: ZenohSettings | None = None, arrays: list[str] | None = None,
           progress: bool = False, ready: threading.Event | None = None) -> dict[str, Any]:
    """Record until `stop` or `duration_s`; returns {"sessions": [...], "counters": {...}}."""
    chosen = [cfg.array(a) for a in arrays] if arrays else list(cfg.arrays)
    recorders = {a.array_id: SessionRecorder(out, a.array_id, a.site, a.full_scale_pa,
                                             a.sample_format) for a in chosen}
    bar = tqdm(unit="s", file=sys.stderr, disable=not progress, desc="recorded audio",
               bar_format="{desc}: {n:.1f} {unit} [{elapsed}]")
    bar_lock = threading.Lock()

    def handler(geometry: ArrayGeometry, d: Delivery) -> None:
        recorders[geometry.array_id].on_delivery(geometry, d)
        with bar_lock:
            bar.update(d.chunk.n_frames / geometry.fs / len(recorders))

    session = open_session(zenoh or cfg.zenoh)
    t0 = time.monotonic()
    try:
        source = ZenohSource(session, cfg.site.name,
                             [SourceArray(a.array_id, a.geometry) for a in chosen], handler)
        source.start()
        log_event(_log, "ready", site=cfg.site.name, arrays=",".join(recorders),
                  out=str(out))
        if ready is not None:
            ready.set()
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
            stop.wait(0.1)
        source.close()
        counters = source.counters()
    finally:
        bar.close()
        sessions = [s for r in recorders.values() for s in r.close()]
        session.close()
    return {"event": "stopped", "duration_s": round(time.monotonic() - t0, 3),
            "sessions": sessions, "counters": counters}


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration {args.duration}: expected a positive number of seconds")
    zs = cfg.zenoh.with_overrides(listen=args.listen, connect=args.connect)
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    result = record(cfg, args.out, stop, args.duration, zs, args.array,
                    progress=not args.no_progress)
    print(json.dumps(result), flush=True)
    return 0
