"""Sound cards through PortAudio (the `sounddevice` package): input devices and a capture
stream that hands out `Block`s with continuous sample indices and UTC stamps.

The audio callback only copies the selected channels and PortAudio's times and status
into a bounded queue (`queue_s`); the reading side turns them into `Block`s with
`adapters.capture_timeline.CaptureTimeline`: indices advance by the frames delivered, a
gap is declared only from PortAudio's `input_overflow` flag (its length from the ADC
time jump, in whole blocks) or from blocks the full queue dropped (exact), and UTC is
utc0 + index / fs with utc0 mapped from the ADC time once (see that module for why
the ADC time's jitter never makes a gap, and what the drift means).

Glossary: C device channels, M selected channels (mics), n frames in a block.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from adapters.capture_timeline import Block, CaptureTimeline, RawBlock, TimelineCounters

__all__ = ["Block", "InputDevice", "SoundCardStream", "TimelineCounters", "find_input_device",
           "list_input_devices", "reinitialize_portaudio"]

SD_DTYPES = {"int16": "int16", "int32": "int32", "float32": "float32"}
_SCALE = {"int16": 1.0 / 32768.0, "int32": 1.0 / 2147483648.0, "float32": 1.0}


def _sd() -> Any:
    """Import sounddevice (needs the PortAudio library, Debian `libportaudio2`)."""
    try:
        # function-local (optional dependency): sounddevice needs the PortAudio library;
        # only the capture commands load it, and this names what is missing
        import sounddevice
    except OSError as exc:  # PortAudio shared library missing
        raise RuntimeError(f"PortAudio is not installed ({exc}); on Debian/Ubuntu: "
                           "apt-get install libportaudio2") from None
    return sounddevice


@dataclass(frozen=True)
class InputDevice:
    """One PortAudio input device.

    Attributes:
        index: PortAudio device index (`--device INDEX`).
        name: device name (`--device NAME` matches a substring of it).
        channels: input channels it offers.
        default_fs: its default sample rate, Hz.
        host_api: the host API (ALSA, JACK Audio Connection Kit, Core Audio, ...).
    """

    index: int
    name: str
    channels: int
    default_fs: float
    host_api: str


def list_input_devices() -> list[InputDevice]:
    """Every device with at least one input channel."""
    sd = _sd()
    apis = sd.query_hostapis()
    return [InputDevice(int(d["index"]), str(d["name"]), int(d["max_input_channels"]),
                        float(d["default_samplerate"]), str(apis[d["hostapi"]]["name"]))
            for d in sd.query_devices() if int(d["max_input_channels"]) > 0]


def find_input_device(spec: str | int | None) -> InputDevice:
    """The device `spec` names: an index, a (case-insensitive) name substring, or None for
    the default input. ValueError listing the inputs when none or several match."""
    devs = list_input_devices()
    listing = "; ".join(f"{d.index}: {d.name} ({d.channels} ch)" for d in devs) or "none"
    if spec is None:
        sd = _sd()
        idx = sd.default.device[0]
        if idx is None or idx < 0:
            if not devs:
                raise ValueError("no input device found (inputs: none)")
            return devs[0]
        spec = int(idx)
    if isinstance(spec, int) or str(spec).isdigit():
        match = [d for d in devs if d.index == int(spec)]
    else:
        match = [d for d in devs if str(spec).lower() in d.name.lower()]
        exact = [d for d in match if d.name.lower() == str(spec).lower()]
        match = exact or match
    if len(match) != 1:
        what = "no" if not match else f"{len(match)}"
        raise ValueError(f"--device {spec!r}: {what} input devices match (inputs: {listing})")
    return match[0]


class SoundCardStream:
    """A PortAudio input stream: device channels -> selected mics as `Block`s on a queue.

    Args:
        device: the device.
        fs: the rate to open it at, Hz; it is checked against the rate the stream runs at.
        device_channels: C, channels to open (>= max(channels) + 1).
        channels: 0-based device channel of each mic, in mic order.
        sample_format: "int16", "int32" or "float32" (what is asked of the device).
        block_frames: frames per callback (0: the host's choice).
        queue_s: seconds of audio the queue holds before blocks are dropped (counted).
    """

    def __init__(self, device: InputDevice, fs: int, device_channels: int,
                 channels: tuple[int, ...], sample_format: str = "int16",
                 block_frames: int = 0, queue_s: float = 2.0) -> None:
        if sample_format not in SD_DTYPES:
            raise ValueError(f"sample_format {sample_format!r} not one of {sorted(SD_DTYPES)}")
        if not channels or max(channels) >= device_channels or min(channels) < 0:
            raise ValueError(f"channels {list(channels)} do not fit a {device_channels}-channel "
                             f"stream of {device.name!r}")
        if device_channels > device.channels:
            raise ValueError(f"device {device.name!r} offers {device.channels} input channels, "
                             f"{device_channels} asked (channels {list(channels)})")
        self.device = device
        self.fs = int(fs)
        self.channels = tuple(channels)
        self.sample_format = sample_format
        self._timeline = CaptureTimeline(self.fs)
        self._q: queue.Queue[RawBlock] = queue.Queue(maxsize=max(4, int(queue_s * fs / 256)))
        self._ready: list[Block] = []
        self._scale = _SCALE[sample_format]
        self._dropped = 0  # frames the full queue dropped since the last queued block
        self._finished = threading.Event()
        sd = _sd()
        try:
            self._stream = sd.InputStream(device=device.index, samplerate=self.fs,
                                          channels=device_channels, dtype=SD_DTYPES[sample_format],
                                          blocksize=block_frames, callback=self._callback,
                                          dither_off=True,
                                          finished_callback=self._finished.set)
        except sd.PortAudioError as exc:
            raise RuntimeError(f"cannot open {device.name!r} at {self.fs} Hz, {device_channels} "
                               f"ch, {sample_format}: {exc}") from None
        real = float(self._stream.samplerate)
        if abs(real - self.fs) > 0.5:
            self._stream.close()
            raise ValueError(f"device {device.name!r} runs at {real:g} Hz, the config says fs = "
                             f"{self.fs} (set the device's rate or fs)")

    @property
    def counters(self) -> TimelineCounters:
        """Blocks, frames, xruns (flags), gaps and lost frames so far, and the drift."""
        return self._timeline.counters

    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        """The audio thread: copy, stamp, queue; nothing that can block or jitter more."""
        now_ns = time.time_ns()
        stream_now = float(self._stream.time)
        data = (indata[:, list(self.channels)].T * self._scale).astype(np.float32)
        raw = RawBlock(int(frames), float(time_info.inputBufferAdcTime), stream_now, now_ns,
                       bool(status.input_overflow), self._dropped, data)
        try:
            self._q.put_nowait(raw)
            self._dropped = 0
        except queue.Full:
            self._dropped += int(frames)

    def start(self) -> None:
        self._stream.start()

    @property
    def active(self) -> bool:
        """False once the stream stopped by itself (device lost, server gone)."""
        return not self._finished.is_set() and bool(self._stream.active)

    def get(self, timeout_s: float) -> Block | None:
        """The next block, or None after `timeout_s` (a block waits for the next one, and
        after an xrun for the timeline's lookahead, before it is handed out)."""
        t_end = time.monotonic() + timeout_s
        while not self._ready:
            try:
                raw = self._q.get(timeout=max(0.0, t_end - time.monotonic()))
            except queue.Empty:
                if not self.active:
                    self._ready += self._timeline.flush()
                    break
                return None
            self._ready += self._timeline.push(raw)
        return self._ready.pop(0) if self._ready else None

    def close(self, timeout_s: float = 3.0) -> bool:
        """Abort and close the stream; False if PortAudio did not return within `timeout_s`
        (its JACK host API waits up to 10 minutes for a process callback that never
        comes once the server died; the call is then left in a daemon thread)."""
        def _close() -> None:
            with contextlib.suppress(Exception):
                self._stream.abort()
            with contextlib.suppress(Exception):
                self._stream.close()
        return _bounded(_close, timeout_s)


def _bounded(fn: Any, timeout_s: float) -> bool:
    """Run fn() in a daemon thread; True if it returned within `timeout_s`."""
    t = threading.Thread(target=fn, daemon=True, name="portaudio-call")
    t.start()
    t.join(timeout_s)
    return not t.is_alive()


def reinitialize_portaudio(timeout_s: float = 3.0) -> bool:
    """Terminate and re-initialise PortAudio so that a re-plugged device is found again;
    False if PortAudio did not return within `timeout_s` (wedged, see `close`)."""
    sd = _sd()

    def _reinit() -> None:
        with contextlib.suppress(Exception):
            sd._terminate()
        sd._initialize()
    return _bounded(_reinit, timeout_s)
