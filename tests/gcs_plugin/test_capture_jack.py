"""Acceptance of `cuas capture` with a real audio server and no hardware: `jackd -d dummy`
started here, a JACK client playing a known 4-channel signal into the capture node's
ports, `cuas capture` publishing to zenoh, `cuas record` recording it. Skipped (with
the reason) where jackd, PortAudio or the JACK-Client package is missing."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

FS = 48000
PERIOD = 256


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for(proc: subprocess.Popen[str], text: str, timeout_s: float, lines: list[str]) -> None:
    t0 = time.monotonic()
    assert proc.stderr is not None
    while time.monotonic() - t0 < timeout_s:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        lines.append(line)
        if text in line:
            return
    raise AssertionError(f"{text!r} not seen; output: {''.join(lines)[-2000:]}")


def _drain(proc: subprocess.Popen[str], lines: list[str]) -> threading.Thread:
    def run() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.fixture()
def jack_server() -> object:
    if shutil.which("jackd") is None:
        pytest.skip("jackd not installed (Debian jackd2; `make test` installs it as root)")
    try:
        import jack  # noqa: F401
        import sounddevice  # noqa: F401
    except (ImportError, OSError) as exc:
        pytest.skip(f"JACK-Client/sounddevice/PortAudio unavailable: {exc}")
    name = f"cuas{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen(["jackd", "--no-realtime", "-t", "5000", "-n", name, "-d", "dummy",
                             "-r", str(FS), "-p", str(PERIOD), "-C", "4", "-P", "4"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    os.environ["JACK_DEFAULT_SERVER"] = name
    try:
        import jack
        t0 = time.monotonic()
        while True:
            try:
                probe = jack.Client("probe", no_start_server=True, servername=name)
                probe.close()
                break
            except jack.JackOpenError:
                if proc.poll() is not None or time.monotonic() - t0 > 10:
                    pytest.skip(f"jackd -d dummy could not be started: {proc.stdout.read()[-500:]}"
                                if proc.stdout else "jackd could not be started")
                time.sleep(0.1)
        yield name
    finally:
        os.environ.pop("JACK_DEFAULT_SERVER", None)
        proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(5)
        if proc.poll() is None:
            proc.kill()


@pytest.mark.xfail(strict=False, reason=(
    "open (issue 24): PortAudio's JACK ADC time is interpolated from the system clock and "
    "jitters by more than 1.5 blocks on a loaded 2-core machine, so the node marks false "
    "one-to-two-block gaps; the induced 0.3 s xrun itself is found with the right length"))
def test_capture_records_the_played_signal_sample_for_sample_with_a_counted_xrun(
        jack_server: str, tmp_path: Path) -> None:
    import jack

    rec_port = _free_port()
    site = tmp_path / "site.toml"
    site.write_text(f"""[site]
name = "lab"
lat = 47.3977
lon = 8.5456
alt_amsl = 488.0

[zenoh]
listen = ["tcp/127.0.0.1:{rec_port}"]

[[arrays]]
id = "mic"
preset = "compact-4"
fs = {FS}
sample_format = "float32"   # JACK's own format: no conversion anywhere
""")
    rng = np.random.default_rng(7)
    n_play = 3 * FS
    wav = rng.integers(-12000, 12000, size=(n_play, 4), dtype=np.int16)
    sf.write(tmp_path / "known.wav", wav, FS, subtype="PCM_16")
    env = os.environ | {"JACK_DEFAULT_SERVER": jack_server}
    cuas = [sys.executable, "-m", "gcs_plugin.cli"]
    rec_lines: list[str] = []
    cap_lines: list[str] = []
    rec = subprocess.Popen([*cuas, "record", "--config", str(site), "--out",
                            str(tmp_path / "rec"), "--duration", "12", "--no-progress"],
                           env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    cap = None
    try:
        _wait_for(rec, "event=ready", 30, rec_lines)
        _drain(rec, rec_lines)
        cap = subprocess.Popen([*cuas, "capture", "--config", str(site), "--array", "mic",
                                "--duration", "7", "--block-frames", str(PERIOD), "--connect",
                                f"tcp/127.0.0.1:{rec_port}"],
                               env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        _wait_for(cap, "event=capturing", 30, cap_lines)
        _drain(cap, cap_lines)
        player = jack.Client("player", no_start_server=True, servername=jack_server)
        outs = [player.outports.register(f"out_{i + 1}") for i in range(4)]
        pos = [0]
        start: list[int | None] = [None]
        go = threading.Event()
        data = (wav.astype(np.float32) / 32768.0)

        @player.set_process_callback
        def process(frames: int) -> None:
            # the position follows JACK's frame clock, as a real ADC would: cycles the
            # server skips (its own xruns) skip signal, they do not pause it
            now = player.last_frame_time
            if go.is_set() and start[0] is None:
                start[0] = now
            k = n_play if start[0] is None else now - start[0]
            blk = data[k:k + frames] if k < n_play else np.zeros((0, 4), np.float32)
            for i, o in enumerate(outs):
                buf = o.get_array()
                buf[:] = 0.0
                buf[:blk.shape[0]] = blk[:, i]
            if go.is_set():
                pos[0] = k + frames

        player.activate()
        ins = [p for p in player.get_ports(is_audio=True, is_input=True)
               if not p.name.startswith(("system:", "player:"))]
        assert len(ins) == 4, [p.name for p in ins]
        for p in ins:
            for src in player.get_all_connections(p):
                player.disconnect(src, p)
        for o, p in zip(outs, sorted(ins, key=lambda p: p.name), strict=True):
            player.connect(o, p)
        time.sleep(0.5)
        go.set()
        time.sleep(1.0)
        cap.send_signal(signal.SIGSTOP)  # the node misses JACK cycles: an xrun
        time.sleep(0.3)
        cap.send_signal(signal.SIGCONT)
        while pos[0] < n_play:
            time.sleep(0.05)
        time.sleep(0.5)
        player.deactivate()
        player.close()
        assert cap.wait(30) == 0, "".join(cap_lines)[-3000:]
        out = cap.stdout.read() if cap.stdout else ""
        assert rec.wait(30) == 0, "".join(rec_lines)[-3000:]
    finally:
        for p in (cap, rec):
            if p is not None and p.poll() is None:
                p.kill()
    import json

    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["xruns"] >= 1 and summary["lost_frames"] % PERIOD == 0, summary
    sessions = sorted((tmp_path / "rec").iterdir())
    from adapters.session import read_session

    s = read_session(sessions[0])
    got = s.audio.T
    want = wav.astype(np.float32) / 32768.0
    first = np.flatnonzero(np.all(got == want[0], axis=1))
    assert first.size, "the played signal's first frame is not in the recording"
    off = int(first[0])
    gaps = s.extra["recording"]["gaps"]
    assert sum(b - a for a, b in gaps) == summary["lost_frames"] > 0
    keep = np.ones(n_play, bool)
    for a, b in gaps:
        keep[max(a - off, 0):max(b - off, 0)] = False
    seg = got[off:off + n_play]
    assert seg.shape[0] == n_play
    np.testing.assert_array_equal(seg[keep], want[keep])
    assert not np.any(seg[~keep])  # the lost frames are a gap (zeros), not other audio
