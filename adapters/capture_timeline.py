"""Sample indices and UTC stamps of a sound card's callback blocks, and the gaps of its xruns.

PortAudio hands each callback `frames` frames, the stream-clock time of the first one
(`inputBufferAdcTime`, s; 0 where the host API gives none) and a status whose
`input_overflow` flag says that the host lost input (an xrun). This module turns that
into `Block`s with an absolute `first_sample` and the UTC of it.

Indices. Every block advances the index by the frames it delivered, so indices are
continuous. A gap (the index jumps) is declared in two cases only:

- the node's own queue was full and dropped blocks: the dropped frames are known
  exactly (`RawBlock.dropped_before`);
- PortAudio flagged `input_overflow`: the frames lost are estimated from the jump of
  the ADC time and rounded to whole blocks (hosts such as JACK lose whole cycles).

A jump of the ADC time without the flag never makes a gap: on JACK, PortAudio's ADC
time is `jack_frame_time()` read inside the callback, the system clock interpolated,
so a callback scheduled late on a busy machine reads a later time (measured on this
project's 2-core CI machine: up to 0.4 of a 1024-frame block, up to 2 blocks of 256
frames). A loss the host does not flag is not detected; it shows as drift.

Estimating the jump. The scheduling delay only ever adds to the ADC time, so the
offset o_k = adc_k - index_k / fs is the true offset plus a delay >= 0. The offset
before the flag is the minimum of o over the last `window_s` of blocks; the offset
after it the minimum over the flagged block and up to `lookahead_s` of blocks after
it. The lost frames are their difference, rounded to whole blocks (at least 0: JACK
raises the flag on every server xrun, also when this client lost nothing). JACK
delivers the flag in the callback of the first block after the loss or in the next
one (its xrun notification arrives on another thread), so the gap goes before the
block before the flagged one when that block's offset already shows the jump (within
half a block), else before the flagged block. Where the scheduling delay of that block
is as large as the gap itself, this placement can be one block off (the length is not
affected).

Latency. A block is handed out when the next one has arrived; after a flag, when the
lookahead has arrived (`lookahead_s`, default 50 ms).

UTC. The stream clock is mapped to the system's UTC once, from the first blocks:
utc0 = min over them of (UTC now - (stream now - adc) - index / fs), the delay being
>= 0 again. Sample n then has UTC utc0 + n / fs: stamps advance by the sample count
and never jitter. `drift_s` is the same mapping over the last `window_s` minus utc0
(positive: the sample clock runs slow against the system clock, or frames were lost
without a flag), for the caller to log.

Glossary: M mics, n frames in a block, fs sample rate (Hz).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RawBlock:
    """One callback as the audio thread saw it.

    Attributes:
        frames: n, frames delivered.
        adc_s: stream-clock time of the first frame, s (0: the host gives none).
        stream_now_s: stream-clock time when the callback ran, s.
        now_ns: system UTC when the callback ran, ns.
        overflow: PortAudio's `input_overflow` status flag.
        dropped_before: frames the node's queue dropped right before this block (exact).
        data: (M, n) float32, full-scale units.
    """

    frames: int
    adc_s: float
    stream_now_s: float
    now_ns: int
    overflow: bool
    dropped_before: int
    data: np.ndarray


@dataclass(frozen=True)
class Block:
    """One callback's frames with their place in the stream.

    Attributes:
        first_sample: absolute index of its first frame (gaps included).
        utc_ns: UTC of that frame, ns (utc0 + first_sample / fs).
        data: (M, n) float32 full-scale units.
        lost_before: frames of the gap right before it (0: continuous).
    """

    first_sample: int
    utc_ns: int
    data: np.ndarray
    lost_before: int


@dataclass
class TimelineCounters:
    """What the timeline saw.

    Attributes:
        blocks: blocks handed out.
        frames: frames handed out.
        xruns: `input_overflow` flags seen.
        gaps: gaps declared (flags with frames lost, and queue drops).
        lost_frames: frames in those gaps.
        dropped_frames: the part of them the node's own queue dropped.
        drift_s: last measured drift of the sample clock against the system clock, s.
    """

    blocks: int = 0
    frames: int = 0
    xruns: int = 0
    gaps: int = 0
    lost_frames: int = 0
    dropped_frames: int = 0
    drift_s: float = 0.0


@dataclass
class _Entry:
    raw: RawBlock
    index: int
    adc_s: float
    adc_utc_ns: int  # the system UTC the ADC time maps to at this callback
    flagged: bool
    lost_before: int = 0

    def offset_s(self, fs: int) -> float:
        return self.adc_s - self.index / fs

    def utc_offset_ns(self, fs: int) -> float:
        return self.adc_utc_ns - self.index * 1e9 / fs


class CaptureTimeline:
    """Blocks in, `Block`s with continuous indices, UTC stamps and estimated gaps out.

    Args:
        fs: sample rate, Hz.
        lookahead_s: how much audio after a flagged block is waited for to estimate the
            offset after an xrun, s (at least two blocks are used).
        window_s: how much audio before it gives the offset before, and the drift, s.
    """

    def __init__(self, fs: int, lookahead_s: float = 0.05, window_s: float = 1.0) -> None:
        if fs <= 0:
            raise ValueError(f"fs must be > 0, got {fs}")
        self.fs = int(fs)
        self.lookahead_s = float(lookahead_s)
        self.window_s = float(window_s)
        self.counters = TimelineCounters()
        self._pending: list[_Entry] = []
        self._history: deque[tuple[float, float, int]] = deque()  # (o_s, utc_o_ns, frames)
        self._history_frames = 0
        self._next = 0
        self._utc0_ns: int | None = None

    def _lookahead_blocks(self, frames: int) -> int:
        return max(2, math.ceil(self.lookahead_s * self.fs / max(frames, 1)))

    def push(self, raw: RawBlock) -> list[Block]:
        """Take one callback's block; returns the blocks now ready, in order."""
        fs = self.fs
        if raw.dropped_before:
            self._next += raw.dropped_before
            self.counters.gaps += 1
            self.counters.lost_frames += raw.dropped_before
            self.counters.dropped_frames += raw.dropped_before
        adc = raw.adc_s if raw.adc_s > 0.0 else raw.stream_now_s - raw.frames / fs
        adc_utc = raw.now_ns - int(round((raw.stream_now_s - adc) * 1e9))
        e = _Entry(raw, self._next, adc, adc_utc, raw.overflow, raw.dropped_before)
        if raw.overflow:
            self.counters.xruns += 1
        self._next += raw.frames
        self._pending.append(e)
        self._decide(final=False)
        return self._release(final=False)

    def flush(self) -> list[Block]:
        """Decide what is left with the lookahead there is and hand out every block."""
        self._decide(final=True)
        return self._release(final=True)

    def _decide(self, final: bool) -> None:
        fs = self.fs
        for j, e in enumerate(self._pending):
            if not e.flagged:
                continue
            la = self._lookahead_blocks(e.raw.frames)
            after = [e]
            for f in self._pending[j + 1:j + la]:
                if f.flagged:
                    break
                after.append(f)
            complete = len(self._pending) >= j + la or any(
                f.flagged for f in self._pending[j + 1:j + la])
            if not complete and not final:
                return  # later flags wait for this one
            before = [h[0] for h in self._history]
            before += [p.offset_s(fs) for p in self._pending[:max(j - 1, 0)]]
            if not before and j >= 1:
                before = [self._pending[j - 1].offset_s(fs)]
            e.flagged = False
            if not before:
                continue  # an xrun before the first block: nothing to lose relative to
            b0 = min(before)
            b1 = min(f.offset_s(fs) for f in after)
            n = e.raw.frames
            lost = max(0, int(round((b1 - b0) * fs / n))) * n
            if lost == 0:
                continue
            at = j
            if j >= 1:
                prev = self._pending[j - 1]
                # the flag may come one block late: put the gap before the block before it
                # when that block's offset already shows the jump
                if prev.offset_s(fs) - b0 >= max(lost / fs - 0.5 * n / fs, 0.5 * lost / fs):
                    at = j - 1
            for f in self._pending[at:]:
                f.index += lost
            self._pending[at].lost_before += lost
            self._next += lost
            self.counters.gaps += 1
            self.counters.lost_frames += lost

    def _release(self, final: bool) -> list[Block]:
        fs = self.fs
        out: list[Block] = []
        if self._utc0_ns is None:
            if not self._pending:
                return out
            if not final and len(self._pending) <= self._lookahead_blocks(
                    self._pending[0].raw.frames):
                return out
            if not final and any(p.flagged for p in self._pending):
                return out
            self._utc0_ns = int(round(min(p.utc_offset_ns(fs) for p in self._pending)))
        while self._pending:
            e = self._pending[0]
            if not final and (e.flagged or len(self._pending) < 2 or self._pending[1].flagged):
                break
            self._pending.pop(0)
            utc = self._utc0_ns + int(round(e.index * 1e9 / fs))
            out.append(Block(e.index, utc, e.raw.data, e.lost_before))
            c = self.counters
            c.blocks += 1
            c.frames += e.raw.frames
            self._history.append((e.offset_s(fs), e.utc_offset_ns(fs), e.raw.frames))
            self._history_frames += e.raw.frames
            while self._history_frames - self._history[0][2] >= self.window_s * fs:
                self._history_frames -= self._history.popleft()[2]
            c.drift_s = (min(h[1] for h in self._history) - self._utc0_ns) / 1e9
        return out
