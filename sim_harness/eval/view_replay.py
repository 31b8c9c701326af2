"""`cuas view`: the operator's page, live (`--config site.toml`) or over a recorded session
(`cuas view SESSION`).

Live: gcs_plugin.app.view.server subscribes to the site on zenoh and serves the page.

Replay: the session is replayed first (`replay_session`, the loop `cuas replay` runs, into a
temporary directory), then its steps are played onto the page at the session's own pace
times `--speed`: every step's track message (gcs_plugin.cues.track_publisher's format,
through the same conversion as live), every STATUS_PERIOD_S a status message made from the
session's audio and the steps so far (gcs_plugin.app.status.ArrayStatus, latency null: a
replay has none), and the truth at each step when the session has one. `--screenshot PATH`
saves the page (headless Chromium, gcs_plugin.app.view.browser) once the replay is done,
then exits.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from adapters.placement import ArrayPlacement
from adapters.session import read_session
from adapters.site_session import is_site_session
from adapters.types import AudioChunk
from gcs_plugin.app.config import ViewConfig, load_config
from gcs_plugin.app.signals import stop_on_signals
from gcs_plugin.app.status import ArrayStatus
from gcs_plugin.app.view.server import (
    SiteFrame,
    TrackEvents,
    ViewHub,
    parse_listen,
    run_live_view,
    serve,
    site_event,
)
from gcs_plugin.cues.target_ids import TargetIdentities
from gcs_plugin.cues.track_publisher import track_message

STATUS_PERIOD_S = 0.5
"""Stream time between two replayed status messages, s (one per SPEC_WINDOW_S of audio)."""
CHUNK_S = 0.1


def replay_timeline(session_dir: Path, policy: str, site: str = "replay"
                    ) -> tuple[list[tuple[float, dict[str, Any]]], dict[str, Any], float]:
    """Replay a single-array session; its page events in stream time.

    Returns:
        ([(t_s, event)] sorted by t_s, the site event, the session's duration in s).
    """
    from sim_harness.eval.replay import replay_session  # start-up: the live view needs none

    session = read_session(session_dir)
    g = session.geometry
    aid = g.array_id
    with tempfile.TemporaryDirectory(prefix="cuas-view-replay-") as tmp:
        result = replay_session(session_dir, policy_spec=policy, out_dir=Path(tmp))
    placements = {aid: ArrayPlacement(aid)}
    tracks = TrackEvents(SiteFrame(placements), TargetIdentities())
    out: list[tuple[float, dict[str, Any]]] = []
    truth = session.truth if session.truth is not None and session.truth.drone is None else None
    for s in result.steps:
        for ev in tracks.events(track_message(site, aid, s)):
            out.append((float(s.t_k), ev))
        if truth is not None and bool(truth.present_at(s.t_k)):
            out.append((float(s.t_k), {"kind": "truth",
                                       "pos": truth.position_at(s.t_k).tolist(),
                                       "utc_ns": s.utc_k.ns}))
    audio = session.audio
    n_total = audio.shape[1]
    duration = n_total / g.fs
    status = ArrayStatus(aid)
    step_i, chunk_n, seq_t = 0, int(CHUNK_S * g.fs), STATUS_PERIOD_S
    steps = result.steps
    for k, start in enumerate(range(0, n_total, chunk_n)):
        stop = min(start + chunk_n, n_total)
        status.on_chunk(AudioChunk(aid, k, start, 0, g.fs, audio[:, start:stop]))
        t = stop / g.fs
        while step_i < len(steps) and steps[step_i].t_k <= t:
            status.on_step(steps[step_i])
            step_i += 1
        if t + 1e-9 >= seq_t or stop == n_total:
            counters = {"delivered": k + 1, "received": k + 1, "steps": step_i,
                        "localized": sum(int(x.localized) for x in steps[:step_i]),
                        "confirmed_steps": sum(int(x.track.status.value == "confirmed")
                                               for x in steps[:step_i])}
            out.append((t, {"kind": "status"} | status.message(site, counters, None)))
            out.append((t, {"kind": "replay", "t_s": t, "duration_s": duration,
                            "done": False}))
            seq_t += STATUS_PERIOD_S
    out.sort(key=lambda te: te[0])
    return out, site_event(site, "replay", placements), duration


def play(hub: ViewHub, timeline: list[tuple[float, dict[str, Any]]], duration_s: float,
         speed: float, stop: threading.Event) -> None:
    """Post the timeline's events at stream time / speed from now; then the `done` event."""
    t0 = time.monotonic()
    for t, ev in timeline:
        wait = t0 + t / speed - time.monotonic()
        if wait > 0 and stop.wait(wait):
            return
        hub.post(ev)
    hub.post({"kind": "replay", "t_s": duration_s, "duration_s": duration_s, "done": True})


async def _screenshot(url: str, path: Path, timeout_s: float, start: threading.Thread
                      ) -> None:
    """Open the page, start the player once the page is connected, save the PNG once the
    replay is done."""
    from gcs_plugin.app.view.browser import HeadlessPage  # only with --screenshot

    async with HeadlessPage(url) as page:
        await page.wait_for("document.getElementById('conn').className === 'ok'", 30.0)
        start.start()
        await page.wait_for("document.body.dataset.replayDone === 'true'", timeout_s)
        await asyncio.sleep(0.6)  # the next redraw
        await page.screenshot(path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", nargs="?", type=Path, default=None,
                        help="replay this session onto the page (default: live, --config)")
    parser.add_argument("--config", type=Path, default=None,
                        help="site.toml: the site to show live (its zenoh, arrays, [view])")
    parser.add_argument("--listen", default=None, metavar="HOST:PORT",
                        help="serve the page here (default [view] listen, 127.0.0.1:8080)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a listen address off loopback (the page has no "
                             "authentication; or [view] allow_remote = true)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="live: connect zenoh here (default: what the site.toml's runner "
                             "listens on and connects to; repeatable)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="replay: play the session this many times faster (default 1)")
    parser.add_argument("--policy", default="fixed:0.5",
                        help="replay: the window policy (a `cuas replay --policy` spec)")
    parser.add_argument("--screenshot", type=Path, default=None, metavar="PATH",
                        help="replay: save the page as PNG at PATH when the replay ends "
                             "(headless Chromium), then exit")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: until SIGINT/SIGTERM)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config) if args.config is not None else None
    view = cfg.view if cfg is not None else ViewConfig()
    host, port = parse_listen(args.listen or view.listen, args.allow_remote or view.allow_remote)
    if not args.speed > 0:
        raise ValueError(f"--speed {args.speed}: expected a positive factor")
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration {args.duration}: expected a positive number of seconds")
    stop = stop_on_signals()
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    if args.session is None:
        if cfg is None:
            raise ValueError("expected a SESSION to replay or --config site.toml (live)")
        if args.screenshot is not None:
            raise ValueError("--screenshot: replays only (cuas view SESSION --screenshot PATH)")
        print(json.dumps(run_live_view(cfg, host, port, stop, connect=args.connect)),
              flush=True)
        return 0
    if is_site_session(args.session):
        raise ValueError(f"{args.session}: a site session; `cuas view` replays single-array "
                         "sessions only (one array of it: SITE/arrays/<id>)")
    timeline, site_ev, duration = replay_timeline(args.session, args.policy)
    hub = ViewHub()
    hub.post(site_ev)
    ready = threading.Event()
    bound: list[int] = []

    def on_ready(p: int) -> None:
        bound.append(p)
        ready.set()

    server = threading.Thread(target=serve, args=(hub, host, port, stop, on_ready),
                              daemon=True)
    server.start()
    if not ready.wait(30.0):
        stop.set()
        raise OSError(f"--listen {host}:{port}: the page server did not start")
    player = threading.Thread(target=play, args=(hub, timeline, duration, args.speed, stop),
                              daemon=True)
    shot: Exception | None = None
    if args.screenshot is not None:
        try:
            asyncio.run(_screenshot(f"http://127.0.0.1:{bound[0]}/", args.screenshot,
                                    duration / args.speed + 60.0, player))
        except Exception as exc:  # reported below, after the server stops
            shot = exc
        stop.set()
    else:
        player.start()
        stop.wait()
    if player.is_alive():
        player.join(5.0)
    server.join(10.0)
    if shot is not None:
        raise OSError(f"--screenshot {args.screenshot}: {shot}")
    print(json.dumps({"event": "stopped", "events": len(timeline), "duration_s": duration,
                      "screenshot": None if args.screenshot is None
                      else str(args.screenshot)}), flush=True)
    return 0
