"""Live cues a GCS and a camera can trust, end to end with real parts.

zenoh on loopback; `cuas run` and `cuas publish` as separate processes (the publisher stamps
every chunk with the real UTC of its first frame, the runner takes its stream clock from
those stamps); one UDP MAVLink endpoint on 127.0.0.1 where a pymavlink parser plays the GCS
and a pymavlink fake gimbal manager (system 1, component 1: the autopilot, where PX4 and
ArduPilot run the manager, i.e. the camera defaults) answers MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE
with ACCEPTED and GIMBAL_MANAGER_STATUS. Both share the endpoint, as a GCS and a vehicle behind
one router do.

The session: anechoic scene, synthetic hover (a drone wandering within ~0.5 m of a point
~24 m from the array), 6 s, classical localizer, fixed 0.5 s windows. The site config does
NOT set [mavlink] simulated: the SIMULATED flag must come from the session's meta.toml via the
publisher's `info` reply. ADSB rate 100 Hz (every confirmed step sends one), so the live and
the replayed tlog hold the same set of messages except for steps live never runs (the last
ones, which only the replay's end-of-stream flush runs).

What is checked, and what "within the track's error" means here:

- every ADSB_VEHICLE has tslc <= 1 and ADSB_FLAGS_SIMULATED;
- its position is one of the live track states (within the wire rounding) and its distance
  to the truth at that state's time is at most the largest error of the replay's confirmed
  track on this session, measured independently from the replay's steps and the truth: the
  ADSB reports the track and adds no error (no clock mixing, no lead applied twice); and
  its direction from the array is within 1 deg of the truth's (classical direction error on
  this session is ~0.35 deg);
- every GIMBAL_MANAGER_SET_PITCHYAW, pitch and yaw within 3 deg of the direction from the
  camera (at the array origin: range errors of the acoustic fix do not enter) to the truth at
  the command's arrival time at the manager plus the camera's latency (0.2 s);
- the replayed session's cues.tlog has the same ADSB_VEHICLE fields as the live tlog
  (every field but tslc), message for message, for the steps both ran.

Figures of a run are printed (pytest -s) and reported in the issue's notes.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import socket
import subprocess
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from cli_helpers import cuas_cmd, cuas_env
from pymavlink.dialects.v20 import common as mavlink2

from adapters.clock import Utc
from adapters.session import read_session, write_session
from adapters.zenoh_config import free_loopback_endpoint
from gcs_plugin.app.config import load_config
from gcs_plugin.cues.geo import enu_to_geodetic, geodetic_to_enu
from gcs_plugin.cues.mavlink.config import CameraConfig
from gcs_plugin.cues.mavlink.gimbal import pitch_yaw_to
from gcs_plugin.cues.mavlink.tlog import read_tlog
from gcs_plugin.types import TrackStatus
from sim_harness.eval.e2e import write_site_toml
from sim_harness.eval.replay import build_sinks, replay_session
from sim_harness.world.simulate import SimConfig, simulate_session

REPO = Path(__file__).resolve().parents[2]
LATENCY_S = 0.2
POLICY = "fixed:0.5"


class GcsAndGimbalManager:
    """One UDP endpoint on 127.0.0.1: parses everything (the GCS) and answers as the gimbal
    manager of system 1, component 1."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = int(self.sock.getsockname()[1])
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.msgs: list[tuple[Utc, Any]] = []  # (arrival UTC, message)
        self.primary = (0, 0)
        self.peer: Any = None
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _send(self, msg: Any) -> None:
        if self.peer is not None:
            self.sock.sendto(msg.pack(self.tx), self.peer)

    def _status(self) -> None:
        self._send(mavlink2.MAVLink_gimbal_manager_status_message(
            0, 0, 1, self.primary[0], self.primary[1], 0, 0))

    def _run(self) -> None:
        next_status = 0.0
        while not self._stop.is_set():
            try:
                data, self.peer = self.sock.recvfrom(65535)
            except TimeoutError:
                data = b""
            now = Utc.now()
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                self.msgs.append((now, m))
                if m.get_type() == "COMMAND_LONG" and \
                        m.command == mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and \
                        (m.target_system, m.target_component) == (1, 1):
                    self.primary = (int(m.param1), int(m.param2)) if m.param1 > 0 else (0, 0)
                    self._send(mavlink2.MAVLink_command_ack_message(
                        m.command, mavlink2.MAV_RESULT_ACCEPTED))
                    self._status()
            if time.monotonic() >= next_status:  # the manager's 1 Hz status
                self._status()
                next_status = time.monotonic() + 1.0

    def of_type(self, kind: str) -> list[tuple[Utc, Any]]:
        return [(t, m) for t, m in self.msgs if m.get_type() == kind]

    def close(self) -> None:
        self._stop.set()
        self._th.join(2.0)
        self.sock.close()


