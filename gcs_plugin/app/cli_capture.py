"""`cuas capture --config site.toml --array ID [--device NAME|INDEX] [--duration S]`: a sound
card onto zenoh as a mic node, exactly as `cuas publish` puts a session there (the same
`MicNodePublisher`: wire format, `info` queryable with the configured geometry,
liveliness token, the array's keys), so `cuas run` cannot tell the difference.

Chunks of `--chunk-frames` frames (default 20 ms at the configured fs) carry
continuous sample indices and the UTC of their first sample (adapters.capture_timeline:
PortAudio's ADC time mapped to the system clock once, then advanced by the sample
count). An xrun (PortAudio's input_overflow flag) is counted and published as a gap:
the next chunk's first_sample jumps by the frames lost, estimated from the ADC time in
whole blocks; jitter of the ADC time never makes a gap. The clock drift is logged each
minute. The summary line counts `xruns` (flags), `gaps` and `lost_frames`.

Channels: `channels = [...]` of the array in site.toml (0-based device channels, in
mic order), else the preset's map (e.g. respeaker-usb: [1, 2, 3, 4] of 6), else
the first M channels.

A lost device (unplugged, audio server gone) is a documented restart: the publisher
is closed (its liveliness token goes), PortAudio is re-initialised and the device
opened again after 1, 2, 4 ... 30 s; the new stream starts at sample 0 with a new
token, which `cuas run`/`cuas record` see as a publisher restart. Where PortAudio
itself does not come back (its JACK host API blocks for 10 minutes in abort once the
JACK server died), the node logs `event=exit reason=portaudio_wedged` and exits with
status 75 (EX_TEMPFAIL) for the service manager to restart it (deploy/: Restart=
on-failure). Ends with one JSON line of what was captured.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from adapters.arrays import PRESETS
from adapters.soundcard import Block, SoundCardStream, find_input_device, reinitialize_portaudio
from adapters.types import ArrayGeometry, AudioChunk
from adapters.zenoh_config import open_session
from adapters.zenoh_keys import audio_key
from adapters.zenoh_publisher import MicNodePublisher
from gcs_plugin.app.cli_publish import wait_for_peer
from gcs_plugin.app.config import ArrayConfig, load_config
from gcs_plugin.app.signals import stop_on_signals

_log = logging.getLogger("cuas.capture")
DRIFT_LOG_S = 60.0
BACKOFF_S = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)
EXIT_WEDGED = 75  # EX_TEMPFAIL: PortAudio wedged after a device loss; systemd restarts us


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, help="site.toml")
    parser.add_argument("--array", required=True, help="the configured array id to publish as")
    parser.add_argument("--device", default=None,
                        help="input device: PortAudio index or name substring (`cuas devices`)")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    parser.add_argument("--chunk-frames", type=int, default=None,
                        help="frames per published chunk (default 20 ms at fs)")
    parser.add_argument("--block-frames", type=int, default=0,
                        help="frames per PortAudio callback (default: the host's choice)")
    parser.add_argument("--device-channels", type=int, default=None,
                        help="channels to open (default: the preset's, else max(channels)+1)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="connect to ENDPOINT instead of the config's (repeatable)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="listen on ENDPOINT instead (repeatable)")
    parser.add_argument("--drift-log-s", type=float, default=DRIFT_LOG_S, metavar="S",
                        help="log the clock drift and the xrun counters every S seconds "
                             "(default 60)")
    parser.add_argument("--wait-peer", type=float, default=5.0,
                        help="wait up to this many seconds for a peer before capturing")


def channel_map(acfg: ArrayConfig, n_mics: int) -> tuple[tuple[int, ...], int | None]:
    """(0-based device channel of each mic, device channels of the preset or None)."""
    preset = PRESETS.get(acfg.preset) if acfg.preset else None
    if acfg.channels is not None:
        chans = acfg.channels
    elif preset is not None and preset.device_channels is not None:
        chans = preset.channels
    else:
        chans = tuple(range(n_mics))
    return tuple(chans), None if preset is None else preset.device_channels


class ChunkAssembler:
    """Cuts blocks into chunks of `chunk_frames`; a gap flushes the partial chunk first."""

    def __init__(self, array_id: str, fs: int, n_mics: int, chunk_frames: int) -> None:
        self.array_id, self.fs, self.n = array_id, fs, chunk_frames
        self._buf = np.zeros((n_mics, 0), np.float32)
        self._first = 0
        self._utc0: int | None = None
        self._seq = 0

    def _chunk(self, data: np.ndarray) -> AudioChunk:
        assert self._utc0 is not None
        c = AudioChunk(self.array_id, self._seq, self._first,
                       self._utc0 + int(round(self._first * 1e9 / self.fs)), self.fs, data)
        self._seq = (self._seq + 1) % (1 << 32)
        self._first += data.shape[1]
        return c

    def push(self, b: Block) -> list[AudioChunk]:
        out: list[AudioChunk] = []
        if self._utc0 is None:
            self._utc0 = b.utc_ns - int(round(b.first_sample * 1e9 / self.fs))
            self._first = b.first_sample
        if b.first_sample != self._first + self._buf.shape[1]:
            if self._buf.shape[1]:
                out.append(self._chunk(self._buf))
            self._buf = self._buf[:, :0]
            self._first = b.first_sample
        self._buf = np.concatenate([self._buf, b.data], axis=1)
        while self._buf.shape[1] >= self.n:
            out.append(self._chunk(self._buf[:, :self.n]))
            self._buf = self._buf[:, self.n:]
        return out


def capture(cfg: Any, acfg: ArrayConfig, session: Any, device_spec: str | None,
            stop: threading.Event, duration_s: float | None, chunk_frames: int | None,
            block_frames: int, device_channels: int | None,
            drift_log_s: float = DRIFT_LOG_S) -> dict[str, Any]:
    """Capture until `stop`/`duration_s`, restarting on device loss; returns the summary."""
    if acfg.geometry is None:
        raise ValueError(f"[arrays] {acfg.array_id!r}: capture needs the geometry in site.toml "
                       "(preset or mic_positions), it is what the node's `info` replies")
    fs = acfg.geometry.fs
    geometry = ArrayGeometry(acfg.geometry.mic_positions, fs, acfg.array_id)
    chans, preset_dev = channel_map(acfg, geometry.n_mics)
    if len(chans) != geometry.n_mics:
        raise ValueError(f"[arrays] {acfg.array_id!r}: {len(chans)} channels for "
                       f"{geometry.n_mics} mics")
    n_dev = device_channels or preset_dev or max(chans) + 1
    n_chunk = chunk_frames or max(1, fs // 50)
    t0 = time.monotonic()
    totals = {"chunks": 0, "frames": 0, "xruns": 0, "gaps": 0, "lost_frames": 0, "restarts": 0}
    attempt = 0
    wedged = False
    while not stop.is_set():
        try:
            device = find_input_device(int(device_spec) if device_spec and device_spec.isdigit()
                                       else device_spec)
            stream = SoundCardStream(device, fs, n_dev, chans, acfg.sample_format, block_frames)
        except (RuntimeError, ValueError) as exc:
            if totals["restarts"] == 0 and attempt == 0 and isinstance(exc, ValueError):
                raise ValueError(str(exc)) from None
            wait = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
            _log.warning("event=device_unavailable error=%r retry_in_s=%.0f", str(exc), wait)
            attempt += 1
            if stop.wait(wait):
                break
            if not reinitialize_portaudio():
                wedged = True
                break
            continue
        attempt = 0
        pub = MicNodePublisher(session, cfg.site.name, geometry, sample_format=acfg.sample_format,
                               chunk_frames=n_chunk, extra_info={"site": cfg.site.name,
                                                                 "device": device.name,
                                                                 "channels": list(chans)})
        asm = ChunkAssembler(acfg.array_id, fs, geometry.n_mics, n_chunk)
        _log.info("event=capturing device=%r host_api=%r fs=%d channels=%s key=%s",
                  device.name, device.host_api, fs, list(chans),
                  audio_key(cfg.site.name, acfg.array_id))
        next_drift = time.monotonic() + drift_log_s
        lost = False
        stream.start()
        try:
            while not stop.is_set():
                if duration_s is not None and time.monotonic() - t0 >= duration_s:
                    stop.set()
                    break
                b = stream.get(0.2)
                if b is None:
                    if not stream.active:
                        lost = True
                        break
                    continue
                for ch in asm.push(b):
                    pub.publish_chunk(ch)
                    totals["chunks"] += 1
                    totals["frames"] += ch.n_frames
                if time.monotonic() >= next_drift:
                    next_drift += drift_log_s
                    c = stream.counters
                    _log.info("event=drift drift_ms=%.3f frames=%d xruns=%d gaps=%d "
                              "lost_frames=%d", c.drift_s * 1e3, c.frames, c.xruns, c.gaps,
                              c.lost_frames)
        finally:
            c = stream.counters
            totals["xruns"] += c.xruns
            totals["gaps"] += c.gaps
            totals["lost_frames"] += c.lost_frames
            closed = stream.close()
            pub.close()
        if lost and not stop.is_set():
            totals["restarts"] += 1
            _log.warning("event=restart reason=device_lost device=%r after_frames=%d",
                         device.name, c.frames)
            if not closed or not reinitialize_portaudio():
                wedged = True
                break
    if wedged:
        _log.error("event=exit reason=portaudio_wedged exit_status=%d action=%r", EXIT_WEDGED,
                   "PortAudio did not return after the device was lost (e.g. the JACK server "
                   "died); exiting so that the service manager restarts the node")
    return totals | {"array": acfg.array_id, "wall_s": round(time.monotonic() - t0, 3),
                     "drift_ms": round(stream.counters.drift_s * 1e3, 3)
                     if "stream" in locals() else None,
                     "exit_status": EXIT_WEDGED if wedged else 0}


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    acfg = cfg.array(args.array)
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration {args.duration}: expected a positive number of seconds")
    if not args.drift_log_s > 0:
        raise ValueError(f"--drift-log-s {args.drift_log_s}: expected a positive number of seconds")
    zs = cfg.zenoh.as_node()
    if args.listen is not None or args.connect is not None:
        zs = cfg.zenoh.with_overrides(listen=args.listen or [], connect=args.connect or [])
    stop = stop_on_signals()
    session = open_session(zs)
    try:
        if not wait_for_peer(session, args.wait_peer):
            _log.warning("no zenoh peer after %.1f s (connect=%s); capturing anyway",
                         args.wait_peer, list(zs.connect))
        result = capture(cfg, acfg, session, args.device, stop, args.duration,
                         args.chunk_frames, args.block_frames, args.device_channels,
                         args.drift_log_s)
        time.sleep(0.1)
    finally:
        session.close()
    print(json.dumps(result), flush=True)
    if result["exit_status"]:
        # a daemon thread is stuck inside PortAudio, and so would interpreter shutdown be
        # (sounddevice terminates PortAudio at exit): leave without it
        sys.stderr.flush()
        os._exit(result["exit_status"])
    return 0
