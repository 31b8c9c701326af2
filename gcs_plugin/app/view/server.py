"""`cuas view`: the operator's web page of a site, served by aiohttp, live over Server-Sent
Events.

What the page gets (`GET /events`, one JSON object per SSE `data:` line; `GET /state`: the
same as one JSON list, the snapshot a newly opened page starts from):

    {"kind": "site", "site", "mode": "live"|"replay", "arrays": [{"id", "origin": [e,n,u],
        "yaw_deg"}]}                                         the plan view's fixed part
    {"kind": "track", "key", "array", "track_id", "status", "pos": [e,n,u] | null,
        "cov_en": [[ee, en], [en, nn]] | null, "vel": [ve,vn,vu] | null, "speed", "utc_ns",
        "wall_ns", "icao", "W", "alpha", "Q", "D", "C_clo", "xi_bar"}
    {"kind": "bearing", "array", "origin": [e,n,u], "u": [e,n,u], "range_m" | null, "utc_ns"}
    {"kind": "status", ...}                                  gcs_plugin.app.status's message
    {"kind": "truth", "pos": [e,n,u], "utc_ns"}              replays of simulated sessions
    {"kind": "replay", "t_s", "duration_s", "done"}          replay progress

Everything is in the site frame (ENU m from the [site] origin): a per-array track's state
and covariance and a bearing from its raw estimate are turned from the array's frame with
its placement. A confirmed track gets an ICAO address from gcs_plugin.cues.target_ids in the
order the view first sees it confirmed, from [mavlink]'s range (the runner's sink hands them
out in its own order: on one runner they agree, the view does not ask it).

`ViewHub` is the fan-out, fed from any thread (`post`); `LiveFeed` feeds it from zenoh
(tracks, measurements, status of the site); a replay feeds it from a session
(sim_harness.eval.view_replay). The listen address follows zenoh's rule: off loopback only
with `allow_remote` (the page has no authentication).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import threading
from collections.abc import Callable
from importlib import resources
from typing import Any

import numpy as np
import zenoh
from aiohttp import web

from adapters.logs import log_event
from adapters.placement import ArrayPlacement
from adapters.zenoh_config import ZenohSettings, is_loopback_host, open_session
from adapters.zenoh_keys import measurements_key, status_key, tracks_key
from gcs_plugin.app.config import SiteConfig
from gcs_plugin.cues.target_ids import TargetIdentities
from gcs_plugin.loop.measurement_wire import ReportError, decode_report

_log = logging.getLogger("cuas.view")

CLIENT_QUEUE = 512
"""Events buffered per page; past it the oldest are dropped (a slow page loses history,
never blocks the feed)."""


def parse_listen(listen: str, allow_remote: bool) -> tuple[str, int]:
    """ "host:port" -> (host, port); a host off loopback is refused without allow_remote.

    Raises:
        ValueError: not host:port, or a remote host without allow_remote (named).
    """
    host, _, port = listen.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--listen {listen!r}: expected host:port like 127.0.0.1:8080")
    if not is_loopback_host(host) and not allow_remote:
        raise ValueError(f"--listen {listen!r}: {host} is not a loopback address and the page "
                         "has no authentication; pass --allow-remote (or [view] allow_remote "
                         "= true) to serve it there")
    return host, int(port)


def _fin(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


class SiteFrame:
    """Array frame -> site frame for the arrays of a site (identity for an unknown array).

    Args:
        placements: array id -> ArrayPlacement.
    """

    def __init__(self, placements: dict[str, ArrayPlacement]) -> None:
        self.placements = dict(placements)

    def point(self, array_id: str, p: np.ndarray) -> np.ndarray:
        pl = self.placements.get(array_id)
        return p if pl is None else pl.to_site(p)

    def rotation(self, array_id: str) -> np.ndarray:
        pl = self.placements.get(array_id)
        return np.eye(3) if pl is None else pl.rotation

    def origin(self, array_id: str) -> np.ndarray:
        pl = self.placements.get(array_id)
        return np.zeros(3) if pl is None else pl.origin


def site_event(site: str, mode: str, placements: dict[str, ArrayPlacement]) -> dict[str, Any]:
    """The `site` event: the arrays as placed."""
    return {"kind": "site", "site": site, "mode": mode,
            "arrays": [{"id": aid, "origin": [float(v) for v in p.origin],
                        "yaw_deg": float(p.yaw_deg)} for aid, p in placements.items()]}


class TrackEvents:
    """Track messages (gcs_plugin.cues.track_publisher, fused ones too) -> `track` and
    `bearing` events in the site frame, with an ICAO address once confirmed.

    Args:
        frame: the arrays' placements. identities: the ICAO allocation.
        fused_array_id: the array id of fused tracks (already in the site frame).
    """

    def __init__(self, frame: SiteFrame, identities: TargetIdentities,
                 fused_array_id: str = "fused") -> None:
        self.frame = frame
        self.identities = identities
        self.fused = fused_array_id
        self._icao: dict[tuple[str, int], str] = {}

    def events(self, msg: dict[str, Any]) -> list[dict[str, Any]]:
        aid, tid = str(msg.get("array")), int(msg.get("track_id", 0))
        site_frame = aid == self.fused
        out: list[dict[str, Any]] = []
        est = msg.get("estimate")
        if est is not None and not site_frame:
            p = self.frame.point(aid, np.asarray(est, float))
            o = self.frame.origin(aid)
            d = p - o
            r = float(np.linalg.norm(d))
            if r > 0:
                out.append({"kind": "bearing", "array": aid, "origin": o.tolist(),
                            "u": (d / r).tolist(), "range_m": r,
                            "utc_ns": msg.get("utc_k_ns")})
        x, P = msg.get("x"), msg.get("P")
        pos = vel = cov = None
        if x is not None:
            xa = np.asarray(x, float)
            R = np.eye(3) if site_frame else self.frame.rotation(aid)
            pos = (xa[:3] if site_frame else self.frame.point(aid, xa[:3])).tolist()
            vel = (R @ xa[3:6]).tolist()
            if P is not None:
                Pp = R @ np.asarray(P, float)[:3, :3] @ R.T
                cov = Pp[:2, :2].tolist()
        status = str(msg.get("status", "none"))
        if tid == 0 or status == "none":
            return out
        icao = self._icao.get((aid, tid))
        if icao is None and status == "confirmed":
            icao = self._icao[(aid, tid)] = self.identities.get(aid, tid).icao_hex
        out.append({"kind": "track", "key": f"{aid}-{tid}", "array": aid, "track_id": tid,
                    "status": status, "pos": pos, "cov_en": cov, "vel": vel,
                    "speed": None if vel is None else float(np.linalg.norm(vel)),
                    "utc_ns": msg.get("utc_ns"), "wall_ns": msg.get("wall_time_ns"),
                    "icao": icao, **{k: _fin(msg.get(k)) for k in (
                        "W", "alpha", "Q", "D", "C_clo", "xi_bar")}})
        return out


class ViewHub:
    """Fans events out to every open page; keeps the newest of each thing for a new page.

    `post` may be called from any thread once `attach` has given it the server's loop.
    """

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self._clients: set[asyncio.Queue[str]] = set()
        self._latest: dict[str, str] = {}
        self.posted = 0

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    @staticmethod
    def _slot(ev: dict[str, Any]) -> str | None:
        kind = ev.get("kind")
        if kind == "track":
            return f"track/{ev['key']}"
        if kind in ("status", "bearing"):
            return f"{kind}/{ev['array']}"
        if kind in ("site", "truth", "replay"):
            return str(kind)
        return None

    def post(self, ev: dict[str, Any]) -> None:
        """Send one event to every page (thread-safe)."""
        text = json.dumps(ev, allow_nan=False, separators=(",", ":"))
        slot = self._slot(ev)
        with self._lock:
            if slot is not None:
                if ev.get("kind") == "track" and ev.get("status") == "deleted":
                    self._latest.pop(slot, None)
                else:
                    self._latest[slot] = text
            self.posted += 1
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._fan, text)

    def _fan(self, text: str) -> None:
        for q in self._clients:
            if q.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    q.get_nowait()
            q.put_nowait(text)

    def snapshot(self) -> list[str]:
        """The newest event of each thing (the site first)."""
        with self._lock:
            items = sorted(self._latest.items(), key=lambda kv: kv[0] != "site")
            return [t for _, t in items]

    async def stream(self, request: web.Request) -> web.StreamResponse:
        """`GET /events`: the snapshot, then every event, as Server-Sent Events."""
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream",
                                           "Cache-Control": "no-cache"})
        await resp.prepare(request)
        q: asyncio.Queue[str] = asyncio.Queue(CLIENT_QUEUE)
        for t in self.snapshot():
            q.put_nowait(t) if not q.full() else None
        self._clients.add(q)
        try:
            while True:
                try:
                    text = await asyncio.wait_for(q.get(), 15.0)
                    await resp.write(f"data: {text}\n\n".encode())
                except TimeoutError:
                    await resp.write(b": keep-alive\n\n")
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self._clients.discard(q)
        return resp


class LiveFeed:
    """Subscribes on zenoh to a site's tracks, measurements and status; posts to a hub.

    Args:
        session: open zenoh session (caller owns it). cfg: the site. hub: where events go.
    """

    def __init__(self, session: zenoh.Session, cfg: SiteConfig, hub: ViewHub) -> None:
        self.hub = hub
        frame = SiteFrame(cfg.placements)
        mav = cfg.mavlink
        ids = TargetIdentities(mav.icao_base, mav.icao_count, mav.callsign_prefix) \
            if mav is not None else TargetIdentities()
        self.tracks = TrackEvents(frame, ids)
        site = cfg.site.name
        self.received = {"tracks": 0, "measurements": 0, "status": 0, "bad": 0}
        self._subs = [session.declare_subscriber(tracks_key(site, "**"), self._on_track),
                      session.declare_subscriber(measurements_key(site, "*"), self._on_meas),
                      session.declare_subscriber(status_key(site, "*"), self._on_status)]

    def _json(self, sample: zenoh.Sample) -> dict[str, Any] | None:
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            self.received["bad"] += 1
            return None
        if not isinstance(d, dict):
            self.received["bad"] += 1
            return None
        return d

    def _on_track(self, sample: zenoh.Sample) -> None:
        msg = self._json(sample)
        if msg is None:
            return
        self.received["tracks"] += 1
        try:
            evs = self.tracks.events(msg)
        except (KeyError, TypeError, ValueError):
            self.received["bad"] += 1
            return
        for ev in evs:
            self.hub.post(ev)

    def _on_meas(self, sample: zenoh.Sample) -> None:
        try:
            rep = decode_report(sample.payload.to_bytes())
        except ReportError:
            self.received["bad"] += 1
            return
        self.received["measurements"] += 1
        m = rep.measurement
        if m is None:
            return
        rng = m.range_m if m.range_m is not None and math.isfinite(m.range_m) else None
        self.hub.post({"kind": "bearing", "array": rep.array_id,
                       "origin": [float(v) for v in m.origin], "u": [float(v) for v in m.u],
                       "range_m": rng, "utc_ns": rep.utc.ns})

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = self._json(sample)
        if msg is None or "array" not in msg:
            return
        self.received["status"] += 1
        self.hub.post({"kind": "status"} | msg)

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(zenoh.ZError):
                s.undeclare()


def view_zenoh_settings(cfg: SiteConfig, connect: list[str] | None = None) -> ZenohSettings:
    """The view's zenoh session: a peer that listens nowhere and connects to what the runner
    listens on (and connects to), or to `connect`."""
    zs = cfg.zenoh.as_node()
    return zs if connect is None else zs.with_overrides(connect=connect)


def _static(name: str) -> bytes:
    return resources.files("gcs_plugin.app.view").joinpath("static", name).read_bytes()


def make_app(hub: ViewHub) -> web.Application:
    """The page (`/`, `/view.js`), the events (`/events`) and the snapshot (`/state`)."""
    page, script = _static("index.html"), _static("view.js")

    async def index(_: web.Request) -> web.Response:
        return web.Response(body=page, content_type="text/html", charset="utf-8")

    async def js(_: web.Request) -> web.Response:
        return web.Response(body=script, content_type="application/javascript",
                            charset="utf-8")

    async def state(_: web.Request) -> web.Response:
        return web.Response(text="[" + ",".join(hub.snapshot()) + "]",
                            content_type="application/json")

    app = web.Application()
    app.add_routes([web.get("/", index), web.get("/view.js", js), web.get("/state", state),
                    web.get("/events", hub.stream)])
    return app


def serve(hub: ViewHub, host: str, port: int, stop: threading.Event,
          on_ready: Callable[[int], None] | None = None) -> None:
    """Serve the page on host:port until `stop` is set (blocks; runs its own event loop).
    `on_ready(port)` is called once it listens (the bound port: `port` 0 picks one)."""

    async def main() -> None:
        hub.attach(asyncio.get_running_loop())
        runner = web.AppRunner(make_app(hub), handle_signals=False, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, host, port)
        await site.start()
        bound = port
        server = site._server  # the asyncio server: its socket's port when port was 0
        if server is not None and getattr(server, "sockets", None):
            bound = int(server.sockets[0].getsockname()[1])
        log_event(_log, "view_listen", host=host, port=bound, url=f"http://{host}:{bound}/")
        if on_ready is not None:
            on_ready(bound)
        try:
            while not stop.is_set():
                await asyncio.sleep(0.1)
        finally:
            await runner.cleanup()

    asyncio.run(main())


def run_live_view(cfg: SiteConfig, host: str, port: int, stop: threading.Event,
                  connect: list[str] | None = None,
                  on_ready: Callable[[int], None] | None = None) -> dict[str, Any]:
    """`cuas view --config`: subscribe to the site on zenoh and serve the page until `stop`;
    returns the counts of what was received."""
    hub = ViewHub()
    hub.post(site_event(cfg.site.name, "live", cfg.placements))
    session = open_session(view_zenoh_settings(cfg, connect))
    feed = LiveFeed(session, cfg, hub)
    try:
        serve(hub, host, port, stop, on_ready)
    finally:
        feed.close()
        session.close()
    return {"event": "stopped", "received": feed.received, "posted": hub.posted}
