"""RingBuffer (slice-based copies) against a plain per-sample model: random writes with gaps,
overlaps, repeats and wrap-around, then every kind of read."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_plugin.loop.ring_buffer import RingBuffer


class _Model:
    """The last `cap` samples before `end`, per absolute index (what RingBuffer promises)."""

    def __init__(self, m: int, cap: int) -> None:
        self.m, self.cap = m, cap
        self.samples: dict[int, np.ndarray] = {}
        self.start: int | None = None
        self.end = 0

    def write(self, a: int, x: np.ndarray) -> None:
        if self.start is None:
            self.start = self.end = a
        if a + x.shape[1] <= self.end - self.cap:
            return
        for i in range(x.shape[1]):
            self.samples[a + i] = x[:, i]
        self.end = max(self.end, a + x.shape[1])
        self.start = min(self.start, a) if a >= self.end - self.cap else self.start

    def read(self, a: int, b: int) -> tuple[np.ndarray, bool]:
        oldest = max(self.end - self.cap, self.start or 0)
        out = np.zeros((self.m, b - a), np.float32)
        ok = True
        for i in range(a, b):
            if i >= oldest and i in self.samples:
                out[:, i - a] = self.samples[i]
            else:
                ok = False
        return out, ok


@pytest.mark.parametrize("seed", range(6))
def test_random_writes_and_reads_match_the_model(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m, cap = 3, int(rng.integers(50, 200))
    rb, model = RingBuffer(m, cap), _Model(m, cap)
    pos = int(rng.integers(0, 30))
    for _ in range(60):
        kind = rng.random()
        if kind < 0.15:
            pos += int(rng.integers(1, cap // 2))  # gap
        elif kind < 0.25:
            pos -= int(rng.integers(1, 20))  # overlap / repeat
        pos = max(pos, 0)
        n = int(rng.integers(1, cap + 20))
        x = rng.standard_normal((m, n)).astype(np.float32)
        rb.write(pos, x)
        model.write(pos, x)
        pos += n
        assert rb.end == model.end
        for _ in range(4):
            b = int(rng.integers(max(rb.end - 2 * cap, 1), rb.end + 1))
            a = int(rng.integers(max(b - cap - 10, 0), b))
            got, ok = rb.read(a, b)
            want, want_ok = model.read(a, b)
            assert ok == want_ok, (a, b)
            np.testing.assert_array_equal(got, want)
