"""adapters.capture_timeline: indices continuous, gaps only from the overflow flag (length
from the ADC time jump, whole blocks), UTC = utc0 + index / fs, with callback times that
jitter the way PortAudio's JACK ADC time does (a scheduling delay >= 0 added)."""

from __future__ import annotations

import numpy as np
import pytest

from adapters.capture_timeline import Block, CaptureTimeline, RawBlock

FS = 48000
UTC_BASE_NS = 1_750_000_000_000_000_000


def _run(n: int, n_blocks: int, losses: dict[int, int], flag_late: set[int],
         spurious: set[int], max_delay_blocks: float, seed: int,
         dropped: dict[int, int] | None = None, drift_ppm: float = 0.0
         ) -> tuple[list[Block], list[int], CaptureTimeline]:
    """Simulate a host: block b (0-based, of those delivered) follows `losses[b]` lost
    blocks; the flag comes on it, or on the next block where b is in `flag_late`;
    `spurious` blocks carry a flag with nothing lost. Returns (blocks out, true index of
    each block's first frame, timeline)."""
    rng = np.random.default_rng(seed)
    tl = CaptureTimeline(FS)
    out: list[Block] = []
    true_idx: list[int] = []
    k = 0  # true frame index on the ADC's clock
    flags_due: set[int] = set()
    dropped = dropped or {}
    for b in range(n_blocks):
        k += losses.get(b, 0) * n
        if b in losses:
            flags_due.add(b + 1 if b in flag_late else b)
        k += dropped.get(b, 0)
        true_idx.append(k)
        delay = min(rng.exponential(0.15), max_delay_blocks) * n / FS
        adc = 10.0 + k / FS * (1 + drift_ppm * 1e-6) + delay
        stream_now = adc + 2 * n / FS
        now_ns = UTC_BASE_NS + int(round(stream_now * 1e9))
        data = np.full((2, n), float(k), np.float32)
        raw = RawBlock(n, adc, stream_now, now_ns, b in flags_due or b in spurious,
                       dropped.get(b, 0), data)
        out += tl.push(raw)
        k += n
    out += tl.flush()
    return out, true_idx, tl


def _check_exact(out: list[Block], true_idx: list[int], tl: CaptureTimeline) -> None:
    assert len(out) == len(true_idx)
    got = np.array([b.first_sample for b in out])
    want = np.array(true_idx) - true_idx[0]
    np.testing.assert_array_equal(got - got[0], want)
    utc0 = out[0].utc_ns - out[0].first_sample * 1e9 / FS
    for b in out:
        assert b.utc_ns == int(round(utc0)) + int(round(b.first_sample * 1e9 / FS))


@pytest.mark.parametrize("seed", range(5))
def test_jitter_alone_never_makes_a_gap(seed: int) -> None:
    out, true_idx, tl = _run(256, 2000, {}, set(), set(), max_delay_blocks=3.0, seed=seed)
    _check_exact(out, true_idx, tl)
    assert tl.counters.gaps == 0 and tl.counters.lost_frames == 0
    assert tl.counters.frames == 2000 * 256


@pytest.mark.parametrize("seed", range(5))
def test_flagged_losses_become_gaps_of_the_right_length_and_place(seed: int) -> None:
    losses = {300: 1, 700: 14, 1200: 2, 1500: 1}
    out, true_idx, tl = _run(1024, 2000, losses, flag_late={700, 1500}, spurious={900, 1000},
                             max_delay_blocks=0.45, seed=seed)
    _check_exact(out, true_idx, tl)
    c = tl.counters
    assert (c.xruns, c.gaps, c.lost_frames) == (6, 4, 18 * 1024)
    assert [b.lost_before for b in out if b.lost_before] == [1024, 14 * 1024, 2048, 1024]


@pytest.mark.parametrize("seed", range(5))
def test_heavy_jitter_gets_the_length_right_and_the_place_within_a_block(seed: int) -> None:
    """256-frame blocks delayed by up to two blocks: the frames lost are still exact; the
    gap may sit one block early or late when the delay is as large as the loss."""
    losses = {400: 56, 900: 3}
    out, true_idx, tl = _run(256, 1500, losses, flag_late={900}, spurious={1200},
                             max_delay_blocks=2.0, seed=seed)
    assert tl.counters.lost_frames == 59 * 256 and tl.counters.gaps == 2
    got = np.array([b.first_sample for b in out])
    err = (got - got[0]) - (np.array(true_idx) - true_idx[0])
    assert np.count_nonzero(err) <= 2 and np.all(np.abs(err) <= 3 * 256)


def test_queue_drops_are_exact_gaps() -> None:
    out, true_idx, tl = _run(512, 500, {}, set(), set(), 0.3, seed=1, dropped={100: 2048})
    _check_exact(out, true_idx, tl)
    assert (tl.counters.gaps, tl.counters.dropped_frames, tl.counters.xruns) == (1, 2048, 0)


def test_utc_advances_by_the_sample_count_and_drift_is_measured() -> None:
    out, true_idx, tl = _run(480, 6000, {}, set(), set(), 0.4, seed=3, drift_ppm=100.0)
    _check_exact(out, true_idx, tl)
    span_s = true_idx[-1] / FS
    # 100 ppm slow sample clock: the ADC mapping runs ahead of index / fs by 100e-6 * t
    assert tl.counters.drift_s == pytest.approx(100e-6 * span_s, abs=0.3 * 480 / FS)
    # sample 0 was at ADC time 10 s = UTC_BASE + 10 s; the mapping is the least delayed
    assert abs(out[0].utc_ns - (UTC_BASE_NS + 10e9)) < 0.05 * 480 / FS * 1e9


def test_blocks_come_out_one_block_late_after_the_first_lookahead() -> None:
    tl = CaptureTimeline(FS)
    n = 960
    got = []
    for b in range(10):
        adc = 1.0 + b * n / FS
        got.append(len(tl.push(RawBlock(n, adc, adc + 0.01, UTC_BASE_NS + int(adc * 1e9),
                                        False, 0, np.zeros((1, n), np.float32)))))
    assert got == [0, 0, 0, 3, 1, 1, 1, 1, 1, 1]  # lookahead 50 ms = 3 blocks, then 1
