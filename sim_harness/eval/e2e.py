"""End-to-end harness: `cuas publish` and `cuas run` as separate processes on loopback zenoh.

    python -m sim_harness.eval.e2e SESSION [--speed 1] [--policy fixed:0.5] [--mavlink]
        [--sbs] [--compare] [--work DIR] [--gcs-port 14550]

What it does:

1. writes a loopback-only site.toml into the work directory (one free tcp
   port on 127.0.0.1 where `cuas run` listens; multicast scouting off; the
   session's array geometry, fs and full_scale_pa; with `--mavlink` a
   [mavlink] table sending to a UDP port on 127.0.0.1; with `--sbs` an [sbs]
   table whose TCP port, 0 = any free one, the runner logs as `event=sbs_listen`);
2. starts `python -m cuas.cli run --config site.toml` and waits for its
   `event=ready` log line;
3. opens its own zenoh session (connecting to the runner) with a track
   listener on `cuas/<site>/tracks/**`, (with `--mavlink`) a pymavlink UDP
   listener, and (with `--sbs`) a TCP client of the runner's SBS-1 feed;
4. starts `python -m cuas.cli publish SESSION --config site.toml` and
   waits for it to finish (real time at `--speed 1`);
5. stops the runner with SIGTERM and reads its one JSON line of counters.

`--compare` also runs `replay_session` on the same session and checks that
every track message equals the replay's step at the same t_k (estimates within
1e-6 m). To watch it in a GCS instead of the harness listener: `--mavlink
--gcs-port 14550` sends the MAVLink output to QGroundControl/Mission Planner's
default UDP port (the harness then listens on nothing for MAVLink).

Glossary: K steps.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w
from pymavlink import mavutil

from adapters.session import read_session
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from gcs_plugin.cues.sbs import parse_sbs_line
from gcs_plugin.cues.track_publisher import TrackListener
from gcs_plugin.loop.policy import STEP_RATE_HZ
from sim_harness.eval.replay import replay_session

REPO = Path(__file__).resolve().parents[2]
SITE = "e2e"


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_site_toml(session_dir: Path, out: Path, endpoint: str, policy: str = "fixed:0.5",
                    mavlink_port: int | None = None, n_arrays: int = 1,
                    sbs_port: int | None = None) -> Path:
    """A loopback-only site.toml for `session_dir`'s array (ids `<id>`, or `a0..` if several);
    [mavlink] to udpout 127.0.0.1:`mavlink_port`, [sbs] on 127.0.0.1:`sbs_port` when given."""
    s = read_session(session_dir, load_audio=False)
    g = s.geometry
    ids = [g.array_id] if n_arrays == 1 else [f"a{i}" for i in range(n_arrays)]
    doc: dict[str, Any] = {
        "site": {"name": SITE, "lat": s.site.lat, "lon": s.site.lon,
                 "alt_amsl": s.site.alt_amsl, "yaw_deg": s.site.yaw_deg},
        "zenoh": {"mode": "peer", "listen": [endpoint], "connect": [],
                  "multicast_scouting": False},
        "arrays": [{"id": aid, "mic_positions": g.mic_positions.tolist(), "fs": g.fs,
                    "full_scale_pa": s.full_scale_pa, "sample_format": s.sample_format}
                   for aid in ids],
        "models": {"localizer": "classical", "policy": policy, "step_rate_hz": STEP_RATE_HZ},
    }
    if mavlink_port is not None:
        doc["mavlink"] = {"url": f"udpout:127.0.0.1:{mavlink_port}", "simulated": True}
    if sbs_port is not None:
        doc["sbs"] = {"enabled": True, "host": "127.0.0.1", "port": sbs_port, "rate_hz": 2.0}
    out.write_text(tomli_w.dumps(doc))
    return out


class _LineReader:
    """Collects a process stream's lines on a thread; `wait_for(text)`."""

    def __init__(self, stream: Any) -> None:
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._th = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._th.start()

    def _run(self, stream: Any) -> None:
        for line in stream:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self.lines.append("\0eof")
            self._cv.notify_all()

    def wait_for(self, text: str, timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        with self._cv:
            while True:
                if any(text in ln for ln in self.lines):
                    return True
                if "\0eof" in self.lines:
                    return False
                left = t_end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)

    def join(self, timeout_s: float) -> list[str]:
        self._th.join(timeout_s)
        return [ln for ln in self.lines if ln != "\0eof"]


