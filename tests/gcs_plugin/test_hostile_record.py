"""Hostile recorder (issue 19 item 6), real zenoh peers and processes on loopback.

1. `cuas record` killed with SIGKILL while `cuas publish` plays a `cuas sim` session:
   the directory it leaves is a session (meta.toml written at open, WAV header and
   meta.toml refreshed every second) that `cuas replay` reads; its audio equals the
   published audio sample for sample up to the last refresh.
2. One chunk 59 s ahead: a new segment, no zeros written (the file does not grow by 59 s).
3. A second zenoh peer sending restarts (seq 0 at frame 0) on the owner's key while the
   owner streams: one directory (adapters.zenoh_source keeps the stream with its owner).
4. The owner's own restarts open at most `max_segments` directories; the rest is counted.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import tomli_w

from adapters.session import AUDIO_FILE, META_FILE, read_meta, read_session
from adapters.types import ArrayGeometry, AudioChunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_publisher import MicNodePublisher
from gcs_plugin.app.cli_record import record
from gcs_plugin.app.config import EXAMPLE_TOML, load_config

REPO = Path(__file__).resolve().parents[2]
CUAS = [sys.executable, "-m", "cuas.cli"]
FS = 48000
N = 960
POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


def _site_toml(tmp: Path, endpoint: str, with_geometry: bool = True) -> Path:
    doc = tomllib.loads(EXAMPLE_TOML)
    doc.pop("mavlink")
    doc["zenoh"]["listen"] = [endpoint]
    if not with_geometry:
        del doc["arrays"][0]["preset"]
    p = tmp / "site.toml"
    p.write_text(tomli_w.dumps(doc))
    return p


def _wait_for(pred, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _meta_frames(d: Path) -> int:
    try:
        return int(read_meta(d)["recording"]["frames"])
    except (ValueError, KeyError, OSError):
        return 0


def test_sigkilled_record_leaves_a_session_that_replays(tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    cfg = _site_toml(tmp_path, ep, with_geometry=False)
    sess = tmp_path / "sim"
    subprocess.run([*CUAS, "sim", "--duration", "6", "--seed", "2", "--out", str(sess)],
                   cwd=REPO, check=True, capture_output=True, timeout=120)
    out = tmp_path / "rec"
    err = open(tmp_path / "record.err", "w+")  # noqa: SIM115 - closed below
    rec = subprocess.Popen([*CUAS, "record", "--config", str(cfg), "--out", str(out),
                            "--no-progress"], cwd=REPO, stdout=subprocess.PIPE, stderr=err,
                           text=True)
    pub = None
    try:
        _wait_for(lambda: "event=ready" in (tmp_path / "record.err").read_text(), 30,
                  "cuas record ready")
        pub = subprocess.Popen([*CUAS, "publish", str(sess), "--config", str(cfg),
                                "--no-progress"], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        seg = out / "rig1"
        # meta.toml exists as soon as the segment opens, then follows the audio every second
        _wait_for(lambda: (seg / META_FILE).is_file(), 30, "meta.toml at the segment's open")
        _wait_for(lambda: _meta_frames(seg) >= 3 * FS, 30, "3 s recorded")
        time.sleep(0.5)  # kill between refreshes: frames written after the last one are lost
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait(10)
        if pub is not None:
            pub.wait(60)
        err.close()
    assert rec.returncode == -signal.SIGKILL
    meta = read_meta(seg)
    r = meta["recording"]
    assert r["complete"] is False and r["segment"] == 1 and r["reason"] == "start"
    frames = int(r["frames"])
    wav_frames = (os.path.getsize(seg / AUDIO_FILE) - 44) // (4 * 2)
    got = read_session(seg)
    published = read_session(sess)
    # the header declares at least what meta.toml says (header refreshed first), at most
    # what reached the file; the recorded frames are the published ones, sample for sample
    assert frames <= got.audio.shape[1] <= wav_frames
    assert got.audio.shape[1] - frames <= FS + N  # at most one refresh period apart
    first = int(r["first_sample"])
    np.testing.assert_array_equal(got.audio,
                                  published.audio[:, first:first + got.audio.shape[1]])
    lost_s = (wav_frames - got.audio.shape[1]) / FS
    print(f"SIGKILL: meta.toml frames {frames} ({frames / FS:.2f} s), header "
          f"{got.audio.shape[1]} frames, file {wav_frames} frames; lost past the last "
          f"refresh {lost_s:.2f} s")
    rep = subprocess.run([*CUAS, "replay", str(seg), "--out", str(tmp_path / "rep")],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    rows = (tmp_path / "rep" / "tracks.csv").read_text().splitlines()[1:]
    assert len(rows) >= int(got.audio.shape[1] / FS * 10) - 12  # 10 Hz steps over the audio


def _start_recorder(cfg_path: Path, out: Path, listen: str, **kw) -> tuple[threading.Thread,
                                                                           dict,
                                                                           threading.Event]:
    cfg = load_config(cfg_path)
    stop = threading.Event()
    ready = threading.Event()
    result: dict = {}

    def go() -> None:
        result.update(record(cfg, out, stop, zenoh=ZenohSettings(listen=(listen,)), ready=ready,
                             **kw))

    th = threading.Thread(target=go, daemon=True)
    th.start()
    assert ready.wait(10)
    return th, result, stop


def _block(i: int) -> np.ndarray:
    return np.full((4, N), ((i % 200) + 1) / 1024, dtype=np.float32)


def test_far_ahead_chunk_starts_a_new_segment_instead_of_zeros(tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    th, result, stop = _start_recorder(_site_toml(tmp_path, ep), tmp_path / "rec", ep)
    sess = open_session(ZenohSettings(connect=(ep,)))
    pub = MicNodePublisher(sess, "lab", ArrayGeometry(POS, FS, "rig1"))
    try:
        time.sleep(0.5)
        t0 = time.time_ns()
        for i in range(10):
            pub.publish_chunk(AudioChunk("rig1", i, i * N, t0 + i * 20_000_000, FS, _block(i)))
        jump = 10 * N + 59 * FS  # one chunk 59 s ahead, then the stream goes on from there
        for k in range(5):
            pub.publish_chunk(AudioChunk("rig1", 10 + k, jump + k * N,
                                         t0 + 59_200_000_000 + k * 20_000_000, FS,
                                         _block(100 + k)))
        time.sleep(1.0)
    finally:
        stop.set()
        th.join(10)
        pub.close()
        sess.close()
    assert [s["frames"] for s in result["sessions"]] == [10 * N, 5 * N]
    rc = result["recorder"]["rig1"]
    assert rc["zero_frames"] == 0 and rc["segments"] == 2
    assert rc["jumps"] + rc["restarts"] == 1
    first, second = tmp_path / "rec" / "rig1", tmp_path / "rec" / "rig1.2"
    assert os.path.getsize(first / AUDIO_FILE) == 44 + 10 * N * 4 * 2  # not 59 s of zeros
    assert os.path.getsize(second / AUDIO_FILE) == 44 + 5 * N * 4 * 2
    np.testing.assert_array_equal(read_session(second).audio[:, :N], _block(100))
    assert read_meta(second)["recording"]["first_sample"] == jump
    assert read_meta(first)["recording"]["complete"] is True


def test_spoofed_restarts_from_a_second_peer_do_not_multiply_directories(
        tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    th, result, stop = _start_recorder(_site_toml(tmp_path, ep), tmp_path / "rec", ep)
    owner_s = open_session(ZenohSettings(connect=(ep,)))
    spoof_s = open_session(ZenohSettings(connect=(ep,)))
    g = ArrayGeometry(POS, FS, "rig1")
    owner = MicNodePublisher(owner_s, "lab", g)
    spoofer = None
    try:
        time.sleep(0.5)
        t0 = time.time_ns()
        for i in range(20):  # the owner's stream starts first
            owner.publish_chunk(AudioChunk("rig1", i, i * N, t0 + i * 20_000_000, FS,
                                           _block(i)))
            time.sleep(0.005)
        spoofer = MicNodePublisher(spoof_s, "lab", g)
        for i in range(20, 80):
            owner.publish_chunk(AudioChunk("rig1", i, i * N, t0 + i * 20_000_000, FS,
                                           _block(i)))
            if i % 3 == 0:  # 20 restarts: seq 0 at frame 0, distinct capture times
                spoofer.publish_chunk(AudioChunk("rig1", 0, 0, t0 + i * 1_000_003, FS,
                                                 np.zeros((4, N), np.float32)))
            time.sleep(0.005)
        time.sleep(1.0)
    finally:
        stop.set()
        th.join(10)
        owner.close()
        if spoofer is not None:
            spoofer.close()
        owner_s.close()
        spoof_s.close()
    dirs = sorted(p.name for p in (tmp_path / "rec").iterdir() if p.is_dir())
    print(f"spoofed restarts: directories {dirs}, counters {result['counters']['rig1']}")
    assert dirs == ["rig1"]
    assert result["sessions"][0]["frames"] == 80 * N
    got = read_session(tmp_path / "rec" / "rig1")
    np.testing.assert_array_equal(got.audio[:, 79 * N:], _block(79))


def test_owner_restarts_open_at_most_max_segments_directories(tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    th, result, stop = _start_recorder(_site_toml(tmp_path, ep), tmp_path / "rec", ep,
                                       max_segments=3)
    sess = open_session(ZenohSettings(connect=(ep,)))
    pub = MicNodePublisher(sess, "lab", ArrayGeometry(POS, FS, "rig1"))
    try:
        time.sleep(0.5)
        t0 = time.time_ns()
        for r in range(10):  # ten restarts of the node itself, 2 chunks each
            for i in range(2):
                pub.publish_chunk(AudioChunk("rig1", i, i * N,
                                             t0 + (r * 2 + i) * 20_000_000, FS, _block(r)))
            time.sleep(0.05)
        time.sleep(1.0)
    finally:
        stop.set()
        th.join(10)
        pub.close()
        sess.close()
    dirs = sorted(p.name for p in (tmp_path / "rec").iterdir() if p.is_dir())
    assert dirs == ["rig1", "rig1.2", "rig1.3"]
    rc = result["recorder"]["rig1"]
    assert rc["segments"] == 3 and rc["segments_refused"] == 7 and rc["chunks_dropped"] == 14
    assert [s["frames"] for s in result["sessions"]] == [2 * N] * 3
    print("max_segments=3, 10 restarts:", json.dumps(rc))


def test_replay_of_a_wav_cut_in_half_needs_allow_short(tmp_path: Path) -> None:
    """A recording cut short (meta.toml says 2 s, audio.wav holds 1 s): `cuas replay` says
    so in one line naming both lengths; with --allow-short it warns with the real length
    and replays what is there."""
    import soundfile as sf

    sess = tmp_path / "s"
    subprocess.run([*CUAS, "sim", "--duration", "2", "--seed", "3", "--out", str(sess)],
                   cwd=REPO, check=True, capture_output=True, timeout=120)
    data, fs = sf.read(str(sess / AUDIO_FILE), dtype="int16", always_2d=True)
    sf.write(str(sess / AUDIO_FILE), data[: len(data) // 2], fs, subtype="PCM_16")
    cut = len(data) // 2
    bad = subprocess.run([*CUAS, "replay", str(sess), "--out", str(tmp_path / "a")],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    err = [ln for ln in bad.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and str(cut) in err[0] and str(len(data)) in err[0], bad.stderr
    assert "--allow-short" in err[0]
    ok = subprocess.run([*CUAS, "replay", str(sess), "--out", str(tmp_path / "b"),
                         "--allow-short"], cwd=REPO, capture_output=True, text=True,
                        timeout=120)
    assert ok.returncode == 0, ok.stderr
    warn = [ln for ln in ok.stderr.splitlines() if "allow_short" in ln or "short" in ln]
    assert warn and str(cut) in warn[0], ok.stderr
    rows = (tmp_path / "b" / "tracks.csv").read_text().splitlines()[1:]
    assert 5 <= len(rows) <= 11  # 10 Hz over the 1 s that is there, not the 2 s of meta.toml
