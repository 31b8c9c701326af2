"""`cuas publish` -> `cuas record` round trip over zenoh on loopback; gaps zero-filled."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import tomli_w

from adapters.clock import Utc
from adapters.session import Session, Site, read_meta, read_session, write_session
from adapters.types import ArrayGeometry, AudioChunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_publisher import MicNodePublisher
from gcs_plugin.app.cli_record import record
from gcs_plugin.app.config import EXAMPLE_TOML, load_config

REPO = Path(__file__).resolve().parents[2]
FS = 48000
POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


def _site_toml(tmp: Path, endpoint: str, with_geometry: bool) -> Path:
    doc = tomllib.loads(EXAMPLE_TOML)
    doc.pop("mavlink")
    doc["zenoh"]["listen"] = [endpoint]
    if not with_geometry:
        del doc["arrays"][0]["preset"]
    p = tmp / "site.toml"
    p.write_text(tomli_w.dumps(doc))
    return p


def _session(tmp: Path, seconds: float) -> Path:
    rng = np.random.default_rng(5)
    audio = (rng.integers(-30000, 30000, size=(4, int(seconds * FS))) / 32768).astype(np.float32)
    s = Session(geometry=ArrayGeometry(POS, FS, "rig1"), audio=audio, sample_format="int16",
                full_scale_pa=20.0, site=Site("lab", 47.0, 8.0, 400.0), scene={"name": "t"})
    return write_session(s, tmp / "published")


def _start_recorder(cfg_path: Path, out: Path, listen: str) -> tuple[threading.Thread, dict,
                                                                     threading.Event]:
    cfg = load_config(cfg_path)
    stop = threading.Event()
    ready = threading.Event()
    result: dict = {}

    def go() -> None:
        result.update(record(cfg, out, stop, zenoh=ZenohSettings(listen=(listen,)), ready=ready))

    th = threading.Thread(target=go, daemon=True)
    th.start()
    assert ready.wait(10)
    return th, result, stop


def test_publish_record_round_trip_int16_sample_for_sample(tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    cfg_path = _site_toml(tmp_path, ep, with_geometry=False)  # geometry comes from `info`
    sdir = _session(tmp_path, 1.5)
    th, result, stop = _start_recorder(cfg_path, tmp_path / "rec", ep)
    proc = subprocess.run(
        [sys.executable, "-m", "cuas.cli", "publish", str(sdir), "--config", str(cfg_path),
         "--speed", "4", "--no-progress"],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert '"chunks": 75' in proc.stdout
    time.sleep(0.5)
    stop.set()
    th.join(10)
    assert result["sessions"][0]["frames"] == int(1.5 * FS)
    c = result["counters"]["rig1"]
    assert c["received"] == 75 and c["gaps"] == 0 and c["rejected_total"] == 0
    rec = read_session(tmp_path / "rec" / "rig1")
    pub = read_session(sdir)
    assert rec.sample_format == "int16"
    np.testing.assert_array_equal(rec.audio, pub.audio)
    np.testing.assert_array_equal(rec.geometry.mic_positions, POS)
    meta = read_meta(tmp_path / "rec" / "rig1")
    assert meta["recording"]["gaps"] == [] and meta["recording"]["first_sample"] == 0
    assert meta["array"]["fs"] == FS and meta["site"]["name"] == "lab"
    # the recorded session's sample 0 is on UTC: the first chunk's capture time
    assert rec.utc_start is not None  # RFC 3339 in meta.toml: read back to the microsecond
    assert abs(rec.utc_start.seconds_since(Utc(int(meta["recording"]["capture_time_ns"])))) \
        < 1e-6
    assert abs(Utc.now().seconds_since(rec.utc0)) < 120.0


def test_gaps_zero_filled_and_listed_restart_new_session(tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    cfg_path = _site_toml(tmp_path, ep, with_geometry=True)
    th, result, stop = _start_recorder(cfg_path, tmp_path / "rec", ep)
    sess = open_session(ZenohSettings(connect=(ep,)))
    g = ArrayGeometry(POS, FS, "rig1")
    pub = MicNodePublisher(sess, "lab", g)
    time.sleep(0.5)
    blocks = {i: np.full((4, 960), (i + 1) / 1024, dtype=np.float32) for i in range(20)}
    for i in [0, 1, 2, 5, 6]:  # chunks 3 and 4 lost
        pub.publish_chunk(AudioChunk("rig1", i, 10_000 + i * 960, 7, FS, blocks[i]))
    for i in [0, 1]:  # the node restarted: a new stream, a new session
        pub.publish_chunk(AudioChunk("rig1", i, i * 960, 99, FS, blocks[10 + i]))
    time.sleep(1.0)
    stop.set()
    th.join(10)
    pub.close()
    sess.close()
    assert [s["frames"] for s in result["sessions"]] == [7 * 960, 2 * 960]
    first = read_session(tmp_path / "rec" / "rig1")
    meta = read_meta(tmp_path / "rec" / "rig1")
    assert meta["recording"]["gaps"] == [[3 * 960, 5 * 960]]
    assert meta["recording"]["first_sample"] == 10_000
    np.testing.assert_array_equal(first.audio[:, 3 * 960:5 * 960], 0.0)
    np.testing.assert_array_equal(first.audio[:, 5 * 960:6 * 960], blocks[5])
    second = read_session(tmp_path / "rec" / "rig1.2")
    np.testing.assert_array_equal(second.audio[:, :960], blocks[10])
    assert result["counters"]["rig1"]["restarts"] == 1


def test_cli_record_and_run_smoke(tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    cfg_path = _site_toml(tmp_path, ep, with_geometry=True)
    rec = subprocess.run(
        [sys.executable, "-m", "cuas.cli", "record", "--config", str(cfg_path), "--out",
         str(tmp_path / "rec"), "--duration", "0.5", "--no-progress"],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    assert rec.returncode == 0, rec.stderr
    line = json.loads(rec.stdout.strip().splitlines()[-1])
    assert line["sessions"] == [] and line["counters"]["rig1"]["received"] == 0
    run = subprocess.run(
        [sys.executable, "-m", "cuas.cli", "run", "--config", str(cfg_path),
         "--duration", "0.5"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["event"] == "stopped" and out["reason"] == "duration"
    assert out["arrays"]["rig1"]["steps"] == 0 and "latency_ms" in out["totals"]
    assert "event=ready" in run.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "cuas.cli", "run", "--config", str(tmp_path / "no.toml")],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "config file not found" in bad.stderr
