"""Hostile SBS-1 clients (issue 19 item 8), real TCP sockets on 127.0.0.1.

1. 250 clients connect at once to a feed ticking at 10 Hz with a confirmed track:
   within 2 s every one is answered, either served (it reads SBS-1 lines) or refused
   (it reads end of file), and the feed counts max_clients accepted and the rest refused.
2. A client that half-closes (shuts down its sending side) keeps its feed until it
   really closes; then it is dropped.
3. `cuas run` with [sbs] max_clients = 4 and 10 clients: its final JSON counts 6 refused.
"""

from __future__ import annotations

import contextlib
import json
import resource
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import tomli_w
from mavlink_helpers import P0, SITE, V0

from adapters.zenoh_config import free_loopback_endpoint
from gcs_plugin.app.config import EXAMPLE_TOML, SbsConfig
from gcs_plugin.cues.sbs import DEFAULT_MAX_CLIENTS, LISTEN_BACKLOG, SbsCueSink, parse_sbs_line
from gcs_plugin.cues.track_stream import straight_flight

REPO = Path(__file__).resolve().parents[2]
N_CLIENTS = 250


def _enough_file_descriptors(n: int) -> None:
    """Raise the soft RLIMIT_NOFILE to hold n client sockets plus the feed's (the hard
    limit permitting); fail, not skip, if it cannot."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = n + DEFAULT_MAX_CLIENTS + 256
    if soft != resource.RLIM_INFINITY and soft < need:
        if hard != resource.RLIM_INFINITY and hard < need:
            raise AssertionError(f"RLIMIT_NOFILE hard limit {hard} < {need} needed")
        resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))


class _Feeder:
    """Drives a sink like `cuas run` does: a confirmed track and a tick every 0.1 s."""

    def __init__(self, sink: SbsCueSink) -> None:
        self.sink = sink
        self.items = straight_flight(SITE, P0, V0, duration_s=60.0, tentative_s=0.0).items
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.loop, daemon=True)

    def loop(self) -> None:
        k = 0
        while not self.stop.is_set():
            a, tr = self.items[k % (len(self.items) - 1)]
            self.sink.on_track(a, tr, tr.utc)
            self.sink.tick(tr.utc)
            k += 1
            self.stop.wait(0.1)

    def __enter__(self) -> _Feeder:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)


def _answers(port: int, n: int, deadline_s: float) -> tuple[dict[str, int], float, list]:
    """Connect n clients at once; wait until each reads data (served) or EOF/reset
    (refused). Returns (counts, seconds to the last answer, open sockets)."""
    sel = selectors.DefaultSelector()
    socks = []
    t0 = time.monotonic()
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        s.connect_ex(("127.0.0.1", port))
        sel.register(s, selectors.EVENT_READ)
        socks.append(s)
    counts = {"served": 0, "refused": 0, "unanswered": 0}
    pending = set(socks)
    last = 0.0
    while pending and time.monotonic() - t0 < deadline_s:
        for key, _ in sel.select(timeout=0.05):
            s = key.fileobj
            try:
                data = s.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            counts["served" if data else "refused"] += 1
            if data:
                parse_sbs_line(data.decode("ascii").split("\r\n")[0] + "\r\n")
            sel.unregister(s)
            pending.discard(s)
            last = time.monotonic() - t0
    counts["unanswered"] = len(pending)
    sel.close()
    return counts, last, socks


def test_250_concurrent_clients_are_all_answered_within_2_s() -> None:
    _enough_file_descriptors(N_CLIENTS)
    assert LISTEN_BACKLOG >= 64 and SbsConfig().max_clients == DEFAULT_MAX_CLIENTS == 32
    sink = SbsCueSink(SITE, port=0, rate_hz=10.0)
    try:
        with _Feeder(sink):
            counts, last_s, socks = _answers(sink.port, N_CLIENTS, deadline_s=2.0)
            c = sink.counters()["sbs"]
        for s in socks:
            s.close()
    finally:
        sink.close()
    print(f"250 concurrent clients: {counts}, last answer after {last_s * 1000:.0f} ms, "
          f"counters {c}")
    assert counts == {"served": 32, "refused": N_CLIENTS - 32, "unanswered": 0}
    assert last_s < 2.0
    assert c["clients_accepted"] == 32 and c["clients_refused"] == N_CLIENTS - 32
    assert c["accept_errors"] == 0


def test_half_closed_client_keeps_its_feed_until_it_closes() -> None:
    sink = SbsCueSink(SITE, port=0, rate_hz=10.0)
    try:
        with _Feeder(sink):
            cl = socket.create_connection(("127.0.0.1", sink.port), timeout=2)
            cl.shutdown(socket.SHUT_WR)  # nothing more from us; we still read
            time.sleep(0.5)
            cl.settimeout(1.0)
            buf = b""
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                buf += cl.recv(65536)
            c = sink.counters()["sbs"]
            assert c["clients"] == 1 and c["clients_half_closed"] == 1
            lines = [ln for ln in buf.decode("ascii").split("\r\n") if ln]
            assert len(lines) >= 10 and all(parse_sbs_line(ln + "\r\n") for ln in lines)
            cl.close()  # now really gone: the next sends fail and it is dropped
            t0 = time.monotonic()
            while sink.counters()["sbs"]["clients"] and time.monotonic() - t0 < 3.0:
                time.sleep(0.05)
            c = sink.counters()["sbs"]
    finally:
        sink.close()
    assert c["clients"] == 0 and c["clients_dropped"] == 1 and c["clients_half_closed"] == 0


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_cuas_run_counts_refused_sbs_clients_in_its_final_json(tmp_path: Path) -> None:
    doc = tomllib.loads(EXAMPLE_TOML)
    doc.pop("mavlink")
    doc["zenoh"]["listen"] = [free_loopback_endpoint()]
    port = _free_tcp_port()
    doc["sbs"] = {"enabled": True, "host": "127.0.0.1", "port": port, "max_clients": 4}
    cfg = tmp_path / "site.toml"
    cfg.write_text(tomli_w.dumps(doc))
    err = open(tmp_path / "run.err", "w+")  # noqa: SIM115 - closed below
    run = subprocess.Popen([sys.executable, "-m", "cuas.cli", "run", "--config",
                            str(cfg)], cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True)
    socks = []
    try:
        end = time.monotonic() + 60
        while "event=ready" not in (tmp_path / "run.err").read_text():
            assert run.poll() is None and time.monotonic() < end, \
                (tmp_path / "run.err").read_text()
            time.sleep(0.1)
        for _ in range(10):
            socks.append(socket.create_connection(("127.0.0.1", port), timeout=2))
        eof = 0
        for s in socks:
            s.settimeout(0.5)
            with contextlib.suppress(TimeoutError):  # served: no track, nothing to read
                eof += s.recv(100) == b""
        run.send_signal(signal.SIGTERM)
        out, _ = run.communicate(timeout=30)
    finally:
        for s in socks:
            s.close()
        if run.poll() is None:
            run.kill()
            run.wait(10)
        err.close()
    assert run.returncode == 0, (tmp_path / "run.err").read_text()
    sbs = json.loads(out.strip().splitlines()[-1])["cues"]["sbs"]
    assert eof == 6
    assert sbs["clients_accepted"] == 4 and sbs["clients_refused"] == 6
    assert sbs["max_clients"] == 4
