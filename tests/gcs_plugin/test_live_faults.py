"""Live runner over a real zenoh session on loopback: results and every fault.

Each fault test checks that the runner is alive afterwards, that the fault
shows in its own counter, and that tracking resumed (steps after the fault are
localized and the track confirmed again). The expected estimates come from the
same pipeline fed in-process (`build_pipeline`), so the live path must equal it.
"""

from __future__ import annotations

import struct
import time
import tomllib
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from polling import wait_until

from adapters.types import AudioChunk
from adapters.wire import encode_chunk
from adapters.zenoh_config import loopback_pair, open_session
from adapters.zenoh_publisher import MicNodePublisher
from gcs_plugin.app.config import EXAMPLE_TOML, SiteConfig, parse_config
from gcs_plugin.app.live import LiveRunner, build_pipeline
from gcs_plugin.cues.cue_sink import LoggingCueSink
from gcs_plugin.cues.track_publisher import TrackListener

FS = 48000
N = 960
SECONDS = 4


def _config() -> SiteConfig:
    doc = tomllib.loads(EXAMPLE_TOML)
    doc.pop("mavlink")
    return parse_config(doc, "example")


def _plane_wave(seconds: float, seed: int = 1) -> np.ndarray:
    """(4, N) noise source with per-mic integer delays plus a little sensor noise."""
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    s = rng.standard_normal(n + 64, dtype=np.float32) * 0.1
    delays = [10, 14, 19, 12]
    x = np.stack([s[d:d + n] for d in delays])
    x += 0.005 * rng.standard_normal(x.shape, dtype=np.float32)
    return (np.round(x * 32768) / 32768).astype(np.float32)  # int16-exact


class Rig:
    """A runner, a zenoh peer for injection, a mic node publisher and a track listener."""

    def __init__(self) -> None:
        self.cfg = _config()
        lis, con = loopback_pair()
        self.runner = LiveRunner(self.cfg, zenoh=lis, sink=LoggingCueSink())
        self.runner.start()
        self.tx = open_session(con)
        self.listener = TrackListener(self.tx, "lab")
        self.geometry = self.cfg.arrays[0].geometry
        assert self.geometry is not None
        self.audio = _plane_wave(SECONDS)
        self.t0_ns = 0
        self.pub = self.new_publisher()
        ref = build_pipeline(self.geometry, self.cfg.models, self.cfg.arrays[0].full_scale_pa)
        self.reference = {}
        for i in range(self.audio.shape[1] // N):
            for s in ref.push(self.chunk(i)):
                self.reference[round(s.t_k, 6)] = s.estimate.p

    def new_publisher(self) -> MicNodePublisher:
        self.t0_ns += 10**12  # a (re)started node reads a later capture clock
        pub = MicNodePublisher(self.tx, "lab", self.geometry)  # type: ignore[arg-type]
        wait_until(lambda: self.c()["appeared"] >= 1)
        time.sleep(0.1)
        return pub

    def chunk(self, i: int, base: int = 0, seq: int | None = None) -> AudioChunk:
        j = i % (self.audio.shape[1] // N)
        return AudioChunk("rig1", i if seq is None else seq, base + i * N, self.t0_ns + i, FS,
                          self.audio[:, j * N:(j + 1) * N])

    def send(self, indices: list[int] | range, **kw: Any) -> None:
        for i in indices:
            self.pub.publish_chunk(self.chunk(i, **kw))

    def c(self) -> dict[str, Any]:
        return self.runner.counters()["arrays"]["rig1"]

    def steps(self) -> list[dict[str, Any]]:
        return self.listener.snapshot()

    def settle(self, n_delivered: int) -> None:
        assert wait_until(lambda: self.c()["delivered"] >= n_delivered), self.c()
        n0 = -1
        while n0 != len(self.steps()):  # until the listener stops growing
            n0 = len(self.steps())
            time.sleep(0.15)

    def close(self) -> None:
        self.pub.close()
        self.listener.close()
        self.runner.close()
        self.tx.close()


@pytest.fixture()
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def _assert_matches_reference(rig: Rig, msgs: list[dict[str, Any]]) -> int:
    n = 0
    for m in msgs:
        if m["estimate"] is None:
            continue
        ref = rig.reference[round(m["t_k"], 6)]
        np.testing.assert_allclose(m["estimate"], ref, atol=1e-9, rtol=0)
        n += 1
    return n


def _resumed(msgs: list[dict[str, Any]], last: int = 5) -> bool:
    tail = msgs[-last:]
    return len(tail) == last and all(m["localized"] and m["status"] == "confirmed" for m in tail)


def test_clean_stream_matches_in_process_pipeline(rig: Rig) -> None:
    rig.send(range(SECONDS * 50))
    rig.settle(SECONDS * 50)
    msgs = rig.steps()
    assert len(msgs) == len(rig.reference) == rig.c()["steps"]
    assert _assert_matches_reference(rig, msgs) == len(msgs)
    assert _resumed(msgs)
    assert msgs[-1]["key"] == f"cuas/lab/tracks/rig1-{msgs[-1]['track_id']}"
    lat = rig.c()["latency_ms"]
    assert lat["n"] == len(msgs) and lat["p50"] > 0


def test_malformed_payloads_each_counted(rig: Rig) -> None:
    rig.send(range(0, 40))
    good = encode_chunk(rig.chunk(40))
    bad_magic = b"XXXX" + good[4:]
    three = encode_chunk(AudioChunk("rig1", 40, 40 * N, 0, FS, rig.audio[:3, :N]))
    rate = bytearray(good)
    struct.pack_into("<I", rate, 8, 44100)
    nan = bytearray(encode_chunk(rig.chunk(40), "float32"))
    struct.pack_into("<f", nan, 40 + 4 * 5, float("nan"))
    inf = bytearray(encode_chunk(rig.chunk(40), "float32"))
    struct.pack_into("<f", inf, 40 + 4 * 9, float("-inf"))
    for p in (bad_magic, three, bytes(rate), bytes(nan), bytes(inf), good[:100]):
        rig.pub.publish_raw(p)
    rig.send(range(40, 200))
    rig.settle(200)
    c = rig.c()
    assert c["rejected"] == {"magic": 1, "channels": 1, "fs": 1, "samples": 2, "length": 1}
    assert c["gaps"] == 0 and c["delivered"] == 200
    msgs = rig.steps()
    assert _assert_matches_reference(rig, msgs) == len(msgs) == len(rig.reference)
    assert _resumed(msgs)


@pytest.fixture(scope="module")
def shared_rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


_state = {"next": 0}


@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(st.binary(max_size=200),
                          st.tuples(st.integers(0, 7719)).map(lambda t: ("cut", t[0]))),
                min_size=1, max_size=5))
