"""A live site hearing two drones: `cuas run --role all` sends one ADSB_VEHICLE target per
fused track, two drones giving two targets with distinct ICAO addresses and callsigns.

Real parts: `cuas sim --layout triangle-3 --scenario` writes a two-drone site session (the
Avata flight and the M300 flight turned 20 deg, the pair benchmarks' drones); the three
arrays are played as mic nodes on loopback zenoh (test_live_site.play_site: one schedule,
one UTC origin); `cuas run` fuses them with [models] sources = "multi" (each array's
further bearings reach the fusion as bearing-only measurements); its MAVLink goes to a
UDP socket parsed by pymavlink. The edge -> fusion path that carries the further bearings
is also checked in process: EdgeReporter's reports hold every measurement of the step and
FusionNode pushes them all.
"""

from __future__ import annotations

import subprocess
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pymap3d
import pytest
import tomli_w
from cli_helpers import cuas_cmd, cuas_env
from mavlink_helpers import UdpPeer
from test_live_site import _Proc, _site_toml, play_site

from adapters.clock import Utc
from adapters.placement import ArrayPlacement
from adapters.site_session import read_site_session
from adapters.zenoh_config import free_loopback_endpoint
from gcs_plugin.app.config import load_config
from gcs_plugin.app.site_live import EdgeReporter, FusionNode, NoCueSink
from gcs_plugin.loop.measurement_wire import decode_report, encode_report
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.types import (
    AcousticState,
    Action,
    DirectionDetection,
    Estimate,
    Track,
    TrackStatus,
)

REPO = Path(__file__).resolve().parents[2]
DURATION_S = 8.0
ON_PATH_M = 2.5
"""A target is on a drone when its median distance to the drone's flown path is this or less
(the fused site E goal is 0.5 m; a track on the other drone is ~16 m away here)."""
SCENARIO = ('[[drones]]\nprofile = "avata"\ntrajectory = "mmaud:Avata"\nstart_s = 60.0\n'
            '[[drones]]\nprofile = "m300"\ntrajectory = "mmaud:M300"\nstart_s = 60.0\n'
            'rotate_deg = 20.0\n')


