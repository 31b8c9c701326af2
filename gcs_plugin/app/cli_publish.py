"""`cuas publish SESSION --config site.toml [--array ID] [--speed X] [--loop]`.

Plays a session directory onto zenoh as a mic node would: 20 ms chunks paced
in real time (times `--speed`), the liveliness token and the `info`
queryable. The zenoh session connects to what the site's plugin listens on
(and connects to), and listens nowhere, unless `--listen`/`--connect` say
otherwise. Ends with one JSON line of what was published.

Which configured array the session plays as (`choose_array`): `--array ID`; else the only
array of site.toml; else the one whose id is the session's array id; else one line naming
the configured ids and `--array ID`, exit 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from tqdm import tqdm

from adapters.logs import log_event
from adapters.session import SessionError, read_session
from adapters.types import ArrayGeometry
from adapters.zenoh_config import open_session
from adapters.zenoh_keys import audio_key
from adapters.zenoh_publisher import DEFAULT_CHUNK_FRAMES, MicNodePublisher
from gcs_plugin.app.config import ArrayConfig, SiteConfig, load_config
from gcs_plugin.app.signals import stop_on_signals

_log = logging.getLogger("cuas.publish")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", type=Path, help="session directory (meta.toml, audio.wav)")
    parser.add_argument("--config", type=Path, required=True, help="site.toml")
    parser.add_argument("--array", default=None, metavar="ID",
                        help="configured array id to publish as (default: the one array of "
                             "site.toml; with several, the one named like the session's array)")
    parser.add_argument("--speed", type=float, default=1.0, help="x real time (default 1)")
    parser.add_argument("--loop", action="store_true", help="repeat the session until stopped")
    parser.add_argument("--sample-format", choices=["int16", "float32", "int32"], default=None,
                        help="wire sample format (default: the array's configured one)")
    parser.add_argument("--chunk-frames", type=int, default=DEFAULT_CHUNK_FRAMES,
                        help="frames per chunk (default 960 = 20 ms at 48 kHz)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="listen on ENDPOINT instead (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="connect to ENDPOINT instead of the config's (repeatable)")
    parser.add_argument("--wait-peer", type=float, default=10.0,
                        help="wait up to this many seconds for a peer before playing "
                             "(default %(default)s: a `cuas run` started just before needs a "
                             "few seconds to listen)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def choose_array(cfg: SiteConfig, requested: str | None, session_array: str,
                 session_dir: Path) -> ArrayConfig:
    """The configured array a session is published as: `requested` (--array) if given;
    else the only configured array; else the one named like the session's array.

    Raises:
        ValueError: --array names no configured array, or several are configured and none is
            named like the session's (the message lists them and names --array).
    """
    ids = [a.array_id for a in cfg.arrays]
    if requested is not None:
        if requested not in ids:
            raise ValueError(f"{cfg.source}: --array {requested!r} is not configured "
                           f"(arrays: {', '.join(ids)})")
        return cfg.array(requested)
    if len(cfg.arrays) == 1:
        return cfg.arrays[0]
    if session_array in ids:
        return cfg.array(session_array)
    raise ValueError(f"{session_dir}: its array {session_array!r} is none of the arrays "
                   f"configured in {cfg.source} ({', '.join(ids)}): choose one with "
                   f"--array ID, e.g. --array {ids[0]}")


def wait_for_peer(session: object, timeout_s: float) -> bool:
    """Poll the zenoh session until it has a peer or router (True) or `timeout_s` passes."""
    t0 = time.monotonic()
    while True:
        info = session.info  # type: ignore[attr-defined]
        if list(info.peers_zid()) or list(info.routers_zid()):
            return True
        if time.monotonic() - t0 >= timeout_s:
            return False
        time.sleep(0.02)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    try:
        sess = read_session(args.session)
    except SessionError as exc:
        raise ValueError(str(exc)) from None
    acfg = choose_array(cfg, args.array, sess.geometry.array_id, args.session)
    array_id = acfg.array_id
    if array_id != sess.geometry.array_id:
        _log.info("session array %r published as %r", sess.geometry.array_id, array_id)
    if not args.speed > 0:
        raise ValueError(f"--speed {args.speed}: expected a positive factor")
    if acfg.fs is not None and acfg.fs != sess.fs:
        raise ValueError(f"session fs {sess.fs} Hz but [arrays] {array_id!r} expects {acfg.fs} Hz")
    geometry = ArrayGeometry(sess.geometry.mic_positions, sess.fs, array_id)
    zs = cfg.zenoh.as_node()
    if args.listen is not None or args.connect is not None:
        zs = cfg.zenoh.with_overrides(listen=args.listen or [], connect=args.connect or [])
    stop = stop_on_signals()
    n_chunks = -(-sess.audio.shape[1] // args.chunk_frames)
    session = open_session(zs)
    try:
        if not wait_for_peer(session, args.wait_peer):
            log_event(_log, "no_peer", logging.WARNING, waited_s=args.wait_peer,
                      connect=list(zs.connect), action="publishing anyway")
        pub = MicNodePublisher(session, cfg.site.name, geometry,
                               sample_format=args.sample_format or acfg.sample_format,
                               chunk_frames=args.chunk_frames,
                               extra_info={"site": cfg.site.name},
                               simulated=sess.simulated)
        time.sleep(0.2)  # let the subscribers' declarations reach us
        log_event(_log, "publishing", session=str(args.session),
                  key=audio_key(cfg.site.name, array_id), speed=args.speed,
                  chunks=n_chunks, loop=bool(args.loop))
        bar = tqdm(total=None if args.loop else n_chunks, unit="chunk", file=sys.stderr,
                   disable=args.no_progress, desc=f"publish {array_id}")
        try:
            stats = pub.play(sess.audio, speed=args.speed, loop=args.loop, stop=stop,
                             on_chunk=lambda _c: bar.update(1))
        finally:
            bar.close()
            pub.close()
            time.sleep(0.1)  # let the token's undeclaration leave
    finally:
        session.close()
    print(json.dumps({"array": array_id, "chunks": stats.chunks, "frames": stats.frames,
                      "max_late_s": round(stats.max_late_s, 6), "wall_s": round(stats.wall_s, 3),
                      "stopped": stop.is_set()}), flush=True)
    return 0
