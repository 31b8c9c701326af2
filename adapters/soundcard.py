"""Sound cards through PortAudio (the `sounddevice` package): input devices and a capture
stream that hands out `AudioChunk`s with continuous sample indices and UTC stamps.

Time. PortAudio stamps each callback's first frame with `inputBufferAdcTime` on the
stream's clock (seconds). The first callback maps that clock to the system's UTC
once: utc0 = now_utc - (stream.time - adc_time). Every later sample n has UTC
utc0 + n / fs (advanced by the sample count, so stamps never jitter); the drift
between that and the ADC clock mapped afresh (`drift_s`, positive: the sample
clock runs slow against the system clock) is measured on every callback and
reported by the caller (each minute). Where a host API gives no ADC time (0), the
system clock minus one block is used for the mapping and the drift.

Xruns. A block whose ADC time is later than the previous block's end by 1.5
blocks or more (0.5 when PortAudio also flags `input_overflow`; the flag alone
counts one block only where the host gives no ADC time: JACK raises it on every
server xrun, lost frames or not), follows lost frames. Host
APIs lose whole blocks, so the lost count is the ADC gap rounded to whole blocks
(at least one block when only the flag says so); the next chunk's `first_sample`
jumps by it, never silently. The 1.5-block threshold is measured, not chosen: on
JACK, PortAudio's ADC time is interpolated from the system clock and jitters by up
to a block on a loaded 2-core machine (half a block gave dozens of false one-block
gaps in tests/gcs_plugin/test_capture_jack.py); so a loss of a single block that
the host does not flag is not detected. The queue between the audio thread and the
publisher is bounded (`queue_s`); a full queue drops the block and counts it the
same way.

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

SD_DTYPES = {"int16": "int16", "int32": "int32", "float32": "float32"}
_SCALE = {"int16": 1.0 / 32768.0, "int32": 1.0 / 2147483648.0, "float32": 1.0}


def _sd() -> Any:
    """Import sounddevice (needs the PortAudio library, Debian `libportaudio2`)."""
    try:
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


@dataclass
class CaptureCounters:
    """What a capture stream saw.

    Attributes:
        blocks: callbacks delivered.
        frames: frames captured (delivered to the queue).
        xruns: overflows (host-reported or found in the ADC times, or queue full).
        lost_frames: frames lost in those overflows.
        drift_s: last measured drift of the sample clock against the system clock, s.
    """

    blocks: int = 0
    frames: int = 0
    xruns: int = 0
    lost_frames: int = 0
    drift_s: float = 0.0


@dataclass(frozen=True)
class Block:
    """One callback's selected channels.

    Attributes:
        first_sample: absolute index of its first frame (gaps included).
        utc_ns: UTC of that frame, ns (utc0 + first_sample / fs).
        data: (M, n) float32 full-scale units.
        lost_before: frames lost right before it.
    """

    first_sample: int
    utc_ns: int
    data: np.ndarray
    lost_before: int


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
        self.counters = CaptureCounters()
        self._q: queue.Queue[Block] = queue.Queue(maxsize=max(4, int(queue_s * fs / 256)))
        self._scale = _SCALE[sample_format]
        self._next = 0  # absolute index of the next frame
        self._utc0_ns: int | None = None
        self._adc_next: float | None = None
        self._lost_pending = 0
        self._finished = threading.Event()
        self._lock = threading.Lock()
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

    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        now_ns = time.time_ns()
        stream_now = self._stream.time
        adc = float(time_info.inputBufferAdcTime)
        has_adc = adc > 0.0
        if not has_adc:
            adc = stream_now - frames / self.fs
        lost = 0
        if self._adc_next is not None:
            gap = (adc - self._adc_next) * self.fs
            if gap >= 1.5 * frames or (status.input_overflow and gap >= 0.5 * frames):
                lost = int(round(gap / frames)) * frames
            elif status.input_overflow and not has_adc:
                lost = frames
        if self._utc0_ns is None:
            self._utc0_ns = now_ns - int(round((stream_now - adc) * 1e9))
        self._adc_next = adc + frames / self.fs
        c = self.counters
        if lost:
            c.xruns += 1
            c.lost_frames += lost
            self._next += lost
            self._lost_pending += lost
        first = self._next
        utc_ns = self._utc0_ns + int(round(first * 1e9 / self.fs))
        mapped_ns = now_ns - int(round((stream_now - adc) * 1e9))
        c.drift_s = (mapped_ns - utc_ns) / 1e9
        data = (indata[:, list(self.channels)].T * self._scale).astype(np.float32)
        self._next += frames
        try:
            self._q.put_nowait(Block(first, utc_ns, data, self._lost_pending))
            self._lost_pending = 0
            c.blocks += 1
            c.frames += frames
        except queue.Full:
            c.xruns += 1
            c.lost_frames += frames
            self._lost_pending += frames

    def start(self) -> None:
        self._stream.start()

    @property
    def active(self) -> bool:
        """False once the stream stopped by itself (device lost, server gone)."""
        return not self._finished.is_set() and bool(self._stream.active)

    def get(self, timeout_s: float) -> Block | None:
        """The next block, or None after `timeout_s`."""
        try:
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._stream.abort()
        with contextlib.suppress(Exception):
            self._stream.close()


def reinitialize_portaudio() -> None:
    """Terminate and re-initialise PortAudio so that a re-plugged device is found again."""
    sd = _sd()
    with contextlib.suppress(Exception):
        sd._terminate()
    sd._initialize()