@pytest.fixture(scope="module")
def pair_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("live_pair")
    (base / "pair.toml").write_text(SCENARIO)
    out = base / "tri"
    r = subprocess.run(cuas_cmd("sim", "--layout", "triangle-3", "--scenario",
                                str(base / "pair.toml"), "--duration", str(DURATION_S),
                                "--out", str(out)), cwd=REPO, env=cuas_env(),
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def _pair_toml(site_dir: Path, tmp: Path, endpoint: str, mav_port: int) -> Path:
    path = _site_toml(site_dir, tmp / "site.toml", endpoint)
    doc = tomllib.loads(path.read_text())
    doc["models"]["sources"] = "multi"
    doc["mavlink"] = {"url": f"udpout:127.0.0.1:{mav_port}", "adsb_rate_hz": 5.0}
    path.write_text(tomli_w.dumps(doc))
    return path


def test_two_drones_give_two_adsb_targets_with_distinct_icao_and_callsigns(
        pair_site: Path, tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    peer = UdpPeer()
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            peer.poll()
            time.sleep(0.01)

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    proc = _Proc("--config", str(_pair_toml(pair_site, tmp_path, endpoint, peer.port)))
    try:
        proc.wait_ready(60)
        play_site(pair_site, "tri", endpoint)
        time.sleep(1.5)
        final = proc.stop()
    finally:
        proc.kill()
        stop.set()
        th.join(2)
        peer.poll()
        peer.close()
    adsb = peer.of_type("ADSB_VEHICLE")
    targets = {(m.ICAO_address, m.callsign) for m in adsb}
    f = final["fusion"]
    print(f"\nlive pair: {len(adsb)} ADSB_VEHICLE, targets {sorted(targets)}; fusion "
          f"measurements {f['measurements_in']} (+{f['extra_measurements_in']} further "
          f"bearings), tracks {f['tracks']}, confirmed {f['confirmed_tracks']}")
    assert f["extra_measurements_in"] > 0  # the further bearings reached the fusion
    # where each target is: the median over its messages of the distance to each drone's
    # flown path (site frame); each drone must have a target of its own on it
    site = read_site_session(pair_site, load_audio=False)
    assert site.truth is not None
    paths = [site.truth.for_drone(i).pos for i in (0, 1)]
    dist: dict[int, list[float]] = {}
    for icao in sorted({m.ICAO_address for m in adsb}):
        enu = np.array([pymap3d.geodetic2enu(m.lat / 1e7, m.lon / 1e7, m.altitude / 1e3,
                                             site.site.lat, site.site.lon, site.site.alt_amsl)
                        for m in adsb if m.ICAO_address == icao])
        dist[icao] = [float(np.median(np.min(np.linalg.norm(
            enu[:, None, :] - p[None, :, :], axis=-1), axis=1))) for p in paths]
    print("median distance of each target to drone 0's / drone 1's path, m: "
          + ", ".join(f"{icao:06X} {d[0]:.1f} / {d[1]:.1f}" for icao, d in dist.items()))
    icaos = {icao for icao, _ in targets}
    callsigns = {cs for _, cs in targets}
    assert len(icaos) >= 2 and len(callsigns) >= 2, targets
    on = [{icao for icao, d in dist.items() if d[i] <= ON_PATH_M} for i in (0, 1)]
    assert on[0] and on[1] and on[0] != on[1], f"targets per drone {on}: {dist}"
    assert len(targets) == len(icaos) == len(callsigns)  # one callsign per address


def _step(sources: tuple[DirectionDetection, ...]) -> StepResult:
    t = 1.0
    u0 = Utc(1_750_000_000_000_000_000)
    est = Estimate(t_k=t, W=0.5, alpha=1.0, p=np.array([3.0, 8.0, 6.0]), t_out=t + 0.3,
                   L_i=0.05)
    tr = Track(track_id=0, t=t, x=np.full(6, np.nan), P=np.full((6, 6), np.nan),
               xi=float("nan"), xi_bar=0.5, status=TrackStatus.NONE, utc=u0 + t)
    st = AcousticState(20.0, 0.5, 0.9, 0.5)
    return StepResult(t_k=t, cues=st, state=st,  # type: ignore[arg-type]
                      action=Action(W=0.5, alpha=1.0), estimate=est, track=tr,
                      localized=True, gap=False, utc_k=u0 + t, utc_out=u0 + t + 0.3,
                      sources=sources)


def test_the_edge_reports_every_bearing_of_a_step_and_the_fusion_takes_them_all(
        pair_site: Path, tmp_path: Path) -> None:
    cfg = load_config(_pair_toml(pair_site, tmp_path, free_loopback_endpoint(), 14550))
    node = FusionNode(cfg, NoCueSink())
    rep = EdgeReporter(None, cfg, node)
    u1 = np.array([-0.6, 0.8, 0.0])
    u0 = np.array([3.0, 8.0, 6.0]) / np.linalg.norm([3.0, 8.0, 6.0])  # the localizer's
    step = _step((DirectionDetection(u=u0, sigma_u_rad=0.01, score=30.0),
                  DirectionDetection(u=u1, sigma_u_rad=0.03, score=12.0)))
    report = rep.report("b", step)
    assert len(report.measurements) == 2 and report.extra[0].source_index == 1
    # the further bearing is in the site frame: array b's yaw applied
    pl: ArrayPlacement = cfg.array("b").placement
    np.testing.assert_allclose(report.extra[0].u, pl.dir_to_site(u1), atol=1e-12)
    back = decode_report(encode_report(report), "b").extra
    assert len(back) == 1 and back[0].source_index == 1
    np.testing.assert_allclose(back[0].u, report.extra[0].u, atol=1e-9)
    rep.publish("b", step)
    assert node.counters["measurements_in"] == 1
    assert node.counters["extra_measurements_in"] == 1
    plain = rep.report("b", _step(()))
    assert plain.extra == () and len(plain.measurements) == 1
