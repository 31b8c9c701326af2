"""The live bench's one pacing thread (sim_harness.bench.live.play_all) on a real zenoh
session on loopback: every array gets every chunk, in order, from its own publisher."""

from __future__ import annotations

import threading
import time

import numpy as np

from adapters.types import ArrayGeometry
from adapters.wire import decode_payload
from adapters.zenoh_keys import audio_key, source_name
from adapters.zenoh_publisher import MicNodePublisher
from sim_harness.bench.live import FS, POS, play_all, synthetic_audio


def test_play_all_puts_each_chunk_on_every_array_in_real_time(zenoh_pair: tuple) -> None:
    rx, tx = zenoh_pair
    got: dict[str, list[tuple[bytes, str]]] = {}
    lock = threading.Lock()

    def on(sample) -> None:
        aid = str(sample.key_expr).split("/")[-2]
        info = sample.source_info
        with lock:
            got.setdefault(aid, []).append((sample.payload.to_bytes(),
                                            source_name(info.source_id)))

    sub = rx.declare_subscriber(audio_key("bench", "*"), on)
    pubs = [MicNodePublisher(tx, "bench", ArrayGeometry(np.array(POS), FS, f"a{i}"))
            for i in range(3)]
    time.sleep(0.5)
    stop = threading.Event()
    audio = synthetic_audio(0.2)  # 10 chunks, played in a loop
    threading.Timer(0.5, stop.set).start()
    stats = play_all(pubs, audio, stop)
    time.sleep(0.3)
    sub.undeclare()
    assert 20 <= stats.chunks <= 30 and stats.frames == stats.chunks * 960
    assert stats.max_late_s < 0.1
    for p in pubs:
        rows = got[p.geometry.array_id]
        assert len(rows) == stats.chunks
        assert {s for _, s in rows} == {p.source}  # each array's chunks from its publisher
        decoded = [decode_payload(b, array_id=p.geometry.array_id) for b, _ in rows]
        assert {d.version for d in decoded} == {2}
        chunks = [d.chunk for d in decoded]
        assert [c.seq for c in chunks] == list(range(stats.chunks))
        assert [c.first_sample for c in chunks] == [k * 960 for k in range(stats.chunks)]
        for k, c in enumerate(chunks):
            i = (k % 10) * 960
            np.testing.assert_allclose(c.data, audio[:, i:i + 960], atol=1 / 32768)
    assert got["a0"][5][0] == got["a2"][5][0]  # one encode per tick, shared
    for p in pubs:
        p.close()
