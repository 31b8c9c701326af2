"""ArrayStream: ordering, gaps, duplicates, reordering, late chunks, restarts (no zenoh)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.types import AudioChunk
from adapters.wire import encode_chunk
from adapters.zenoh_source import ArrayStream

N = 960


def _p(i: int, m: int = 4, seq: int | None = None, fmt: str = "int16", base: int = 0) -> bytes:
    data = np.full((m, N), (i % 100) / 200.0, dtype=np.float32)
    return encode_chunk(AudioChunk("a", i if seq is None else seq, base + i * N, 0, 48000, data),
                        fmt)


def _firsts(ds: list) -> list[int]:
    return [d.chunk.first_sample // N for d in ds]


def test_in_order_stream_delivers_everything_immediately() -> None:
    s = ArrayStream("a", expected_channels=4, expected_fs=48000)
    out = []
    for i in range(10):
        got = s.feed(_p(i), float(i))
        assert len(got) == 1 and got[0].available_s == float(i)
        out += got
    assert _firsts(out) == list(range(10))
    assert out[0].new_stream and not any(d.new_stream for d in out[1:])
    c = s.counters
    assert (c.received, c.delivered, c.gaps, c.duplicates, c.reordered, c.late) == (10, 10, 0, 0,
                                                                                    0, 0)


def test_rejections_counted_by_field() -> None:
    s = ArrayStream("a", expected_channels=4, expected_fs=48000)
    s.feed(b"garbage", 0.0)
    s.feed(b"XXXX" + _p(0)[4:], 0.0)
    s.feed(_p(0, m=3), 0.0)
    hdr = bytearray(_p(0))
    hdr[8:12] = (44100).to_bytes(4, "little")
    s.feed(bytes(hdr), 0.0)
    bad = bytearray(_p(0, fmt="float32"))
    bad[40:44] = np.array([np.nan], "<f4").tobytes()
    s.feed(bytes(bad), 0.0)
    assert s.counters.rejected == {"length": 1, "magic": 1, "channels": 1, "fs": 1, "samples": 1}
    assert _firsts(s.feed(_p(0), 1.0)) == [0]  # still accepts good chunks afterwards


def test_duplicates_dropped_and_counted() -> None:
    s = ArrayStream("a")
    out = []
    for i in [0, 1, 1, 2, 0, 3, 3]:
        out += s.feed(_p(i), 0.0)
    assert _firsts(out) == [0, 1, 2, 3]
    assert s.counters.duplicates == 3


def test_reordered_chunks_put_back_in_order() -> None:
    s = ArrayStream("a")
    out = []
    for t, i in enumerate([0, 2, 1, 3, 5, 4]):
        out += s.feed(_p(i), float(t))
    assert _firsts(out) == [0, 1, 2, 3, 4, 5]
    assert s.counters.reordered == 2 and s.counters.gaps == 0
    two = next(d for d in out if d.chunk.first_sample == 2 * N)
    assert two.arrival_s == 1.0 and two.available_s == 2.0  # waited for chunk 1


def test_gap_declared_when_reorder_window_exceeded_then_late_chunk() -> None:
    s = ArrayStream("a", reorder_frames=3 * N)
    out = []
    for i in [0, 1, 3]:  # chunk 2 missing: 3 waits (within 3 chunks of the hole)
        out += s.feed(_p(i), 0.0)
    assert _firsts(out) == [0, 1]
    out += s.feed(_p(4), 0.0)
    assert _firsts(out) == [0, 1]
    out += s.feed(_p(5), 0.0)  # now 3 * N + N frames ahead of the hole: give it up
    assert _firsts(out) == [0, 1, 3, 4, 5]
    assert out[2].gap_frames == N and out[3].gap_frames == 0
    out += s.feed(_p(106), 0.0)  # far ahead: a gap at once, no waiting
    assert _firsts(out)[-1] == 106 and out[-1].gap_frames == 100 * N
    assert (s.counters.gaps, s.counters.gap_frames, s.counters.reordered) == (2, 101 * N, 0)
    assert s.feed(_p(100), 0.0) == [] and s.feed(_p(60), 0.0) == []  # < 1 s back: late
    assert s.counters.late == 2


def test_flush_releases_waiting_chunks_after_timeout() -> None:
    s = ArrayStream("a", reorder_timeout_s=0.1)
    s.feed(_p(0), 0.0)
    assert s.feed(_p(2), 0.01) == []
    assert s.flush(0.05) == []
    got = s.flush(0.2)
    assert _firsts(got) == [2] and got[0].gap_frames == N and s.counters.gaps == 1


def test_restart_when_first_sample_goes_back() -> None:
    s = ArrayStream("a", restart_frames=48000)
    out = []
    for i in range(200, 205):
        out += s.feed(_p(i, seq=i), 0.0)
    out += s.feed(_p(0, seq=0), 1.0)  # seq 0 at frame 0: the node started again
    out += s.feed(_p(1, seq=1), 1.0)
    assert _firsts(out) == [200, 201, 202, 203, 204, 0, 1]
    assert out[5].new_stream and s.counters.restarts == 1
    # going back more than restart_frames with a non-zero seq is a restart too
    s2 = ArrayStream("a", restart_frames=48000)
    for i in range(100, 103):
        s2.feed(_p(i), 0.0)
    got = s2.feed(_p(3, seq=9), 0.0)  # 97 chunks = 93120 frames back > 48000
    assert got and got[0].new_stream and s2.counters.restarts == 1


@settings(max_examples=100, deadline=None)
@given(st.permutations(list(range(12))), st.lists(st.integers(0, 11), max_size=6))
def test_any_arrival_order_delivers_each_chunk_at_most_once_in_order(
        order: list[int], dups: list[int]) -> None:
    s = ArrayStream("a", reorder_frames=4 * N)
    out = []
    for t, i in enumerate([0, *[j + 1 for j in order], *[d + 1 for d in dups]]):
        out += s.feed(_p(i, seq=i + 1000), float(t))
    out += s.flush(1e9, force=True)
    f = _firsts(out)
    assert f == sorted(f) and len(set(f)) == len(f)
    c = s.counters
    assert c.delivered == len(f)
    assert c.delivered + c.duplicates + c.late == c.received