def test_random_bytes_and_truncations_never_stop_the_runner(shared_rig: Rig,
                                                           junk: list[Any]) -> None:
    rig = shared_rig
    before = rig.c()
    i0 = _state["next"]
    rig.send(range(i0, i0 + 3))
    full = encode_chunk(rig.chunk(i0 + 3))
    for j in junk:
        rig.pub.publish_raw(full[:j[1]] if isinstance(j, tuple) else j)
    rig.send(range(i0 + 3, i0 + 6))
    _state["next"] = i0 + 6
    assert wait_until(lambda: rig.c()["delivered"] == before["delivered"] + 6), rig.c()
    after = rig.c()
    assert after["received"] - before["received"] == 6 + len(junk)
    assert after["rejected_total"] - before["rejected_total"] == len(junk)
    assert after["gaps"] == 0 and after["handler_errors"] == 0


def test_duplicated_and_reordered_chunks(rig: Rig) -> None:
    order = list(range(0, 30)) + [31, 30, 30, 32, 34, 33, 29] + list(range(35, 200)) + [100]
    rig.send(order)
    rig.settle(200)
    c = rig.c()
    assert c["duplicates"] == 3 and c["reordered"] == 2 and c["gaps"] == 0
    assert c["delivered"] == 200
    msgs = rig.steps()
    assert _assert_matches_reference(rig, msgs) == len(msgs) == len(rig.reference)
    assert _resumed(msgs)


def test_two_second_gap_coasts_then_resumes(rig: Rig) -> None:
    idx = list(range(0, 40)) + list(range(140, 200))  # chunks 40..139 (2 s) never arrive
    rig.send(idx)
    rig.settle(len(idx))
    c = rig.c()
    assert c["gaps"] == 1 and c["gap_frames"] == 100 * N
    assert c["gap_steps"] >= 20 and c["stream_resets"] == 0
    msgs = rig.steps()
    gap_msgs = [m for m in msgs if m["gap"]]
    assert all(not m["localized"] and m["estimate"] is None for m in gap_msgs)
    assert c["localized"] + c["gap_steps"] == c["steps"]
    # steps clear of the gap are the reference's
    assert _assert_matches_reference(rig, [m for m in msgs if m["t_k"] < 0.7]) > 0
    assert _resumed(msgs)


def test_publisher_restart_is_a_new_stream(rig: Rig) -> None:
    rig.send(range(0, 100))
    rig.settle(100)
    rig.pub.close()
    assert wait_until(lambda: rig.c()["disappeared"] == 1)
    rig.pub = rig.new_publisher()  # a restarted node: frame 0 and seq 0 again
    assert wait_until(lambda: rig.c()["appeared"] == 2)
    n0 = len(rig.steps())
    rig.send(range(0, 150))
    rig.settle(250)
    c = rig.c()
    assert c["restarts"] == 1 and c["stream_resets"] == 1 and c["disappeared"] == 1
    assert c["duplicates"] == 0 and c["late"] == 0
    after = rig.steps()[n0:]
    assert after[0]["t_k"] == pytest.approx(rig.steps()[0]["t_k"])
    assert _assert_matches_reference(rig, after) == len(after)  # the new stream starts fresh
    assert _resumed(after)


def test_publisher_disappears_and_comes_back_where_it_was(rig: Rig) -> None:
    rig.send(range(0, 60))
    rig.settle(60)
    rig.pub.close()
    assert wait_until(lambda: rig.c()["disappeared"] == 1)
    time.sleep(0.3)
    rig.pub = rig.new_publisher()
    assert wait_until(lambda: rig.c()["appeared"] == 2)
    rig.send(range(110, 200))  # resumes 1 s later on its stream: a gap, not a restart
    rig.settle(150)
    c = rig.c()
    assert c["restarts"] == 0 and c["gaps"] == 1 and c["gap_frames"] == 50 * N
    assert c["handler_errors"] == 0 and c["pipeline_errors"] == 0
    assert _resumed(rig.steps())
