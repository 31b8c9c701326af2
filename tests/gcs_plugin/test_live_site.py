"""A live site of three placed arrays, fused: three edge processes + one fusion process, one
`--role all` process, and `cuas replay SITE` (replay_site) give the same fused track.

Real parts: `cuas sim --layout triangle-3` writes the site session; `cuas run` processes on
loopback zenoh (the fusion node is the router the edges and the mic nodes connect to, as in
the three-machine deployment of docs/site.md); the mic nodes are MicNodePublishers in this
process, one per array on one session, playing the three sessions chunk by chunk on one
schedule and stamping each chunk with one shared UTC origin (plus that array's recorded clock
offset): the arrays' sample 0 is one instant, as in the simulation (three `cuas publish`
processes would each stamp its own start instant, tens of ms apart). A subscriber on
`cuas/<site>/tracks/**` collects the fused tracks.

What "the same" means, and why it is not exactly zero (docs/site.md, "Measured"): the
pipelines are deterministic and run the same steps live as in a replay, the reports carry
every float exactly, and SiteFusion applies a scan's measurements in (UTC, array) order
whatever their arrival order; a difference can come only from a measurement that reached the
fusion after its scan was released (more than [fusion] lag_s behind the newest array,
counted `late_dropped`) or a step the live run never ran (the last one, before the stop).
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
import zenoh
from cli_helpers import cuas_cmd, cuas_env

from adapters.clock import Utc
from adapters.session import read_session
from adapters.site_session import read_site_session, site_array_dir
from adapters.types import AudioChunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_keys import tracks_key
from adapters.zenoh_publisher import MicNodePublisher
from gcs_plugin.app.config import load_config
from gcs_plugin.types import TrackStatus
from sim_harness.eval.site_replay import replay_site

REPO = Path(__file__).resolve().parents[2]
POLICY = "fixed:0.5"
DURATION_S = 6.0
LAG_S = 1.0  # generous on a loaded 2-core CI machine: 5 processes share it
CHUNK = 960


def _sim(out: Path, *extra: str) -> Path:
    r = subprocess.run(cuas_cmd("sim", "--layout", "triangle-3", "--duration", str(DURATION_S),
                            "--out", str(out), *extra), cwd=REPO, env=cuas_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def sites(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("live_site")
    return {"plain": _sim(base / "tri"),
            "offset": _sim(base / "tri_b20", "--clock-offset", "b=0.020")}


def _site_toml(site_dir: Path, out: Path, endpoint: str) -> Path:
    """site.toml of the site session: every array placed (east/north/up, yaw), fusion on."""
    ss = read_site_session(site_dir, load_audio=False)
    arrays = []
    for p in ss.placements:
        s = read_session(site_array_dir(site_dir, p.array_id), load_audio=False)
        arrays.append({"id": p.array_id, "mic_positions": s.geometry.mic_positions.tolist(),
                       "fs": s.fs, "full_scale_pa": s.full_scale_pa,
                       "sample_format": s.sample_format, "east_m": p.east_m,
                       "north_m": p.north_m, "up_m": p.up_m, "yaw_deg": p.yaw_deg})
    doc = {"site": {"name": "tri", "lat": ss.site.lat, "lon": ss.site.lon,
                    "alt_amsl": ss.site.alt_amsl},
           "zenoh": {"mode": "peer", "listen": [endpoint], "connect": [],
                     "multicast_scouting": False},
           "arrays": arrays,
           "models": {"localizer": "classical", "policy": POLICY},
           "fusion": {"lag_s": LAG_S}}
    out.write_text(tomli_w.dumps(doc))
    return out


class _Proc:
    """A `cuas run` process whose stderr is drained on a thread."""

    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen(cuas_cmd("run", *args), cwd=REPO, env=cuas_env(),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._th = threading.Thread(target=self._drain, daemon=True)
        self._th.start()

    def _drain(self) -> None:
        assert self.p.stderr is not None
        for line in iter(self.p.stderr.readline, ""):
            self.lines.append(line)
            if "event=ready" in line or "event=worker_ready" in line:
                self._ready.set()

    def wait_ready(self, timeout_s: float) -> None:
        assert self._ready.wait(timeout_s), "".join(self.lines[-20:])

    def stop(self) -> dict[str, Any]:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            out, _ = self.p.communicate(timeout=60)
        finally:
            if self.p.poll() is None:
                self.p.kill()
                self.p.wait(10)
        self._th.join(5)
        assert self.p.returncode == 0, "".join(self.lines[-30:])
        return json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(10)


def play_site(site_dir: Path, site: str, endpoint: str) -> None:
    """Every array of the site session as a mic node, on one schedule and one UTC origin
    (each array's stamps shifted by its recorded clock offset)."""
    ss = read_site_session(site_dir)
    session = open_session(ZenohSettings(mode="client", connect=(endpoint,)))
    pubs = []
    try:
        for p in ss.placements:
            s = ss.arrays[p.array_id]
            g = s.geometry
            pubs.append((MicNodePublisher(session, site, type(g)(g.mic_positions, s.fs,
                                                                  p.array_id),
                                          sample_format=s.sample_format,
                                          extra_info={"site": site}, simulated=s.simulated),
                         s, int(round(ss.clock_offset_s(p.array_id) * 1e9))))
        time.sleep(1.0)  # let the subscriptions reach this session
        n = min(s.audio.shape[1] for _, s, _ in pubs)
        fs = pubs[0][1].fs
        utc0 = time.time_ns()
        t0 = time.monotonic()
        for start in range(0, n, CHUNK):
            stop = min(start + CHUNK, n)
            wait = t0 + stop / fs - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            for pub, s, off_ns in pubs:
                pub.publish_chunk(AudioChunk(pub.geometry.array_id, start // CHUNK, start,
                                             utc0 + off_ns + round(start / fs * 1e9), fs,
                                             s.audio[:, start:stop]))
        time.sleep(0.2)
    finally:
        for pub, _, _ in pubs:
            pub.close()
        session.close()


class FusedListener:
    """Collects the fused track messages of a site (client of `endpoint`)."""

    def __init__(self, site: str, endpoint: str) -> None:
        self.session = open_session(ZenohSettings(mode="client", connect=(endpoint,)))
        self.msgs: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(tracks_key(site, "**"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        m = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.msgs.append(m)

    def close(self) -> list[dict[str, Any]]:
        self._sub.undeclare()
        self.session.close()
        return self.msgs


def _confirmed(msgs: list[dict[str, Any]], utc0: Utc | None = None
               ) -> dict[int, list[np.ndarray]]:
    """scan (round(t / 0.1)) -> confirmed fused positions; t from the site's sample 0."""
    out: dict[int, list[np.ndarray]] = {}
    for m in msgs:
        assert m["array"] == "fused", m["key"]
        if m["status"] != TrackStatus.CONFIRMED.value:
            continue
        t = m["t"] if utc0 is None else Utc(m["utc_ns"]).seconds_since(utc0)
        out.setdefault(int(round(t / 0.1)), []).append(np.asarray(m["x"][:3]))
    return out


_REPLAYED: dict[Path, dict[int, list[np.ndarray]]] = {}


def _replayed(site_dir: Path, cfg_path: Path, tmp: Path) -> dict[int, list[np.ndarray]]:
    """The confirmed fused positions of `cuas replay SITE` (replay_site) with the site.toml's
    [fusion] options, the options `cuas run` fuses with; once per site session."""
    if site_dir not in _REPLAYED:
        _REPLAYED[site_dir] = _replay_fused(site_dir, cfg_path, tmp)
    return _REPLAYED[site_dir]


def _replay_fused(site_dir: Path, cfg_path: Path, tmp: Path) -> dict[int, list[np.ndarray]]:
    cfg = load_config(cfg_path)
    ss = read_site_session(site_dir, load_audio=False)
    res = replay_site(site_dir, POLICY, cfg.models.localizer, out_dir=tmp,
                      options=cfg.fusion.options())
    out: dict[int, list[np.ndarray]] = {}
    for fs in res.scans:
        for tr in fs.scan.tracks:
            if tr.status == TrackStatus.CONFIRMED:
                out.setdefault(int(round(fs.scan.utc.seconds_since(ss.utc_start) / 0.1)),
                               []).append(tr.x[:3])
    return out


def _max_diff(a: dict[int, list[np.ndarray]], b: dict[int, list[np.ndarray]]
              ) -> tuple[float, int, int]:
    """(max distance of a confirmed position of `a` to the nearest of `b` on the scans both
    have, common scans, scans confirmed in only one of them)."""
    common = sorted(set(a) & set(b))
    d = [min(float(np.linalg.norm(p - q)) for q in b[k]) for k in common for p in a[k]]
    return (max(d) if d else float("nan")), len(common), len(set(a) ^ set(b))


def _run_split(site_dir: Path, tmp: Path) -> tuple[dict[str, Any], list[dict[str, Any]],
                                                   list[dict[str, Any]]]:
    """Three `--role edge --arrays X` processes and one `--role fusion` router."""
    endpoint = free_loopback_endpoint()
    cfg = _site_toml(site_dir, tmp / "site.toml", endpoint)
    fusion = _Proc("--config", str(cfg), "--role", "fusion", "--zenoh-mode", "router")
    edges: list[_Proc] = []
    listener = None
    try:
        fusion.wait_ready(60)
        for aid in ("a", "b", "c"):
            edges.append(_Proc("--config", str(cfg), "--role", "edge", "--arrays", aid,
                               "--zenoh-mode", "client", "--no-listen", "--connect", endpoint))
        for e in edges:
            e.wait_ready(60)
        listener = FusedListener("tri", endpoint)
        play_site(site_dir, "tri", endpoint)
        time.sleep(1.5)
        edge_final = [e.stop() for e in edges]
        time.sleep(0.5)
        final = fusion.stop()
        time.sleep(0.3)
        msgs = listener.close()
        listener = None
    finally:
        for e in edges:
            e.kill()
        fusion.kill()
        if listener is not None:
            listener.close()
    return final, edge_final, msgs


def _run_all(site_dir: Path, tmp: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    endpoint = free_loopback_endpoint()
    cfg = _site_toml(site_dir, tmp / "site_all.toml", endpoint)
    proc = _Proc("--config", str(cfg))
    listener = None
    try:
        proc.wait_ready(60)
        listener = FusedListener("tri", endpoint)
        play_site(site_dir, "tri", endpoint)
        time.sleep(1.5)
        final = proc.stop()
        time.sleep(0.3)
        msgs = listener.close()
        listener = None
    finally:
        proc.kill()
        if listener is not None:
            listener.close()
    return final, msgs


def test_edges_and_fusion_match_role_all_and_the_replay(sites: dict[str, Path],
                                                        tmp_path: Path) -> None:
    t_start = time.monotonic()
    site_dir = sites["plain"]
    split, edge_final, split_msgs = _run_split(site_dir, tmp_path)
    alone, all_msgs = _run_all(site_dir, tmp_path)
    replay = _replayed(site_dir, tmp_path / "site.toml", tmp_path / "replay")

    f = split["fusion"]
    assert split["role"] == "fusion" and alone["role"] == "all"
    assert f["arrays"] == ["a", "b", "c"] and f["unknown_array"] == 0
    assert sum(f["rejected"].values()) == 0
    sent = sum(e["fusion"]["reports_sent"] for e in edge_final)
    assert f["measurements_in"] + f["ticks_in"] == sent == f["received"] > 150
    assert all(e["cues"] == {} for e in edge_final)  # an edge has no cue sinks
    assert f["tracks"] >= 1 and f["confirmed_tracks"] >= 1
    assert alone["fusion"]["confirmed_tracks"] >= 1

    s_conf, a_conf = _confirmed(split_msgs), _confirmed(all_msgs)
    assert len(s_conf) > 30 and len(a_conf) > 30, (len(s_conf), len(a_conf))
    d_sa, n_sa, only_sa = _max_diff(s_conf, a_conf)
    d_sr, n_sr, only_sr = _max_diff(s_conf, replay)
    d_ar, n_ar, only_ar = _max_diff(a_conf, replay)
    print(f"\nlive site: split vs all max {d_sa:.2e} m over {n_sa} scans ({only_sa} in one "
          f"only); split vs replay {d_sr:.2e} m over {n_sr} ({only_sr}); all vs replay "
          f"{d_ar:.2e} m over {n_ar} ({only_ar}); late_dropped split "
          f"{f['late_dropped']} all {alone['fusion']['late_dropped']}; measurements "
          f"{f['measurements_in']} ticks {f['ticks_in']}; {time.monotonic() - t_start:.1f} s")
    # with nothing late, the fused tracks are the same to the wire's 1e-6 m csv rounding or
    # better; a late measurement (counted) may move a scan by centimetres
    tol = 1e-6 if f["late_dropped"] == 0 and alone["fusion"]["late_dropped"] == 0 else 0.5
    assert d_sa <= tol and d_sr <= tol and d_ar <= tol, (d_sa, d_sr, d_ar)
    assert n_sr >= 0.9 * len(replay) - 3


def test_a_20ms_clock_offset_on_one_array_moves_the_fused_track(sites: dict[str, Path],
                                                                tmp_path: Path) -> None:
    """The offset site through the same replayed path: its effect on the fused E (printed,
    docs/site.md); live it is the same path, with array b's stamps 20 ms late."""
    ss = read_site_session(sites["plain"], load_audio=False)
    assert ss.truth is not None
    errs, confs = {}, {}
    for name in ("plain", "offset"):
        cfg = _site_toml(sites[name], tmp_path / f"{name}.toml", free_loopback_endpoint())
        conf = _replayed(sites[name], cfg, tmp_path / name)
        confs[name] = conf
        e = [float(np.linalg.norm(p - ss.truth.position_at(k * 0.1)))
             for k, ps in conf.items() for p in ps]
        assert e, name
        errs[name] = (float(np.mean(e)), float(np.percentile(e, 95)), len(e))
    moved, n_common, _ = _max_diff(confs["offset"], confs["plain"])
    shifts = [min(float(np.linalg.norm(p - q)) for q in confs["plain"][k])
              for k in sorted(set(confs["offset"]) & set(confs["plain"]))
              for p in confs["offset"][k]]
    print(f"\nclock offset: fused E {errs['plain'][0]:.3f} m (P95 {errs['plain'][1]:.3f}, "
          f"{errs['plain'][2]} scans) without, {errs['offset'][0]:.3f} m (P95 "
          f"{errs['offset'][1]:.3f}, {errs['offset'][2]}) with b 20 ms off; the fused "
          f"position moved by median {np.median(shifts):.3f} m, max {moved:.3f} m over "
          f"{n_common} scans")
    assert moved > 0  # the offset reaches the fusion
    assert tomllib.loads((sites["offset"] / "meta.toml").read_text())["arrays"][1][
        "clock_offset_s"] == 0.020


def test_fusion_subscriber_refuses_and_counts_unknown_arrays_and_bad_reports(
        sites: dict[str, Path], tmp_path: Path) -> None:
    from adapters.zenoh_keys import measurements_key
    from gcs_plugin.app.site_live import FusionNode, FusionSubscriber, NoCueSink
    from gcs_plugin.loop.measurement_wire import StepReport, encode_report

    endpoint = free_loopback_endpoint()
    cfg = load_config(_site_toml(sites["plain"], tmp_path / "site.toml", endpoint))
    listen = open_session(ZenohSettings(mode="peer", listen=(endpoint,)))
    talk = open_session(ZenohSettings(mode="peer", connect=(endpoint,)))
    try:
        node = FusionNode(cfg, NoCueSink())
        sub = FusionSubscriber(listen, "tri", node)
        time.sleep(0.5)
        tick = encode_report(StepReport("a", 0.1, Utc.parse("2025-01-01T00:00:00.1Z")))
        puts = [("a", tick), ("zz", tick), ("b", b"{not json"), ("b", tick),
                ("c", b'{"v": 9, "kind": "tick"}'), ("c", b"NaN")]
        for aid, payload in puts:
            talk.put(measurements_key("tri", aid), payload)
        t_end = time.monotonic() + 5
        while sub.stats()["received"] < len(puts) and time.monotonic() < t_end:
            time.sleep(0.05)
        st = sub.stats()
        sub.close()
    finally:
        talk.close()
        listen.close()
    assert st["received"] == 6 and st["unknown_array"] == 1
    assert st["unknown_array_ids"] == ["zz"]
    assert st["rejected"]["json"] == 2 and st["rejected"]["value"] == 1  # a's report on b
    assert st["rejected"]["version"] == 1
    assert node.stats()["ticks_in"] == 1
