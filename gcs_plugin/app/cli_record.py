"""`cuas record --config site.toml --out DIR [--duration S]`: zenoh audio -> sessions.

Subscribes to every configured array (or those named with `--array`) and
writes one session directory per segment of an array's stream under DIR (see
gcs_plugin.app.recorder: a new one after the owner's restart or a jump of more
than `--max-gap` s, at most `--max-segments` per array). DIR must be new or
empty, or hold an earlier `cuas record`'s output and `--force` be given
(adapters.output_dir); it is never a session directory. Stops on
SIGINT/SIGTERM or after `--duration`, then prints one JSON line: the sessions
written, the source counters and the recorder counters.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from adapters.logs import log_event
from adapters.output_dir import prepare_output_dir
from adapters.types import ArrayGeometry
from adapters.zenoh_config import ZenohSettings, open_session
from adapters.zenoh_source import Delivery, SourceArray, ZenohSource
from gcs_plugin.app.config import SiteConfig, load_config
from gcs_plugin.app.recorder import (
    DEFAULT_MAX_GAP_S,
    DEFAULT_MAX_SEGMENTS,
    DEFAULT_REFRESH_S,
    SessionRecorder,
)
from gcs_plugin.app.signals import stop_on_signals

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
    parser.add_argument("--force", action="store_true",
                        help="write into a non-empty --out (an earlier recording's directory: "
                             "new sessions are added beside its sessions, never into them)")
    parser.add_argument("--max-gap", type=float, default=DEFAULT_MAX_GAP_S, metavar="S",
                        help="zero-fill gaps up to S seconds; a longer jump starts a new "
                             "session directory (default %(default)s)")
    parser.add_argument("--max-segments", type=int, default=DEFAULT_MAX_SEGMENTS, metavar="N",
                        help="at most N session directories per array (default %(default)s); "
                             "past that chunks are dropped and counted")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def record(cfg: SiteConfig, out: Path, stop: threading.Event, duration_s: float | None = None,
           zenoh: ZenohSettings | None = None, arrays: list[str] | None = None,
           progress: bool = False, ready: threading.Event | None = None, *,
           force: bool = False, max_gap_s: float = DEFAULT_MAX_GAP_S,
           max_segments: int = DEFAULT_MAX_SEGMENTS,
           refresh_s: float = DEFAULT_REFRESH_S) -> dict[str, Any]:
    """Record until `stop` or `duration_s`.

    Returns:
        {"sessions": [...], "counters": {array: source counters},
         "recorder": {array: RecorderCounters}}.

    Raises:
        OutputDirError: `out` may not be written (see adapters.output_dir).
    """
    chosen = [cfg.array(a) for a in arrays] if arrays else list(cfg.arrays)
    recorders = {a.array_id: SessionRecorder(out, a.array_id, a.site, a.full_scale_pa,
                                             a.sample_format, max_gap_s=max_gap_s,
                                             max_segments=max_segments, refresh_s=refresh_s)
                 for a in chosen}
    prepare_output_dir(out, "record", force)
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
                             [SourceArray(a.array_id, a.geometry) for a in chosen], handler,
                             **cfg.source_kwargs())
        source.start()
        log_event(_log, "ready", site=cfg.site.name, arrays=",".join(recorders),
                  out=str(out))
        if ready is not None:
            ready.set()
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
            stop.wait(0.1)
            for r in recorders.values():
                r.refresh()
        source.close()
        counters = source.counters()
    finally:
        bar.close()
        sessions = [s for r in recorders.values() for s in r.close()]
        session.close()
    return {"event": "stopped", "duration_s": round(time.monotonic() - t0, 3),
            "sessions": sessions, "counters": counters,
            "recorder": {aid: r.counters_dict() for aid, r in recorders.items()}}


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration {args.duration}: expected a positive number of seconds")
    if not 0.0 <= args.max_gap <= 3600.0:
        raise ValueError(f"--max-gap {args.max_gap}: expected 0..3600 seconds")
    if not 1 <= args.max_segments <= 100_000:
        raise ValueError(f"--max-segments {args.max_segments}: expected 1..100000")
    zs = cfg.zenoh.with_overrides(listen=args.listen, connect=args.connect)
    prepare_output_dir(args.out, "record", args.force)  # before any zenoh session or signal
    stop = stop_on_signals()
    result = record(cfg, args.out, stop, args.duration, zs, args.array,
                    progress=not args.no_progress, force=args.force, max_gap_s=args.max_gap,
                    max_segments=args.max_segments)
    print(json.dumps(result), flush=True)
    return 0
