"""Acceptance of `cuas capture` with a real audio server and no hardware: `jackd -d dummy`
started here, a JACK client playing a known 4-channel WAV into the capture node's
ports, `cuas capture` publishing to zenoh, `cuas record` recording it and a zenoh
subscriber of this test reading the chunks' headers. The node is SIGSTOPped for 0.3 s
mid-play, longer than JACK's buffer: JACK skips its cycles, PortAudio flags
input_overflow, and the node must publish a gap of exactly the frames it missed.

Checked: the recording equals the WAV sample for sample after one constant offset,
outside the gaps (so every gap, the induced one and any the busy machine adds, has
exactly the right length and place: one frame off and the audio after it would not
line up); the gaps are zeros; the induced gap is there (whole 1024-frame cycles, the
0.3 s less the cycle in progress and the one pending, plus what the stop and resume
themselves take); the summary's
gap count and lost frames equal the recording's; every chunk's UTC is the first
sample's UTC + first_sample / fs, to the nanosecond, and that UTC is the wall clock.

JACK runs 1024-frame cycles (21 ms at 48 kHz): on a loaded 2-core machine, PortAudio's
ADC time (read in the callback) was measured to lag by up to 0.4 of such a block; see
adapters/capture_timeline.py for how the gap length is estimated despite that.
The second test plays a `cuas sim` session through JACK to `cuas capture` -> `cuas run`
(measured: 78 of 84 steps confirmed, 34 s on the loaded 2-core machine).
Skipped (with the reason) where jackd, PortAudio or the JACK-Client package is missing.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import soundfile as sf
import zenoh
from jack_helpers import JackPlayer, drain, jack_dummy_server, wait_and_read, wait_for_line

from adapters.session import read_session
from adapters.wire import decode_chunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_keys import audio_key

FS = 48000
PERIOD = 1024
STOP_S = 0.3


def test_capture_records_the_played_wav_sample_for_sample_with_a_counted_xrun(
        tmp_path: Path) -> None:
    rec_ep, sub_ep = free_loopback_endpoint(), free_loopback_endpoint()
    site = tmp_path / "site.toml"
    site.write_text(f"""[site]
name = "lab"
lat = 47.3977
lon = 8.5456
alt_amsl = 488.0

[zenoh]
listen = ["{rec_ep}"]

