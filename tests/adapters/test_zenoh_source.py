"""Publisher -> source over a real zenoh session on loopback (multicast scouting off)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from polling import wait_until

from adapters.types import ArrayGeometry
from adapters.zenoh_config import loopback_pair, open_session
from adapters.zenoh_publisher import MicNodePublisher
from adapters.zenoh_source import Delivery, SourceArray, ZenohSource

GEOM = ArrayGeometry(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]), 48000, "rig1")


def _audio(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.integers(-20000, 20000, size=(4, n)) / 32768.0).astype(np.float32)


@pytest.fixture()
def sessions() -> Iterator[tuple]:
    lis, con = loopback_pair()
    a = open_session(lis)
    b = open_session(con)
    yield a, b, con
    b.close()
    a.close()


class _Sink:
    def __init__(self) -> None:
        self.items: list[tuple[ArrayGeometry, Delivery]] = []
        self.lock = threading.Lock()

    def __call__(self, g: ArrayGeometry, d: Delivery) -> None:
        with self.lock:
            self.items.append((g, d))


def test_publish_receive_geometry_from_info_and_pacing(sessions: tuple) -> None:
    rx, tx, _ = sessions
    sink = _Sink()
    src = ZenohSource(rx, "lab", [SourceArray("rig1")], sink)
    src.start()
    pub = MicNodePublisher(tx, "lab", GEOM)
    assert wait_until(lambda: src.geometry("rig1") is not None)
    g = src.geometry("rig1")
    assert g is not None and g.fs == 48000
    np.testing.assert_array_equal(g.mic_positions, GEOM.mic_positions)
    audio = _audio(48000 // 2)
    stats = pub.play(audio, speed=1.0)
    # absolute schedule: 25 chunks of 20 ms take 0.5 s of wall time; lateness never adds up
    assert stats.chunks == 25 and stats.frames == 24000
    assert 0.5 - 1e-3 <= stats.wall_s <= 0.5 + stats.max_late_s + 0.05
    assert wait_until(lambda: len(sink.items) == 25)
    got = np.concatenate([d.chunk.data for _, d in sink.items], axis=1)
    np.testing.assert_array_equal(got, audio)
    c = src.counters()["rig1"]
    assert c["received"] == 25 and c["rejected_total"] == 0 and c["gaps"] == 0
    assert c["appeared"] == 1
    pub.close()
    assert wait_until(lambda: src.counters()["rig1"]["disappeared"] == 1)
    # the node comes back (a restart: frame 0, seq 0): new stream
    pub2 = MicNodePublisher(tx, "lab", GEOM)
    assert wait_until(lambda: src.counters()["rig1"]["appeared"] == 2)
    pub2.play(audio[:, :9600], speed=8.0)
    assert wait_until(lambda: len(sink.items) == 35)
    c = src.counters()["rig1"]
    assert c["restarts"] == 1 and sink.items[25][1].new_stream
    pub2.close()
    src.close()


def test_configured_geometry_checked_against_info(sessions: tuple) -> None:
    rx, tx, _ = sessions
    wrong = ArrayGeometry(GEOM.mic_positions * 2.0, 48000, "rig1")
    sink = _Sink()
    src = ZenohSource(rx, "lab", [SourceArray("rig1", wrong)], sink)
    src.start()
    pub = MicNodePublisher(tx, "lab", GEOM)
    assert wait_until(lambda: src.counters()["rig1"]["geometry_mismatch"] == 1)
    pub.play(_audio(1920), speed=8.0)
    assert wait_until(lambda: len(sink.items) == 2)
    assert sink.items[0][0] is wrong  # the configured geometry stays in force
    pub.close()
    src.close()


def test_wrong_channel_count_rejected_stream_keeps_going(sessions: tuple) -> None:
    rx, tx, _ = sessions
    sink = _Sink()
    src = ZenohSource(rx, "lab", [SourceArray("rig1", GEOM)], sink)
    src.start()
    three = ArrayGeometry(GEOM.mic_positions[:3], 48000, "rig1")
    bad = MicNodePublisher(tx, "lab", three)
    time.sleep(0.3)
    bad.play(_audio(1920)[:3], speed=8.0)
    bad.close()
    good = MicNodePublisher(tx, "lab", GEOM)
    time.sleep(0.2)
    good.play(_audio(1920), speed=8.0)
    assert wait_until(lambda: len(sink.items) == 2)
    c = src.counters()["rig1"]
    assert c["rejected"] == {"channels": 2} and c["delivered"] == 2
    good.close()
    src.close()
