"""ZenohSource's one handler thread, its drain at close and per-array subscriptions, over a
real zenoh session on loopback."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from polling import wait_until

from adapters.types import ArrayGeometry, AudioChunk
from adapters.zenoh_publisher import MicNodePublisher
from adapters.zenoh_source import Delivery, SourceArray, ZenohSource

POS = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
IDS = ("rig1", "rig2")
N_CHUNKS = 30


class _SlowSink:
    """Records (array, first_sample, thread name) of every delivery, taking `delay_s` each."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.items: list[tuple[str, int, str]] = []
        self.lock = threading.Lock()

    def __call__(self, g: ArrayGeometry, d: Delivery) -> None:
        time.sleep(self.delay_s)
        with self.lock:
            self.items.append((g.array_id, d.chunk.first_sample,
                               threading.current_thread().name))


def _burst(tx, ids: tuple[str, ...] = IDS) -> list[MicNodePublisher]:
    """N_CHUNKS chunks of each array, put as fast as zenoh takes them."""
    pubs = [MicNodePublisher(tx, "lab", ArrayGeometry(POS, 48000, i)) for i in ids]
    data = np.zeros((4, 960), dtype=np.float32)
    for k in range(N_CHUNKS):
        for p in pubs:
            p.publish_chunk(AudioChunk(p.geometry.array_id, k, k * 960, 0, 48000, data))
    return pubs


def _source(rx, sink: _SlowSink, **kw) -> ZenohSource:
    return ZenohSource(rx, "lab", [SourceArray(i, ArrayGeometry(POS, 48000, i)) for i in IDS],
                       sink, **kw)


def test_one_handler_thread_in_order_and_the_drain_at_close_clears_the_backlog(
        zenoh_pair: tuple) -> None:
    rx, tx = zenoh_pair
    sink = _SlowSink(0.01)  # 60 deliveries: 0.6 s of handler time, far behind the burst
    src = _source(rx, sink)
    src.start()
    time.sleep(0.3)
    pubs = _burst(tx)
    assert wait_until(lambda: all(c["arrived"] == N_CHUNKS for c in src.counters().values()))
    assert len(sink.items) < 2 * N_CHUNKS  # still behind when the stop comes
    src.close(drain_s=5.0)
    counters = src.counters()
    assert all(counters[i]["unprocessed_at_stop"] == 0 for i in IDS)
    assert {name for _, _, name in sink.items} == {"cuas-src-handler"}
    for i in IDS:
        assert [fs for a, fs, _ in sink.items if a == i] == [k * 960 for k in range(N_CHUNKS)]
    for p in pubs:
        p.close()


def test_without_a_drain_the_backlog_is_counted_unprocessed(
        zenoh_pair: tuple) -> None:
    rx, tx = zenoh_pair
    sink = _SlowSink(0.02)
    src = _source(rx, sink)
    src.start()
    time.sleep(0.3)
    pubs = _burst(tx)
    assert wait_until(lambda: all(c["arrived"] == N_CHUNKS for c in src.counters().values()))
    src.close(drain_s=0.0)
    counters = src.counters()
    handled = {i: sum(1 for a, _, _ in sink.items if a == i) for i in IDS}
    for i in IDS:  # every chunk that arrived was either handled or counted
        assert counters[i]["unprocessed_at_stop"] > 0
        assert handled[i] + counters[i]["unprocessed_at_stop"] == N_CHUNKS
    for p in pubs:
        p.close()


@pytest.mark.parametrize("arrays_only", [False, True])
def test_arrays_only_takes_only_the_configured_arrays_off_zenoh(
        zenoh_pair: tuple, arrays_only: bool) -> None:
    rx, tx = zenoh_pair
    sink = _SlowSink(0.0)
    src = ZenohSource(rx, "lab", [SourceArray("rig1", ArrayGeometry(POS, 48000, "rig1"))],
                      sink, arrays_only=arrays_only)
    src.start()
    time.sleep(0.3)
    pubs = _burst(tx, ("rig1", "other"))
    assert wait_until(lambda: src.counters()["rig1"]["arrived"] == N_CHUNKS)
    time.sleep(0.2)
    unknown = src.site_counters()["unknown_array"]
    assert unknown == (0 if arrays_only else N_CHUNKS)
    src.close(drain_s=2.0)
    assert len(sink.items) == N_CHUNKS
    for p in pubs:
        p.close()
