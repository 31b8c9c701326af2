"""A JACK server with its dummy backend (no hardware) and a JACK client that plays known
audio into `cuas capture`'s ports, for the capture tests. Skips, saying why, where
jackd, PortAudio (libportaudio2) or the JACK-Client package cannot be used; `make
install` installs jackd2 and libportaudio2 where it runs as root with apt-get."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

SERVER_NAMES = tuple(f"cuas-test-{i}" for i in range(4))


@dataclass
class JackServer:
    """A running `jackd`: its server name and process."""

    name: str
    proc: subprocess.Popen[bytes]

    def stop(self) -> None:
        """End the server now, under the clients' feet (SIGTERM)."""
        _stop(self.proc)


@contextlib.contextmanager
def jack_dummy_server(fs: int, period: int, channels: int) -> Iterator[JackServer]:
    """`jackd --no-realtime -d dummy` at `fs` Hz, `period` frames, `channels` capture and
    playback ports, under a fresh server name (also put in JACK_DEFAULT_SERVER, which
    PortAudio in child processes reads). Yields the server; stops it after."""
    if shutil.which("jackd") is None:
        pytest.skip("jackd not installed (Debian/Ubuntu package jackd2; `make install` "
                    "installs it when run as root)")
    try:
        import jack  # noqa: F401
        import sounddevice  # noqa: F401
    except (ImportError, OSError) as exc:
        pytest.skip(f"JACK-Client / sounddevice / PortAudio (libportaudio2) unusable: {exc}")
    import jack

    proc, name, log = _start_jackd(jack, fs, period, channels)
    old = os.environ.get("JACK_DEFAULT_SERVER")
    os.environ["JACK_DEFAULT_SERVER"] = name
    try:
        yield JackServer(name, proc)
    finally:
        if old is None:
            os.environ.pop("JACK_DEFAULT_SERVER", None)
        else:
            os.environ["JACK_DEFAULT_SERVER"] = old
        _stop(proc)
        log.close()


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM, so that jackd takes its entry out of JACK's server registry (a SIGKILLed
    server's entry stays; a new server of the same name reclaims it)."""
    if proc.poll() is None:
        proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(15)
    if proc.poll() is None:
        proc.kill()
        proc.wait(5)


def _start_jackd(jack: Any, fs: int, period: int, channels: int
                 ) -> tuple[subprocess.Popen[bytes], str, Any]:
    """Start jackd under the first free name of SERVER_NAMES (fixed names: JACK's
    registry holds 8 servers and reclaims a dead one's entry only for the same name)."""
    why = ""
    for name in SERVER_NAMES:
        with contextlib.suppress(jack.JackOpenError):
            jack.Client("probe", no_start_server=True, servername=name).close()
            continue  # a live server of that name (another test run): the next name
        log = tempfile.TemporaryFile()  # noqa: SIM115  (closed by the caller)
        # async mode (the default): a client that misses its cycle loses it, as on a card
        proc = subprocess.Popen(["jackd", "--no-realtime", "-t", "5000", "-n", name, "-d",
                                 "dummy", "-r", str(fs), "-p", str(period), "-C", str(channels),
                                 "-P", str(channels)], stdout=log, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 15:
            try:
                jack.Client("probe", no_start_server=True, servername=name).close()
                return proc, name, log
            except jack.JackOpenError:
                time.sleep(0.1)
        _stop(proc)
        log.seek(0)
        why = log.read().decode(errors="replace")[-400:]
        log.close()
    pytest.skip(f"jackd -d dummy could not be started under any of {SERVER_NAMES}: {why}")


class JackPlayer:
    """A JACK client that plays `audio` (N, C) float32 into the other client's C input
    ports (PortAudio's, i.e. `cuas capture`'s), replacing their system:capture links.

    The play position follows JACK's frame clock (`last_frame_time` - start), as a real
    ADC would: cycles that a client misses skip signal, they do not pause it.
    """

    def __init__(self, server: JackServer, audio: np.ndarray) -> None:
        import jack

        self.audio = np.ascontiguousarray(audio, dtype=np.float32)
        self.n, self.c = self.audio.shape
        self._client = jack.Client("player", no_start_server=True,
                                   servername=server.name)
        self._outs = [self._client.outports.register(f"out_{i + 1}") for i in range(self.c)]
        self._go = threading.Event()
        self._start: int | None = None
        self.position = 0  # frames of `audio` played so far
        self._client.set_process_callback(self._process)

    def _process(self, frames: int) -> None:
        now = self._client.last_frame_time
        if self._go.is_set() and self._start is None:
            self._start = now
        k = self.n if self._start is None else now - self._start
        blk = self.audio[k:k + frames] if k < self.n else self.audio[:0]
        for i, o in enumerate(self._outs):
            buf = o.get_array()
            buf[:] = 0.0
            buf[:blk.shape[0]] = blk[:, i]
        if self._start is not None:
            self.position = k + frames

    def connect(self, timeout_s: float = 10.0) -> list[str]:
        """Activate and link out_i to the capture's i-th input port; returns their names."""
        self._client.activate()
        t0 = time.monotonic()
        while True:
            ins: list[Any] = [p for p in self._client.get_ports(is_audio=True, is_input=True)
                              if not p.name.startswith(("system:", "player:"))]
            if len(ins) == self.c or time.monotonic() - t0 > timeout_s:
                break
            time.sleep(0.05)
        assert len(ins) == self.c, [p.name for p in ins]
        for p in ins:
            for src in self._client.get_all_connections(p):
                self._client.disconnect(src, p)
        ins = sorted(ins, key=lambda p: int(p.name.rsplit("_", 1)[-1]))
        for o, p in zip(self._outs, ins, strict=True):
            self._client.connect(o, p)
        return [p.name for p in ins]

    def play(self) -> None:
        self._go.set()

    def wait_done(self, timeout_s: float) -> None:
        t0 = time.monotonic()
        while self.position < self.n:
            assert time.monotonic() - t0 < timeout_s, f"played {self.position}/{self.n}"
            time.sleep(0.05)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._client.deactivate()
        with contextlib.suppress(Exception):
            self._client.close()


def wait_for_line(proc: subprocess.Popen[str], text: str, timeout_s: float,
                  lines: list[str]) -> None:
    """Read proc's stderr into `lines` until a line contains `text`."""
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


def drain(proc: subprocess.Popen[str], lines: list[str]) -> threading.Thread:
    """Keep reading proc's stderr into `lines` (so that it never blocks on a full pipe)."""
    def run() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def wait_and_read(proc: subprocess.Popen[str], drainer: threading.Thread,
                  timeout_s: float) -> str:
    """Wait for proc to exit, let `drainer` finish reading its stderr, return its stdout
    (a few lines: the commands print one JSON line)."""
    proc.wait(timeout_s)
    drainer.join(5)
    assert proc.stdout is not None
    return proc.stdout.read()
