"""The runners' status topic: the spectrogram columns, the message, and a real zenoh subscriber
seeing it while `cuas run` runs a published simulated session (processes on loopback)."""

from __future__ import annotations

import base64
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
from cli_helpers import cuas_cmd, cuas_env

from adapters.session import write_session
from adapters.types import AudioChunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_keys import status_key
from gcs_plugin.app.config import parse_config
from gcs_plugin.app.status import MAX_STATUS_BYTES, ArrayStatus, spectrogram_columns
from gcs_plugin.loop.latency_stats import LatencyHistogram
from sim_harness.eval.e2e import SITE, write_site_toml
from sim_harness.world.simulate import SimConfig, simulate_session

REPO = Path(__file__).resolve().parents[2]


def test_spectrogram_tone_lands_in_its_band_and_level_is_dbfs() -> None:
    fs = 48000
    t = np.arange(int(0.5 * fs)) / fs
    x = 0.1 * np.sin(2 * np.pi * 1000.0 * t)
    q, f_lo, f_hi = spectrogram_columns(x, fs, 48)
    assert q.shape == (5, 48) and q.dtype == np.uint8
    edges = np.geomspace(f_lo, f_hi, 49)
    band = int(np.searchsorted(edges, 1000.0)) - 1
    assert np.all(np.argmax(q, axis=1) == band)
    # a sine of amplitude 0.1 has -23 dBFS of power in its band: 255 * (1 - 23/120) ~ 206
    assert abs(int(q[0, band]) - 206) <= 3

    st = ArrayStatus("rig1", bands=48)
    for k in range(10):  # 1 s in 0.1 s chunks: the status keeps the last 0.5 s
        chunk = np.tile(x[:4800], (4, 1)).astype(np.float32) * (1.0 if k < 5 else 0.01)
        st.on_chunk(AudioChunk("rig1", k, k * 4800, 0, fs, chunk))
    h = LatencyHistogram()
    h.add(0.004)
    msg = st.message("lab", {"delivered": 10, "gaps": 1, "queue_dropped": 2, "steps": 3}, h)
    assert abs(msg["level_dbfs"] - (-63.0)) < 0.2  # 0.001 amplitude sine: -63 dBFS RMS
    assert msg["counters"]["chunks_in"] == 10 and msg["counters"]["chunks_lost"] == 3
    assert msg["counters"]["steps"] == 3 and msg["step"] is None
    assert msg["latency_ms"]["p50"] is not None
    cols = np.frombuffer(base64.b64decode(msg["spec"]["data"]), np.uint8).reshape(5, 48)
    assert np.all(np.argmax(cols, axis=1) == band)
    assert len(json.dumps(msg, separators=(",", ":"))) < MAX_STATUS_BYTES
    assert st.message("lab", {}, None)["seq"] == 1


def test_status_config_table_and_its_errors() -> None:
    base = {"site": {"name": "lab", "lat": 47.0, "lon": 8.0, "alt_amsl": 400.0},
            "arrays": [{"id": "rig1", "preset": "mmaud-rig"}]}
    cfg = parse_config(base)
    assert cfg.status.enabled and cfg.status.rate_hz == 1.0 and cfg.status.bands == 48
    assert cfg.view.listen == "127.0.0.1:8080" and not cfg.view.allow_remote
    cfg = parse_config(base | {"status": {"enabled": False, "rate_hz": 2.0, "bands": 32},
                               "view": {"listen": "0.0.0.0:9000", "allow_remote": True}})
    assert not cfg.status.enabled and cfg.status.rate_hz == 2.0 and cfg.status.bands == 32
    assert cfg.view.listen == "0.0.0.0:9000" and cfg.view.allow_remote
    with pytest.raises(ValueError, match=r"\[status\]\.rate_hz"):
        parse_config(base | {"status": {"rate_hz": 50.0}})
    with pytest.raises(ValueError, match=r"\[status\]\.bands"):
        parse_config(base | {"status": {"bands": 4}})
    with pytest.raises(ValueError, match=r"\[view\]\.listen"):
        parse_config(base | {"view": {"listen": "localhost"}})
    with pytest.raises(ValueError, match=r"\[view\].*colour"):
        parse_config(base | {"view": {"colour": "red"}})


def test_a_zenoh_subscriber_sees_the_status_during_cuas_run(tmp_path: Path) -> None:
    session = write_session(simulate_session(SimConfig(
        scene="anechoic", trajectory="synthetic:hover", duration_s=4.0, seed=5,
        array_id="rig1")), tmp_path / "hover")
    endpoint = free_loopback_endpoint()
    cfg = write_site_toml(session, tmp_path / "site.toml", endpoint)
    doc = tomllib.loads(cfg.read_text())
    doc["status"] = {"rate_hz": 4.0}
    cfg.write_text(tomli_w.dumps(doc))
    runner = subprocess.Popen(cuas_cmd("run", "--config", str(cfg)), cwd=REPO, env=cuas_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got: list[dict[str, Any]] = []
    lock = threading.Lock()
    sub_session = None
    try:
        log: list[str] = []
        assert runner.stderr is not None
        while not any("ready" in ln for ln in log):
            line = runner.stderr.readline()
            assert line, "".join(log[-20:])
            log.append(line)
        threading.Thread(target=lambda: log.extend(iter(runner.stderr.readline, "")),
                         daemon=True).start()
        sub_session = open_session(ZenohSettings(mode="peer", connect=(endpoint,)))

        def on(sample: Any) -> None:
            with lock:
                got.append({"key": str(sample.key_expr)} | json.loads(
                    sample.payload.to_bytes()))

        sub = sub_session.declare_subscriber(status_key(SITE, "*"), on)
        pub = subprocess.run(cuas_cmd("publish", str(session), "--config", str(cfg),
                                  "--no-progress"), cwd=REPO, env=cuas_env(), capture_output=True,
                             text=True, timeout=60)
        assert pub.returncode == 0, pub.stderr[-2000:]
        time.sleep(1.0)
        sub.undeclare()
        runner.send_signal(signal.SIGTERM)
        runner.communicate(timeout=30)
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait(10)
        if sub_session is not None:
            sub_session.close()
    assert runner.returncode == 0
    with lock:
        msgs = list(got)
    assert len(msgs) >= 8, len(msgs)  # 4 Hz for the ~5 s of the session and after
    assert all(m["key"] == status_key(SITE, "rig1") and m["array"] == "rig1" for m in msgs)
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs)
    live = [m for m in msgs if m["step"] is not None and m["spec"] is not None]
    assert live, msgs[-1]
    last = live[-1]
    assert last["counters"]["chunks_in"] > 20 and last["counters"]["steps"] > 20
    assert last["counters"]["chunks_lost"] == 0
    assert last["step"]["W"] == pytest.approx(0.5) and last["step"]["status"] in (
        "tentative", "confirmed", "coasting")
    assert -80.0 < last["level_dbfs"] < 0.0 and last["latency_ms"]["p99"] > 0.0
    assert last["spec"]["cols"] == 5
    assert max(len(json.dumps(m, separators=(",", ":"))) for m in msgs) < MAX_STATUS_BYTES
    chunks = [m["counters"]["chunks_in"] for m in msgs]
    assert chunks == sorted(chunks) and chunks[-1] > chunks[0]