[[arrays]]
id = "mic"
preset = "compact-4"
fs = {FS}
sample_format = "float32"   # JACK's own format: no conversion anywhere
""")
    rng = np.random.default_rng(7)
    n_play = 4 * FS
    wav = rng.integers(-12000, 12000, size=(n_play, 4), dtype=np.int16)
    wav[0] = 1000  # the first frame is found by its value
    sf.write(tmp_path / "known.wav", wav, FS, subtype="PCM_16")
    played, _ = sf.read(tmp_path / "known.wav", dtype="float32", always_2d=True)

    chunks: list[tuple[int, int, int]] = []  # (first_sample, capture_time_ns, n_frames)
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        c = decode_chunk(s.payload.to_bytes())
        with lock:
            chunks.append((c.first_sample, c.capture_time_ns, c.n_frames))

    sub_session = open_session(ZenohSettings(listen=(sub_ep,)))
    sub = sub_session.declare_subscriber(audio_key("lab", "mic"), on_sample)
    cuas = [sys.executable, "-m", "cuas.cli"]
    rec_lines: list[str] = []
    cap_lines: list[str] = []
    rec = cap = None
    player = None
    with jack_dummy_server(FS, PERIOD, 4) as server:
        try:
            rec = subprocess.Popen([*cuas, "record", "--config", str(site), "--out",
                                    str(tmp_path / "rec"), "--duration", "40", "--no-progress"],
                                   stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            wait_for_line(rec, "event=ready", 30, rec_lines)
            drain(rec, rec_lines)
            t_wall0 = time.time_ns()
            cap = subprocess.Popen([*cuas, "capture", "--config", str(site), "--array", "mic",
                                    "--block-frames", str(PERIOD), "--connect", rec_ep,
                                    "--connect", sub_ep, "--drift-log-s", "1"],
                                   stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            wait_for_line(cap, "event=capturing", 30, cap_lines)
            cap_drain = drain(cap, cap_lines)
            player = JackPlayer(server, played)
            player.connect()
            time.sleep(0.3)
            player.play()
            time.sleep(1.5)
            cap.send_signal(signal.SIGSTOP)  # the node misses JACK cycles: an xrun
            time.sleep(STOP_S)
            cap.send_signal(signal.SIGCONT)
            player.wait_done(30)
            time.sleep(0.5)
            cap.send_signal(signal.SIGTERM)
            out = wait_and_read(cap, cap_drain, 30)
            assert cap.returncode == 0, "".join(cap_lines)[-3000:]
            time.sleep(0.5)
            rec.send_signal(signal.SIGTERM)
            assert rec.wait(30) == 0, "".join(rec_lines)[-3000:]
        finally:
            if player is not None:
                player.close()
            for p in (cap, rec):
                if p is not None and p.poll() is None:
                    p.kill()
                    p.wait(5)
            sub.undeclare()
            sub_session.close()

    summary = json.loads(out.strip().splitlines()[-1])
    sessions = sorted(p for p in (tmp_path / "rec").iterdir() if p.is_dir())
    assert len(sessions) == 1, sessions
    s = read_session(sessions[0])
    got = s.audio.T  # (N, 4)
    gaps = [tuple(g) for g in s.extra["recording"]["gaps"]]
    lens = [b - a for a, b in gaps]

    # the xrun: flagged, counted, a gap of whole cycles at least the stop long
    assert summary["xruns"] >= 1 and summary["gaps"] == len(gaps) >= 1, summary
    assert summary["lost_frames"] == sum(lens) and all(n % PERIOD == 0 for n in lens), summary
    induced = max(lens)
    # the cycle running when the stop came and the one pending may still be processed
    assert STOP_S * FS - 2 * PERIOD <= induced <= (STOP_S + 0.25) * FS, (lens, summary)

    # sample for sample after one constant offset, outside the gaps; zeros in them
    first = np.flatnonzero(np.all(got == played[0], axis=1))
    assert first.size, "the played WAV's first frame is not in the recording"
    off = int(first[0])
    seg = got[off:off + n_play]
    assert seg.shape[0] == n_play, (seg.shape, off, got.shape)
    keep = np.ones(n_play, bool)
    for a, b in gaps:
        keep[max(a - off, 0):max(b - off, 0)] = False
    assert np.count_nonzero(~keep) == sum(max(b - max(a, off), 0) for a, b in gaps)
    np.testing.assert_array_equal(seg[keep], played[keep])
    assert not np.any(seg[~keep])

    # UTC stamps: first sample's UTC + first_sample / fs, every chunk; the chunks'
    # first_sample jumps are the recording's gaps
    with lock:
        heads = sorted(chunks)
    assert len(heads) >= n_play // 960, len(heads)
    f0, u0, _ = heads[0]
    utc0 = u0 - round(f0 * 1e9 / FS)
    for f, u, _ in heads:
        assert abs(u - (utc0 + round(f * 1e9 / FS))) <= 1, (f, u)
    jumps = [(a[0] + a[2], b[0]) for a, b in zip(heads, heads[1:], strict=False)
             if b[0] != a[0] + a[2]]
    assert [b - a for a, b in jumps] == lens, (jumps, gaps)
    assert abs(u0 - t_wall0) < 10e9, (u0, t_wall0)  # the wall clock, not another epoch

    # the drift, logged each --drift-log-s: the sample clock against the system clock,
    # under half a block after the xrun too (a gap a block off would show as one block)
    drifts = [float(m.group(1)) for ln in cap_lines
              if (m := re.search(r"event=drift drift_ms=(-?[0-9.]+)", ln))]
    assert len(drifts) >= 3 and all(abs(d) < 0.5 * PERIOD / FS * 1e3 for d in drifts), drifts



def test_cuas_run_confirms_the_drone_of_a_simulated_session_played_through_jack(
        tmp_path: Path) -> None:
    """`cuas sim` a rooftop session, play its 4 channels into JACK, `cuas capture` (the
    node, with the site.toml of `cuas config example`) -> zenoh -> `cuas run`: the run's
    final counters show confirmed steps, as when `cuas publish` plays the same session."""
    cuas = [sys.executable, "-m", "cuas.cli"]
    subprocess.run([*cuas, "sim", "--duration", "8", "--out", str(tmp_path / "sim")],
                   check=True, capture_output=True, timeout=120)
    sess = read_session(tmp_path / "sim")
    assert sess.fs == FS and sess.audio.shape[0] == 4
    example = subprocess.run([*cuas, "config", "example"], check=True, capture_output=True,
                             text=True, timeout=60).stdout
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    site = tmp_path / "site.toml"
    site.write_text(example.replace("tcp/127.0.0.1:7447", free_loopback_endpoint())
                    .replace("udpout:127.0.0.1:14550",
                             f"udpout:127.0.0.1:{gcs.getsockname()[1]}"))
    run_lines: list[str] = []
    cap_lines: list[str] = []
    run = cap = player = None
    try:
        with jack_dummy_server(FS, PERIOD, 4) as server:
            run = subprocess.Popen([*cuas, "run", "--config", str(site), "--duration", "60"],
                                   stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            wait_for_line(run, "event=ready", 60, run_lines)
            run_drain = drain(run, run_lines)
            cap = subprocess.Popen([*cuas, "capture", "--config", str(site), "--array", "rig1",
                                    "--block-frames", str(PERIOD)],
                                   stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            wait_for_line(cap, "event=capturing", 30, cap_lines)
            cap_drain = drain(cap, cap_lines)
            player = JackPlayer(server, sess.audio.T)
            player.connect()
            player.play()
            player.wait_done(60)
            time.sleep(0.5)
            cap.send_signal(signal.SIGTERM)
            cap_out = wait_and_read(cap, cap_drain, 30)
            assert cap.returncode == 0, "".join(cap_lines)[-3000:]
            time.sleep(1.0)
            run.send_signal(signal.SIGTERM)
            run_out = wait_and_read(run, run_drain, 60)
            assert run.returncode == 0, "".join(run_lines)[-3000:]
    finally:
        if player is not None:
            player.close()
        for p in (cap, run):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(5)
        gcs.close()
    captured = json.loads(cap_out.strip().splitlines()[-1])
    assert captured["array"] == "rig1" and captured["frames"] >= sess.audio.shape[1], captured
    stopped = [json.loads(ln) for ln in run_out.splitlines() if ln.startswith("{")]
    rig = stopped[-1]["arrays"]["rig1"]
    assert rig["steps"] >= 70 and rig["confirmed_steps"] >= 0.5 * rig["steps"], rig
    assert "status=confirmed" in "".join(run_lines)


def test_capture_exits_for_its_service_manager_when_the_jack_server_dies(
        tmp_path: Path) -> None:
    """The device goes away with its server: PortAudio's JACK host API then blocks in
    abort for 10 minutes, so the node logs the device loss and exits with status 75
    (EX_TEMPFAIL: deploy/'s units restart it) within seconds, its summary printed."""
    site = tmp_path / "site.toml"
    site.write_text(f"""[site]
name = "lab"
lat = 47.3977
lon = 8.5456
alt_amsl = 488.0

[zenoh]
listen = ["{free_loopback_endpoint()}"]

[[arrays]]
id = "mic"
preset = "compact-4"
fs = {FS}
""")
    lines: list[str] = []
    with jack_dummy_server(FS, PERIOD, 4) as server:
        cap = subprocess.Popen([sys.executable, "-m", "cuas.cli", "capture", "--config",
                                str(site), "--array", "mic", "--block-frames", str(PERIOD),
                                "--wait-peer", "0"],
                               stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            wait_for_line(cap, "event=capturing", 30, lines)
            cap_drain = drain(cap, lines)
            time.sleep(1.0)
            server.stop()
            t0 = time.monotonic()
            out = wait_and_read(cap, cap_drain, 30)
            took = time.monotonic() - t0
        finally:
            if cap.poll() is None:
                cap.kill()
                cap.wait(5)
    assert cap.returncode == 75, "".join(lines)[-3000:]
    assert took < 15, took
    log = "".join(lines)
    assert "event=restart reason=device_lost" in log and "reason=portaudio_wedged" in log
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["restarts"] == 1 and summary["exit_status"] == 75 and summary["chunks"] > 0
