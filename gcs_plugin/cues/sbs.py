"""SBS-1 (BaseStation) feed: a TCP server writing one line per message per confirmed track.

QGroundControl (ADSB server setting, default host 127.0.0.1 port 30003) and
most ADS-B tools read this format. Each line has 22 comma-separated fields:

    MSG,<type>,1,1,<HexIdent>,1,<date gen>,<time gen>,<date log>,<time log>,
    <callsign>,<altitude ft>,<ground speed kt>,<track deg>,<lat>,<lon>,
    <vertical rate ft/min>,<squawk>,<alert>,<emergency>,<SPI>,<on ground>

- MSG,1 (identification: callsign) once when a track is first confirmed,
- MSG,3 (airborne position: altitude in feet AMSL, lat, lon in degrees),
- MSG,4 (airborne velocity: ground speed knots, track deg over ground,
  vertical rate ft/min positive up),

at `rate_hz` per confirmed track. Dates/times are UTC (`yyyy/mm/dd`,
`hh:mm:ss.sss`) of the sink's injected `now` (adapters.clock.Utc: the system
clock live, the session's UTC timeline in a replay). Lines end in CRLF.

Simulated input: SBS-1 has no flag for it, so a simulated stream's targets
carry the callsign `SIM` + their 4-digit track number (e.g. `SIM0001`, in the
MSG,1 callsign field) instead of the configured prefix; the ICAO address is
the same as in ADSB_VEHICLE (which says SIMULATED in its flags).

Never blocks: the listening socket and the clients are non-blocking; a
client that does not keep up (more than `max_backlog_bytes` queued) or
whose connection fails is dropped, others keep their feed. Clients may connect
at any time.

Connections: the socket listens with a backlog of `LISTEN_BACKLOG` (128) and
its own thread accepts until the queue is drained whenever it is readable (and
every `tick`/`on_track` drains it too), so a burst of connects is answered at
once, whatever the cue rate. At most `max_clients` (default 32, [sbs]
max_clients) are served; a connection beyond that is accepted and closed at
once (the client reads end of file) and counted in `clients_refused`. A client
that half-closes (shuts down its sending side; SBS-1 clients send nothing) keeps
its feed until a send to it fails, i.e. until it has really closed; it keeps
its place under the cap until then.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import math
import select
import socket
import threading
from collections.abc import Mapping
from dataclasses import replace

from adapters.clock import Utc
from adapters.session import Site
from gcs_plugin.cues.cue_sink import CueSink
from gcs_plugin.cues.geo import GeoFix, track_to_fix
from gcs_plugin.cues.mavlink.units import fpm_from_m_s, ft_from_m, ground_course_deg, knots_from_m_s
from gcs_plugin.cues.target_ids import TargetId, TargetIdentities
from gcs_plugin.types import Track, TrackStatus

__all__ = ["SIMULATED_CALLSIGN_PREFIX", "SbsCueSink", "sbs_lines", "parse_sbs_line"]

SIMULATED_CALLSIGN_PREFIX = "SIM"
LISTEN_BACKLOG = 128
DEFAULT_MAX_CLIENTS = 32
MAX_CLIENTS_LIMIT = 1024


def _stamp(now: Utc) -> tuple[str, str]:
    sec, ns = divmod(now.ns, 1_000_000_000)
    t = dt.datetime.fromtimestamp(sec, tz=dt.UTC)
    return t.strftime("%Y/%m/%d"), t.strftime("%H:%M:%S.") + f"{ns // 1_000_000:03d}"


def _line(kind: int, tid: TargetId, now: Utc, fields: dict[int, str]) -> str:
    d, t = _stamp(now)
    cols = ["MSG", str(kind), "1", "1", tid.icao_hex, "1", d, t, d, t] + [""] * 12
    for idx, val in fields.items():
        cols[idx] = val
    return ",".join(cols) + "\r\n"


def sbs_lines(tid: TargetId, fix: GeoFix, now: Utc, identify: bool) -> list[str]:
    """The SBS-1 lines of one fix: [MSG,1 if identify], MSG,3, MSG,4 (field indices 0-based)."""
    ve, vn, vu = (float(v) for v in fix.vel_enu_m_s)
    out = []
    if identify:
        out.append(_line(1, tid, now, {10: tid.callsign, 18: "0", 19: "0", 20: "0", 21: "0"}))
    out.append(_line(3, tid, now, {
        11: f"{ft_from_m(fix.alt_amsl_m):.0f}", 14: f"{fix.lat_deg:.7f}",
        15: f"{fix.lon_deg:.7f}", 18: "0", 19: "0", 20: "0", 21: "0"}))
    out.append(_line(4, tid, now, {
        12: f"{knots_from_m_s(math.hypot(ve, vn)):.1f}",
        13: f"{ground_course_deg(ve, vn):.1f}", 16: f"{fpm_from_m_s(vu):.0f}"}))
    return out


def parse_sbs_line(line: str) -> dict[str, str]:
    """Split one SBS-1 line into named fields (for clients and tests).

    Raises ValueError if the line is not a 22-field MSG line.
    """
    cols = line.rstrip("\r\n").split(",")
    if len(cols) != 22 or cols[0] != "MSG":
        raise ValueError(f"not an SBS-1 MSG line with 22 fields: {line!r}")
    names = ["msg", "type", "session", "aircraft", "hex", "flight", "date_gen", "time_gen",
             "date_log", "time_log", "callsign", "altitude_ft", "ground_speed_kt", "track_deg",
             "lat", "lon", "vertical_rate_fpm", "squawk", "alert", "emergency", "spi",
             "on_ground"]
    return dict(zip(names, cols, strict=True))


class SbsCueSink(CueSink):
    """The SBS-1 TCP server as a CueSink.

    Args:
        site: the array's site, or a mapping array_id -> Site.
        host, port: where to listen (port 0 = pick a free one; see `port`).
        rate_hz: lines per confirmed track per second.
        identities: ICAO/callsign allocation (share the MAVLink sink's to get the same addresses).
        max_backlog_bytes: drop a client with more than this queued.
        simulated: every array's input is simulated (the site config forces it); arrays
            whose stream says so (`on_stream`) are marked too.
        max_clients: clients served at once (1..1024); more are refused and counted.

    Counters: clients_accepted, clients (connected now), clients_dropped, clients_refused
    (over max_clients), clients_half_closed (connected now, half-closed), accept_errors
    (accept failed, e.g. out of file descriptors), lines_sent.
    """

    def __init__(self, site: Site | Mapping[str, Site], host: str = "127.0.0.1",
                 port: int = 30003, rate_hz: float = 2.0,
                 identities: TargetIdentities | None = None,
                 max_backlog_bytes: int = 65536, simulated: bool = False,
                 max_clients: int = DEFAULT_MAX_CLIENTS) -> None:
        if not (isinstance(max_clients, int) and 1 <= max_clients <= MAX_CLIENTS_LIMIT):
            raise ValueError(f"SBS-1 max_clients must be an integer in [1, "
                             f"{MAX_CLIENTS_LIMIT}], got {max_clients!r}")
        if not (isinstance(rate_hz, int | float) and 0.0 < rate_hz <= 100.0):
            raise ValueError(f"SBS-1 rate_hz must be in (0, 100] Hz, got {rate_hz!r}")
        if not 0 <= port <= 65535:
            raise ValueError(f"SBS-1 port must be in [0, 65535], got {port!r}")
        self._sites = site
        self._rate_hz = float(rate_hz)
        self.identities = identities or TargetIdentities()
        self._force_simulated = bool(simulated)
        self._simulated: dict[str, bool] = {}
        self._max_backlog = max_backlog_bytes
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._server.bind((host, port))
        except OSError as exc:
            self._server.close()
            raise ValueError(f"SBS-1 feed cannot listen on {host}:{port}: {exc}") from exc
        self._server.listen(LISTEN_BACKLOG)
        self._server.setblocking(False)
        self.port = int(self._server.getsockname()[1])
        self.max_clients = max_clients
        self._clients: dict[socket.socket, bytearray] = {}
        self._half_closed: set[socket.socket] = set()
        self._lock = threading.RLock()  # clients: the accept thread and the callers
        self._next_due: dict[tuple[str, int], Utc] = {}
        self._identified: set[tuple[str, int]] = set()
        self.lines_sent = 0
        self.clients_accepted = 0
        self.clients_dropped = 0
        self.clients_refused = 0
        self.accept_errors = 0
        self._closing = threading.Event()
        self._acceptor = threading.Thread(target=self._accept_loop, name="cuas-sbs-accept",
                                          daemon=True)
        self._acceptor.start()

    def on_stream(self, array_id: str, simulated: bool) -> None:
        self._simulated[array_id] = bool(simulated)

    def counters(self) -> dict[str, object]:
        """{"sbs": clients_accepted, clients, clients_dropped, clients_refused,
        clients_half_closed, accept_errors, max_clients, lines_sent}."""
        with self._lock:
            return {"sbs": {"clients_accepted": self.clients_accepted,
                            "clients": self.n_clients, "clients_dropped": self.clients_dropped,
                            "clients_refused": self.clients_refused,
                            "clients_half_closed": len(self._half_closed),
                            "accept_errors": self.accept_errors,
                            "max_clients": self.max_clients, "lines_sent": self.lines_sent}}

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    def _site(self, array_id: str) -> Site:
        if isinstance(self._sites, Site):
            return self._sites
        if array_id not in self._sites:
            raise ValueError(f"no site configured for array {array_id!r}")
        return self._sites[array_id]

    def _accept_loop(self) -> None:
        """The accept thread: drain the listen queue whenever it is readable."""
        while not self._closing.is_set():
            try:
                readable, _, _ = select.select([self._server], [], [], 0.2)
            except (OSError, ValueError):
                return  # closed
            if readable and not self._closing.is_set() and self._accept() == "error":
                self._closing.wait(0.05)  # e.g. EMFILE: the connection waits in the queue

    def _accept(self) -> str:
        """Accept until the queue is empty ("drained") or accept fails ("error")."""
        with self._lock:
            while True:
                try:
                    conn, _ = self._server.accept()
                except (BlockingIOError, InterruptedError):
                    return "drained"
                except OSError:
                    self.accept_errors += 1
                    return "error"
                if len(self._clients) >= self.max_clients:
                    self.clients_refused += 1
                    with contextlib.suppress(OSError):
                        conn.close()
                    continue
                conn.setblocking(False)
                self._clients[conn] = bytearray()
                self.clients_accepted += 1

    def _drop(self, conn: socket.socket) -> None:
        if self._clients.pop(conn, None) is not None:
            self.clients_dropped += 1
        self._half_closed.discard(conn)
        with contextlib.suppress(OSError):
            conn.close()

    def _flush(self) -> None:
        for conn, buf in list(self._clients.items()):
            if conn not in self._half_closed:
                # read and discard whatever a client sends; b"" means it shut down its
                # sending side (or closed): keep sending until a send fails
                try:
                    if conn.recv(4096) == b"":
                        self._half_closed.add(conn)
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError:
                    self._drop(conn)
                    continue
            if not buf:
                continue
            try:
                n = conn.send(buf)
                del buf[:n]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(conn)
                continue
            if len(buf) > self._max_backlog:
                self._drop(conn)

    def _broadcast(self, lines: list[str]) -> None:
        data = "".join(lines).encode("ascii")
        with self._lock:
            for buf in self._clients.values():
                buf.extend(data)
            self.lines_sent += len(lines)

    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
        if not isinstance(now, Utc):
            raise TypeError(f"now must be a Utc instant, got {now!r}")
        self._accept()
        key = (array_id, int(track.track_id))
        if track.status != TrackStatus.CONFIRMED:
            self._next_due.pop(key, None)
            self._identified.discard(key)
        else:
            due = self._next_due.get(key)
            if due is None or now >= due:
                period = 1.0 / self._rate_hz
                late = due is None or now.seconds_since(due) > period
                self._next_due[key] = now + period if late or due is None else due + period
                tid = self.identities.get(array_id, track.track_id)
                if self._force_simulated or self._simulated.get(array_id, False):
                    tid = replace(tid, callsign=SIMULATED_CALLSIGN_PREFIX + tid.callsign[-4:])
                fix = track_to_fix(track, self._site(array_id))
                self._broadcast(sbs_lines(tid, fix, now, key not in self._identified))
                self._identified.add(key)
        with self._lock:
            self._flush()

    def tick(self, now: Utc) -> None:
        self._accept()
        with self._lock:
            self._flush()

    def close(self) -> None:
        self._closing.set()
        if self._acceptor.is_alive() and self._acceptor is not threading.current_thread():
            self._acceptor.join(2.0)
        with self._lock:
            for conn in list(self._clients):
                self._clients.pop(conn, None)
                with contextlib.suppress(OSError):
                    conn.close()
            self._half_closed.clear()
            with contextlib.suppress(OSError):
                self._server.close()
