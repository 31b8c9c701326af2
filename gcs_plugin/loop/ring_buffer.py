"""Ring buffer of multichannel audio indexed by absolute sample number.

Glossary: M channels, C capacity in samples, n frames.

Samples are addressed by their absolute index since the stream started (the
`first_sample` of the chunks). The buffer keeps the last C samples before `end`
(one past the newest sample written) and knows, per sample, whether it arrived:
a jump forward in `first_sample` leaves a gap; samples before the first chunk
(`start`) never arrived either. Overlapping or repeated chunks overwrite.
"""

from __future__ import annotations

import numpy as np


class RingBuffer:
    """Args: n_channels M; capacity C samples (> 0)."""

    def __init__(self, n_channels: int, capacity: int) -> None:
        if n_channels < 1 or capacity < 1:
            raise ValueError(f"need n_channels >= 1 and capacity >= 1, got {n_channels}, "
                             f"{capacity}")
        self.n_channels = int(n_channels)
        self.capacity = int(capacity)
        self._data = np.zeros((self.n_channels, self.capacity), dtype=np.float32)
        self._valid = np.zeros(self.capacity, dtype=bool)
        self.start: int | None = None
        """Absolute index of the first sample ever written (None before any write)."""
        self.end = 0
        """One past the newest absolute sample index written."""

    @property
    def oldest(self) -> int:
        """Oldest absolute index still held (samples before it were evicted)."""
        return max(self.end - self.capacity, 0 if self.start is None else self.start)

    def _segments(self, a: int, b: int) -> list[tuple[int, int, int]]:
        """Absolute range [a, b) (b - a <= C) as at most two contiguous slot runs:
        [(slot_start, slot_stop, offset into the range), ...]."""
        s0 = a % self.capacity
        n = b - a
        if s0 + n <= self.capacity:
            return [(s0, s0 + n, 0)]
        first = self.capacity - s0
        return [(s0, self.capacity, 0), (0, n - first, first)]

    def write(self, first_sample: int, data: np.ndarray) -> None:
        """Write frames (M, n) starting at absolute index first_sample (>= 0)."""
        x = np.asarray(data, dtype=np.float32)
        if x.ndim != 2 or x.shape[0] != self.n_channels:
            raise ValueError(f"data must be (M={self.n_channels}, n), got {x.shape}")
        if first_sample < 0:
            raise ValueError(f"first_sample must be >= 0, got {first_sample}")
        n = x.shape[1]
        if n == 0:
            return
        if self.start is None:
            self.start = int(first_sample)
            self.end = int(first_sample)
        a, b = int(first_sample), int(first_sample) + n
        if b <= self.end - self.capacity:
            return  # entirely older than what we hold
        if a > self.end:  # gap: mark the skipped samples missing
            ga = max(self.end, a - self.capacity)
            for s0, s1, _ in self._segments(ga, a):
                self._valid[s0:s1] = False
        if a < self.end - self.capacity:
            x = x[:, self.end - self.capacity - a:]
            a = self.end - self.capacity
        if b - a > self.capacity:
            x = x[:, -self.capacity:]
            a = b - self.capacity
        for s0, s1, off in self._segments(a, b):
            self._data[:, s0:s1] = x[:, off:off + s1 - s0]
            self._valid[s0:s1] = True
        self.end = max(self.end, b)
        if self.start is not None and a < self.start:
            self.start = a

    def available(self, a: int, b: int) -> bool:
        """Whether everything up to b has been received (b <= end)."""
        return b <= self.end

    def read(self, a: int, b: int) -> tuple[np.ndarray, bool]:
        """Frames [a, b) as (M, b-a) float32 and whether all of them arrived.

        Missing samples (gaps, before the stream start, evicted) read as 0.

        Raises:
            ValueError: b > end (not received yet) or b < a.
        """
        if b < a:
            raise ValueError(f"read range [{a}, {b}) is reversed")
        if b > self.end:
            raise ValueError(f"read range [{a}, {b}) runs past the newest sample {self.end}")
        lo = max(a, self.oldest)
        complete = lo == a
        lo = min(lo, b)
        out = np.empty((self.n_channels, b - a), dtype=np.float32)
        out[:, :lo - a] = 0.0
        for s0, s1, off in self._segments(lo, b) if lo < b else []:
            dst = out[:, lo - a + off:lo - a + off + s1 - s0]
            dst[...] = self._data[:, s0:s1]
            valid = self._valid[s0:s1]
            if not valid.all():
                complete = False
                dst[:, ~valid] = 0.0
        return out, complete