def _wait_line(proc: subprocess.Popen[str], text: str, timeout_s: float,
               seen: list[str]) -> bool:
    """Read proc.stderr lines into `seen` until one contains `text` (False on EOF/timeout)."""
    assert proc.stderr is not None
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        line = proc.stderr.readline()
        if not line:
            return False
        seen.append(line)
        if text in line:
            return True
    return False


@pytest.fixture(scope="module")
def hover(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = simulate_session(SimConfig(scene="anechoic", trajectory="synthetic:hover",
                                   duration_s=6.0, seed=5, array_id="rig1"))
    assert s.simulated
    return write_session(s, tmp_path_factory.mktemp("live_e2e") / "hover")


def _site_toml(session_dir: Path, work: Path, endpoint: str, mav_port: int) -> tuple[Path,
                                                                                     CameraConfig]:
    path = write_site_toml(session_dir, work / "site.toml", endpoint, POLICY, mav_port)
    doc = tomllib.loads(path.read_text())
    doc["mavlink"] = {"url": f"udpout:127.0.0.1:{mav_port}", "adsb_rate_hz": 100.0}
    site = doc["site"]
    # the camera stands at the array origin (on its mast), facing north-east
    cam = {"name": "cam1", "lat": site["lat"], "lon": site["lon"],
           "alt_amsl": site["alt_amsl"], "mount_yaw_deg": 45.0, "rate_hz": 5.0,
           "latency_s": LATENCY_S}
    doc["cameras"] = [cam]
    path.write_text(tomli_w.dumps(doc))
    return path, CameraConfig(**cam)


def test_live_cues_tslc_simulated_position_gimbal_and_replay_agree(hover: Path,
                                                                  tmp_path: Path) -> None:
    t_start = time.monotonic()
    endpoint = free_loopback_endpoint()
    peer = GcsAndGimbalManager()
    cfg, cam = _site_toml(hover, tmp_path, endpoint, peer.port)
    live_tlog, live_csv = tmp_path / "live.tlog", tmp_path / "live_tracks.csv"
    runner = subprocess.Popen(cuas_cmd("run", "--config", str(cfg), "--tlog", str(live_tlog),
                                   "--tracks-csv", str(live_csv)),
                              cwd=REPO, env=cuas_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    log: list[str] = []
    publisher = None
    try:
        assert _wait_line(runner, "ready", 60.0, log), "".join(log[-20:])
        drain = threading.Thread(target=lambda: log.extend(iter(runner.stderr.readline, "")),
                                 daemon=True)
        drain.start()
        publisher = subprocess.run(cuas_cmd("publish", str(hover), "--config", str(cfg),
                                        "--no-progress"), cwd=REPO, env=cuas_env(),
                                   capture_output=True, text=True, timeout=60)
        assert publisher.returncode == 0, publisher.stderr[-2000:]
        time.sleep(1.0)  # the last chunks' steps
        runner.send_signal(signal.SIGTERM)
        out, _ = runner.communicate(timeout=30)
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait(10)
        peer.close()
    assert runner.returncode == 0, "".join(log[-30:])
    final = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])

    session = read_session(hover, load_audio=False)
    truth, site = session.truth, session.site
    assert truth is not None

    # the runner's clock came from the publisher's real UTC stamps: utc_k - t_k is one
    # instant (sample 0's UTC), minutes from now, not the session's 2025 default
    rows = list(csv.DictReader(live_csv.read_text().splitlines()))
    assert len(rows) == final["totals"]["steps"] > 40
    utc0s = [Utc.parse(r["utc_k"]).seconds_since(Utc(0)) - float(r["t_k"]) for r in rows]
    assert max(utc0s) - min(utc0s) < 1e-5
    utc0 = Utc(0) + float(np.median(utc0s))
    assert abs(Utc.now().seconds_since(utc0)) < 120.0

    # 1. every ADSB_VEHICLE the GCS got: tslc <= 1, SIMULATED set
    adsb = peer.of_type("ADSB_VEHICLE")
    assert len(adsb) >= 20, len(adsb)
    tslc = [m.tslc for _, m in adsb]
    assert max(tslc) <= 1, tslc
    assert all(m.flags & mavlink2.ADSB_FLAGS_SIMULATED for _, m in adsb)

    # 2. positions: each is a live track state; its error vs truth <= the track's own error
    confirmed = [r for r in rows if r["status"] == TrackStatus.CONFIRMED.value]
    states = np.array([[float(r[k]) for k in ("x", "y", "z")] for r in confirmed])
    t_states = np.array([float(r["t_k"]) for r in confirmed])
    # replayed with the site's [mavlink] table (the same ADSB rate) and camera
    site_cfg = load_config(cfg)
    rep_dir = tmp_path / "replay"
    rep_dir.mkdir()
    replay = replay_session(hover, policy_spec=POLICY, out_dir=rep_dir,
                            sinks=build_sinks(rep_dir, read_session(hover), site_cfg.mavlink,
                                              site_cfg.cameras))
    rep_conf = [s for s in replay.steps if s.track.status == TrackStatus.CONFIRMED]
    track_err = max(float(np.linalg.norm(s.track.x[:3] - truth.position_at(s.t_k)))
                    for s in rep_conf)
    adsb_err, adsb_dir_err = [], []
    for _, m in adsb:
        p = geodetic_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.altitude * 1e-3, site)
        k = int(np.argmin(np.linalg.norm(states - p, axis=1)))
        assert np.linalg.norm(states[k] - p) < 0.05  # degE7 / mm rounding, 6-digit csv
        gt = truth.position_at(t_states[k])
        adsb_err.append(float(np.linalg.norm(p - gt)))
        cosang = np.dot(p, gt) / np.linalg.norm(p) / np.linalg.norm(gt)
        adsb_dir_err.append(math.degrees(math.acos(min(1.0, cosang))))
    assert max(adsb_err) <= track_err + 0.05, (max(adsb_err), track_err)
    assert max(adsb_dir_err) < 1.0

    # 3. the gimbal: control taken from the manager (1/1), then pitch/yaw at the truth
    cfgs = [m for _, m in peer.of_type("COMMAND_LONG")
            if m.command == mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE]
    assert cfgs and (cfgs[0].target_system, cfgs[0].target_component) == (1, 1)
    assert cfgs[0].param1 == 200 and cfgs[0].param2 == 191
    pys = peer.of_type("GIMBAL_MANAGER_SET_PITCHYAW")
    assert len(pys) >= 10, len(pys)
    gim_err = []
    for t_rx, m in pys:
        t_look = t_rx.seconds_since(utc0) + LATENCY_S  # stream time the camera looks at
        lat, lon, alt = enu_to_geodetic(truth.position_at(t_look), site)
        want = pitch_yaw_to(cam, float(lat), float(lon), float(alt))
        dyaw = (math.degrees(m.yaw) - want.yaw_deg + 180.0) % 360.0 - 180.0
        gim_err.append(max(abs(math.degrees(m.pitch) - want.pitch_deg), abs(dyaw)))
    assert max(gim_err) < 3.0, max(gim_err)

    # 4. counters in the final JSON line
    mav = final["cues"]["mavlink"]
    assert mav["sent_by_type"]["ADSB_VEHICLE"] == len(adsb)
    assert mav["sent_by_type"]["GIMBAL_MANAGER_SET_PITCHYAW"] == len(pys)
    assert mav["gimbal_refusals"] == 0 and mav["signing_rejected"] == 0

    # 5. the replay's tlog: the same ADSB_VEHICLE fields, message for message
    def fields(path: Path) -> list[tuple[Any, ...]]:
        return [(m.ICAO_address, m.lat, m.lon, m.altitude, m.heading, m.hor_velocity,
                 m.ver_velocity, m.callsign, m.emitter_type, m.flags, m.squawk)
                for _, m in read_tlog(path, types=["ADSB_VEHICLE"])]

    live_f, rep_f = fields(live_tlog), fields(replay.out_dir / "cues.tlog")
    assert len(live_f) == len(adsb)
    assert live_f == rep_f[:len(live_f)] and len(rep_f) - len(live_f) <= 5
    rep_tslc = [m.tslc for _, m in read_tlog(replay.out_dir / "cues.tlog",
                                             types=["ADSB_VEHICLE"])]
    assert max(rep_tslc) <= 1
    print(f"\nlive e2e: {len(adsb)} ADSB_VEHICLE, tslc {sorted(set(tslc))}, "
          f"ADSB error vs truth median {np.median(adsb_err):.2f} max {max(adsb_err):.2f} m "
          f"(track's max error {track_err:.2f} m), direction max {max(adsb_dir_err):.2f} deg; "
          f"{len(pys)} pitch/yaw, max angular error {max(gim_err):.2f} deg; replay: "
          f"{len(rep_f)} ADSB_VEHICLE, the first {len(live_f)} equal; "
          f"{time.monotonic() - t_start:.1f} s")