class MavlinkListener:
    """A pymavlink UDP listener on 127.0.0.1 (what a GCS would be); counts message types."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.types: dict[str, int] = {}
        self.adsb: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            t = m.get_type()
            self.types[t] = self.types.get(t, 0) + 1
            if t == "ADSB_VEHICLE":
                self.adsb.append(m.to_dict())

    def close(self) -> None:
        self._stop.set()
        self._th.join(2.0)
        self.conn.close()


class SbsClient:
    """A TCP client of an SBS-1 feed on 127.0.0.1 (what QGroundControl's ADSB server setting
    does); keeps every line, parsed."""

    def __init__(self, port: int, timeout_s: float = 5.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        self.sock.settimeout(0.2)
        self.lines: list[dict[str, str]] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data
            *done, buf = buf.split(b"\r\n")
            self.lines += [parse_sbs_line(ln.decode("ascii")) for ln in done if ln]

    def close(self) -> None:
        self._stop.set()
        self._th.join(2.0)
        self.sock.close()


@dataclass
class E2EResult:
    """What came out of one end-to-end run.

    Attributes:
        tracks: every track message received on zenoh, in arrival order.
        run_counters: the runner's final JSON line (None if it printed none).
        publish: the publisher's final JSON line(s).
        mavlink_types: MAVLink message type -> count seen by the listener.
        adsb: the ADSB_VEHICLE messages seen (dicts).
        sbs: the SBS-1 lines the feed's client read (parsed dicts), with `sbs`.
        run_rc, publish_rc: exit codes. run_log: the runner's stderr lines.
        site_toml: the configuration used.
    """

    tracks: list[dict[str, Any]]
    run_counters: dict[str, Any] | None
    publish: list[dict[str, Any]]
    mavlink_types: dict[str, int] = field(default_factory=dict)
    adsb: list[dict[str, Any]] = field(default_factory=list)
    sbs: list[dict[str, str]] = field(default_factory=list)
    run_rc: int | None = None
    publish_rc: list[int] = field(default_factory=list)
    run_log: list[str] = field(default_factory=list)
    site_toml: Path | None = None


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cuas.cli", *args]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if "PYTHONPATH" in env
                                     else "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _last_json(lines: list[str]) -> dict[str, Any] | None:
    for ln in reversed(lines):
        if ln.startswith("{"):
            try:
                return dict(json.loads(ln))
            except ValueError:
                continue
    return None


def run_e2e(session_dir: str | Path, work_dir: str | Path | None = None, speed: float = 1.0,
            policy: str = "fixed:0.5", mavlink: bool = False, gcs_port: int | None = None,
            n_arrays: int = 1, settle_s: float = 1.0, timeout_s: float = 300.0,
            sbs: bool = False) -> E2EResult:
    """Run publish -> run over loopback zenoh as separate processes; see the module docstring.

    Args:
        session_dir: the session to publish. work_dir: where site.toml goes (default: a
            temporary directory). speed: publish speed (x real time). policy: the loop's policy.
        mavlink: configure [mavlink] and listen to it (on `gcs_port` if given: no listener).
        n_arrays: publish the session as this many arrays at once (ids a0, a1, ...).
        sbs: configure [sbs] (a free port on 127.0.0.1) and read the feed with a TCP client.
        settle_s: after the publishers end, stop the runner once no track came for this long, s.
    """
    sdir = Path(session_dir)
    work = Path(work_dir) if work_dir is not None else Path(tempfile.mkdtemp(prefix="cuas-e2e-"))
    work.mkdir(parents=True, exist_ok=True)
    endpoint = free_loopback_endpoint()
    mav_port = None
    if mavlink:
        mav_port = gcs_port if gcs_port is not None else free_udp_port()
    cfg = write_site_toml(sdir, work / "site.toml", endpoint, policy, mav_port, n_arrays,
                          sbs_port=0 if sbs else None)
    mav = MavlinkListener(mav_port) if (mavlink and gcs_port is None and mav_port) else None
    runner = subprocess.Popen(_cli("run", "--config", str(cfg)), cwd=REPO, env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out_r, err_r = _LineReader(runner.stdout), _LineReader(runner.stderr)
    pubs: list[subprocess.Popen[str]] = []
    zs = None
    listener = None
    sbs_client = None
    try:
        if not err_r.wait_for("event=ready", 60.0):
            raise RuntimeError("cuas run did not become ready:\n" + "\n".join(err_r.lines[-20:]))
        if sbs:
            line = next(ln for ln in err_r.lines if "event=sbs_listen" in ln)
            sbs_client = SbsClient(int(line.rsplit("port=", 1)[1].split()[0]))
        zs = open_session(ZenohSettings(connect=(endpoint,)))
        listener = TrackListener(zs, SITE)
        time.sleep(0.3)
        ids = [read_session(sdir, load_audio=False).geometry.array_id] if n_arrays == 1 \
            else [f"a{i}" for i in range(n_arrays)]
        for aid in ids:
            pubs.append(subprocess.Popen(
                _cli("publish", str(sdir), "--config", str(cfg), "--array", aid,
                     "--speed", str(speed), "--no-progress"),
                cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        pub_out: list[dict[str, Any]] = []
        for p in pubs:
            so, se = p.communicate(timeout=timeout_s)
            js = _last_json(so.splitlines())
            if js is not None:
                pub_out.append(js)
            elif p.returncode != 0:
                raise RuntimeError(f"cuas publish failed ({p.returncode}): {se[-2000:]}")
        n_seen = -1  # wait until the runner has caught up: no new track for settle_s
        t_end = time.monotonic() + 30.0
        while len(listener.snapshot()) != n_seen and time.monotonic() < t_end:
            n_seen = len(listener.snapshot())
            time.sleep(settle_s)
        runner.send_signal(signal.SIGTERM)
        runner.wait(timeout=30)
        run_lines = out_r.join(5.0)
        log = err_r.join(5.0)
        res = E2EResult(tracks=listener.snapshot(), run_counters=_last_json(run_lines),
                        publish=pub_out, run_rc=runner.returncode,
                        publish_rc=[int(p.returncode) for p in pubs], run_log=log,
                        site_toml=cfg)
    finally:
        for p in [*pubs, runner]:
            if p.poll() is None:
                p.kill()
                p.wait(10)
        if listener is not None:
            listener.close()
        if zs is not None:
            zs.close()
        if mav is not None:
            mav.close()
        if sbs_client is not None:
            sbs_client.close()
    if sbs_client is not None:
        res.sbs = list(sbs_client.lines)
    if mav is not None:
        res.mavlink_types = dict(mav.types)
        res.adsb = list(mav.adsb)
    return res


def compare_with_replay(tracks: list[dict[str, Any]], replay_steps: list[Any],
                        array_id: str | None = None) -> dict[str, Any]:
    """Match live track messages with replay steps by t_k.

    Returns {"compared", "missing_in_replay", "max_abs_err_m", "localized_mismatch",
    "status_mismatch", "replay_steps", "live_steps"}: max_abs_err_m over every
    coordinate of the raw estimates (0 when none differ).
    """
    by_t = {round(s.t_k, 6): s for s in replay_steps}
    live = [m for m in tracks if array_id is None or m["array"] == array_id]
    err = 0.0
    compared = missing = loc_mis = status_mis = 0
    for m in live:
        s = by_t.get(round(m["t_k"], 6))
        if s is None:
            missing += 1
            continue
        compared += 1
        if bool(m["localized"]) != bool(s.localized):
            loc_mis += 1
            continue
        if m["status"] != s.track.status.value:
            status_mis += 1
        if m["estimate"] is not None:
            err = max(err, max(abs(a - float(b)) for a, b in zip(m["estimate"], s.estimate.p,
                                                                    strict=True)))
    return {"compared": compared, "missing_in_replay": missing,
            "max_abs_err_m": err if math.isfinite(err) else float("inf"),
            "localized_mismatch": loc_mis, "status_mismatch": status_mis,
            "replay_steps": len(replay_steps), "live_steps": len(live)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_harness.eval.e2e", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path, help="session directory to publish")
    ap.add_argument("--speed", type=float, default=1.0, help="publish speed (x real time)")
    ap.add_argument("--policy", default="fixed:0.5", help="policy spec of the loop")
    ap.add_argument("--mavlink", action="store_true", help="configure and listen to MAVLink out")
    ap.add_argument("--gcs-port", type=int, default=None,
                    help="send MAVLink to this UDP port on 127.0.0.1 (e.g. 14550 for a GCS)")
    ap.add_argument("--sbs", action="store_true", help="serve the SBS-1 feed and read it")
    ap.add_argument("--arrays", type=int, default=1, help="publish as this many arrays at once")
    ap.add_argument("--compare", action="store_true", help="compare with replay_session")
    ap.add_argument("--work", type=Path, default=None, help="work directory (site.toml)")
    args = ap.parse_args(argv)
    if not args.session.is_dir():
        print(f"e2e: error: session directory {args.session} does not exist", file=sys.stderr)
        return 2
    res = run_e2e(args.session, args.work, speed=args.speed, policy=args.policy,
                  mavlink=args.mavlink or args.gcs_port is not None, gcs_port=args.gcs_port,
                  n_arrays=args.arrays, sbs=args.sbs)
    summary: dict[str, Any] = {"tracks": len(res.tracks), "run_rc": res.run_rc,
                               "publish_rc": res.publish_rc, "mavlink": res.mavlink_types,
                               "sbs_lines": len(res.sbs),
                               "totals": (res.run_counters or {}).get("totals")}
    if args.compare:
        rep = replay_session(args.session, policy_spec=args.policy,
                             out_dir=Path(tempfile.mkdtemp(prefix="cuas-e2e-replay-")))
        summary["compare"] = compare_with_replay(res.tracks, rep.steps)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
