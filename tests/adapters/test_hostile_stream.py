"""Hostile stream suite (issue 19): a second zenoh peer on loopback attacks a live runner.

One process holds three real zenoh sessions: the runner (listening on 127.0.0.1), the
real mic node and the attacker (each a peer connected to it). The real node plays 4 s
of a plane wave in real time (200 chunks of 20 ms); the attacker acts during the play.
Each attack must leave >= 90 % of the clean run's confirmed steps and the runner's own
p99 added latency under 100 ms (or, on a machine too loaded for the clean run itself to
reach that, under 1.5 x the clean run's p99). The clean run is measured once in this
module, on the same machine, by the same code.
"""

from __future__ import annotations

import os
import random
import sys
import threading
import time
import tomllib
import traceback
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
from polling import wait_until

from adapters.types import ArrayGeometry, AudioChunk
from adapters.wire import encode_chunk
from adapters.zenoh_config import loopback_pair, open_session
from adapters.zenoh_keys import audio_key
from adapters.zenoh_publisher import MicNodePublisher
from adapters.zenoh_source import Delivery, SourceArray, ZenohSource
from gcs_plugin.app.config import EXAMPLE_TOML, SiteConfig, parse_config
from gcs_plugin.app.live import LiveRunner
from gcs_plugin.cues.cue_sink import LoggingCueSink

FS = 48000
N = 960
SECONDS = 4
CHUNKS = SECONDS * FS // N
FLOOD_RSS_BOUND_MIB = 256
"""A 5 s flood of 1 s chunks may raise this process's RSS by at most this (docs/live.md)."""


def _config() -> SiteConfig:
    doc = tomllib.loads(EXAMPLE_TOML)
    doc.pop("mavlink")
    return parse_config(doc, "example")


def _plane_wave(seconds: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    s = rng.standard_normal(n + 64, dtype=np.float32) * 0.1
    x = np.stack([s[d:d + n] for d in (10, 14, 19, 12)])
    x += 0.005 * rng.standard_normal(x.shape, dtype=np.float32)
    return (np.round(x * 32768) / 32768).astype(np.float32)


def _rss_mib() -> float:
    with open(f"/proc/{os.getpid()}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


def _worker_stacks() -> str:
    """The source worker threads' stacks (for a failure message)."""
    names = {t.ident: t.name for t in threading.enumerate()}
    return "\n".join(f"{names[i]}:\n{''.join(traceback.format_stack(f))}"
                     for i, f in sys._current_frames().items()
                     if names.get(i, "").startswith("cuas-src"))


AUDIO = _plane_wave(SECONDS)


class Rig:
    """Runner + real node + attacker, each its own zenoh session on loopback."""

    def __init__(self) -> None:
        self.cfg = _config()
        self.geometry = self.cfg.arrays[0].geometry
        assert self.geometry is not None
        lis, con = loopback_pair()
        self.steps: list[tuple[float, str]] = []  # (wall time, status) per published step
        self.runner = LiveRunner(self.cfg, zenoh=lis, sink=LoggingCueSink(),
                                 on_step=lambda a, s, m: self.steps.append(
                                     (time.monotonic(), m["status"])))
        self.runner.start()
        self.tx = open_session(con)
        self.atk = open_session(con)
        self.node = MicNodePublisher(self.tx, "lab", self.geometry)
        self.attacker = MicNodePublisher(self.atk, "lab", self.geometry)
        self.raw = self.atk.declare_publisher(audio_key("lab", "rig1"),
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: self.c()["appeared"] >= 2)
        time.sleep(0.2)

    def c(self) -> dict[str, Any]:
        return self.runner.counters()["arrays"]["rig1"]

    def play(self, on_chunk: Callable[[int], None] | None = None,
             audio: np.ndarray = AUDIO, first_sample: int = 0) -> None:
        self.node.play(audio, first_sample=first_sample, on_chunk=on_chunk)

    def settle(self, delivered: int) -> dict[str, Any]:
        assert wait_until(lambda: self.c()["delivered"] >= delivered), (self.c(), _worker_stacks())
        time.sleep(0.3)
        return self.c()

    def spoof(self, payload: bytes, sn: int) -> None:
        """Put `payload` claiming to be the real node (a copied zenoh source id)."""
        self.raw.put(payload, source_info=zenoh.SourceInfo(self.node.source_id, sn))

    def close(self) -> None:
        self.node.close()
        self.attacker.close()
        self.raw.undeclare()
        self.runner.close()
        self.tx.close()
        self.atk.close()


@pytest.fixture()
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


@pytest.fixture(scope="module")
def clean() -> dict[str, Any]:
    r = Rig()
    try:
        r.play()
        c = r.settle(CHUNKS)
    finally:
        r.close()
    assert c["confirmed_steps"] >= 20, c
    return c


def _p99_bound(clean: dict[str, Any]) -> float:
    return max(100.0, 1.5 * clean["latency_ms"]["p99"])


def _holds(c: dict[str, Any], clean: dict[str, Any], what: str) -> None:
    ratio = c["confirmed_steps"] / clean["confirmed_steps"]
    p99 = c["latency_ms"]["p99"]
    print(f"{what}: confirmed {c['confirmed_steps']}/{clean['confirmed_steps']} "
          f"= {ratio:.2f}, p99 {p99} ms (clean {clean['latency_ms']['p99']} ms)")
    assert ratio >= 0.9, c
    assert p99 < _p99_bound(clean), c
    assert c["handler_errors"] == 0 and c["pipeline_errors"] == 0, c


def test_restart_spoof_from_a_second_peer_is_foreign(rig: Rig, clean: dict[str, Any]) -> None:
    sent = []

    def attack(i: int) -> None:  # 20 chunks at frame 0, seq 0, distinct capture times
        if i % 10 == 0 and len(sent) < 20:
            rig.attacker.publish_chunk(AudioChunk("rig1", 0, 0, time.time_ns(), FS,
                                                  AUDIO[:, :N]))
            sent.append(i)

    rig.play(attack)
    c = rig.settle(CHUNKS)
    assert len(sent) == 20
    assert c["foreign"] == 20 and c["restarts"] == 0 and c["stream_resets"] == 0, c
    _holds(c, clean, "restart spoof")


def test_hijack_one_chunk_ahead_is_foreign(rig: Rig, clean: dict[str, Any]) -> None:
    silent = np.zeros((4, N), dtype=np.float32)

    def attack(i: int) -> None:  # chunk i has been sent: the attacker sends chunk i+1, silent
        rig.attacker.publish_chunk(AudioChunk("rig1", i, i * N, time.time_ns(), FS, silent))

    rig.play(attack)
    c = rig.settle(CHUNKS)
    assert c["foreign"] == CHUNKS and c["late"] == 0 and c["delivered"] == CHUNKS, c
    _holds(c, clean, "hijack")


def test_far_jump_from_a_second_peer_is_foreign(rig: Rig, clean: dict[str, Any]) -> None:
    def attack(i: int) -> None:
        if i in (40, 60, 80, 100, 120):
            rig.attacker.publish_chunk(AudioChunk("rig1", i, (1 << 62) - 10 * N + i, 0, FS,
                                                  AUDIO[:, :N]))

    rig.play(attack)
    c = rig.settle(CHUNKS)
    assert c["foreign"] == 5 and c["jumps"] == 0 and c["stream_resets"] == 0, c
    _holds(c, clean, "far jump")


def test_bit_flips_with_a_copied_source_id_fail_the_crc(rig: Rig,
                                                        clean: dict[str, Any]) -> None:
    rnd = random.Random(7)
    flips = []

    def attack(i: int) -> None:  # ~104 copies of real chunks, one byte of seq/utc/first flipped
        if len(flips) < 104 and i < CHUNKS - 1:
            p = bytearray(encode_chunk(AudioChunk("rig1", i, i * N, time.time_ns(), FS,
                                                  AUDIO[:, i * N:(i + 1) * N]), version=2))
            pos = rnd.choice(list(range(16, 36)))  # first_sample 16..24, utc 24..32, seq 32..36
            p[pos] ^= 1 << rnd.randrange(8)
            rig.spoof(bytes(p), len(flips) + 1)
            flips.append(pos)

    rig.play(attack)
    c = rig.settle(CHUNKS)
    assert len(flips) == 104
    # the CRC rejects each; a flip that pushes first_sample past 2^62 fails that check first
    assert c["rejected_total"] == 104 and c["rejected"]["crc"] >= 100, c
    assert set(c["rejected"]) <= {"crc", "first_sample"} and c["restarts"] == 0, c
    assert c["delivered"] == CHUNKS and c["late"] == 0, c
    assert c["stream_resets"] == 0 and c["foreign"] == 0, c
    _holds(c, clean, "bit flips")


def test_v1_chunks_still_work_and_are_counted_unchecked(rig: Rig,
                                                       clean: dict[str, Any]) -> None:
    rig.node.wire_version = 1
    rig.play()
    c = rig.settle(CHUNKS)
    assert c["unchecked"] == CHUNKS and c["rejected_total"] == 0, c
    _holds(c, clean, "v1 node")


def test_forward_jump_resets_once_not_per_missing_step(rig: Rig, clean: dict[str, Any]) -> None:
    half = AUDIO.shape[1] // 2
    rig.play(audio=AUDIO[:, :half])
    before = rig.settle(CHUNKS // 2)
    rig.play(audio=AUDIO[:, half:], first_sample=half + 30 * FS)  # 30 s ahead
    c = rig.settle(CHUNKS)
    assert c["jumps"] == 1 and c["stream_resets"] == 1 and c["gaps"] == 0, c
    # coasting through 30 s would cost ~300 steps; a reset costs none of them
    assert c["steps"] <= clean["steps"] + 2 and c["gap_steps"] <= 2, c
    assert c["steps"] - before["steps"] >= 0.8 * clean["steps"] / 2 - 5, c
    p99 = c["latency_ms"]["p99"]
    print(f"forward jump 30 s: steps {c['steps']} (clean {clean['steps']}), p99 {p99} ms")
    assert p99 < _p99_bound(clean), c


def test_flood_of_big_chunks_bounded_and_recovers(rig: Rig, clean: dict[str, Any]) -> None:
    big = np.zeros((4, FS), dtype=np.float32)  # 1 s chunks, 384 KB each (int16)
    huge = encode_chunk(AudioChunk("rig1", 0, 0, 0, FS, np.zeros((4, 1 << 20), np.float32)))
    stop = threading.Event()
    sent = [0]
    window: dict[str, float] = {}

    def flood() -> None:
        window["start"] = time.monotonic()
        k = 0
        while time.monotonic() - window["start"] < 5.0:
            if k % 8 == 7:
                rig.attacker.publish_raw(huge)  # a 2^20-frame chunk (8 MiB)
            else:
                rig.attacker.publish_chunk(AudioChunk("rig1", k, k * FS, 0, FS, big))
            rig.spoof(huge, k + 1)  # with the real node's id: too big, dropped uncopied
            k += 1
        sent[0] = k
        window["end"] = time.monotonic()

    rss0 = _rss_mib()
    peak = [rss0]

    def sample_rss() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_mib())
            time.sleep(0.05)

    sampler = threading.Thread(target=sample_rss, daemon=True)
    sampler.start()
    flooder = threading.Thread(target=flood, daemon=True)
    audio = np.concatenate([AUDIO, AUDIO], axis=1)  # 8 s: flood from 1 s to 6 s
    threading.Timer(1.0, flooder.start).start()
    rig.play(audio=audio)
    flooder.join()
    c = rig.settle(2 * CHUNKS)
    stop.set()
    sampler.join()
    grew = peak[0] - rss0
    after = [(t, s) for t, s in rig.steps if t >= window["end"]]
    first_confirmed = next(t for t, s in after if s == "confirmed") - window["end"]
    print(f"flood: {sent[0]} x (1 s chunk or 2^20 frames) + {sent[0]} spoofed 2^20 in 5 s, "
          f"RSS {rss0:.0f} -> peak {peak[0]:.0f} MiB (+{grew:.0f}), first confirmed step "
          f"{first_confirmed * 1e3:.0f} ms after the end, counters foreign {c['foreign']} "
          f"too_big {c['too_big']} queue_bytes_dropped {c['queue_bytes_dropped']}")
    assert sent[0] > 20
    assert c["too_big"] == sent[0], c  # the spoofed 8 MiB payloads
    assert c["foreign"] == sent[0], c
    assert c["delivered"] == 2 * CHUNKS and c["queue_bytes_dropped"] == 0, c
    assert grew < FLOOD_RSS_BOUND_MIB, (rss0, peak[0])
    assert first_confirmed < 1.0
    assert c["confirmed_steps"] >= 0.9 * 2 * clean["confirmed_steps"], c


def test_unknown_array_ids_counted_and_bounded(rig: Rig) -> None:
    pubs = [rig.atk.declare_publisher(audio_key("lab", f"ghost{i}"),
                                      congestion_control=zenoh.CongestionControl.BLOCK)
            for i in range(40)]
    time.sleep(0.3)
    payload = encode_chunk(AudioChunk("x", 0, 0, 0, FS, AUDIO[:, :N]))
    for _ in range(5):
        for p in pubs:
            p.put(payload)
    assert wait_until(lambda: rig.runner.counters()["totals"]["unknown_array"] == 200), \
        rig.runner.counters()["totals"]["unknown_array"]
    t = rig.runner.counters()["totals"]
    assert len(t["unknown_array_ids"]) == 16 and rig.c()["arrived"] == 0
    for p in pubs:
        p.undeclare()


def test_junk_and_foreign_info_while_geometry_unknown() -> None:
    """No configured geometry: junk is counted at once, held bytes are capped, and the
    geometry comes from the owner's `info` only (a second node says M=48)."""
    lis, con = loopback_pair()
    rx, tx, atk = open_session(lis), open_session(con), open_session(con)
    got: list[Delivery] = []
    src = ZenohSource(rx, "lab", [SourceArray("rig1")], lambda g, d: got.append(d),
                      hold_bytes=64 * 1024, info_retry_s=0.2, info_timeout_s=0.3)
    src.start()
    try:
        real = tx.declare_publisher(audio_key("lab", "rig1"),
                                    congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.3)
        rng = np.random.default_rng(3)
        good = [encode_chunk(AudioChunk("rig1", i, i * N, 0, FS, AUDIO[:, i * N:(i + 1) * N]),
                             version=2) for i in range(30)]
        for i, p in enumerate(good):
            real.put(p, source_info=zenoh.SourceInfo(real.id, i + 1))
            real.put(rng.bytes(200), source_info=zenoh.SourceInfo(real.id, 1000 + i))
        assert wait_until(lambda: src.counters()["rig1"]["received"] == 60), src.counters()
        c = src.counters()["rig1"]
        assert c["rejected_total"] == 30 and c["delivered"] == 0
        assert c["hold_bytes_dropped"] == 30 - (64 * 1024) // len(good[0])
        # the node now appears; a second node with M=48 appears as well
        g48 = ArrayGeometry(rng.uniform(-1, 1, (48, 3)), FS, "rig1")
        liar = MicNodePublisher(atk, "lab", g48)
        node = MicNodePublisher(tx, "lab", ArrayGeometry(np.array(
            [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]), FS, "rig1"))
        # the owner is the publisher of the first chunk: `real`, which has no queryable, so
        # no geometry is taken at all (neither reply names it)
        time.sleep(1.5)
        assert src.geometry("rig1") is None
        assert src.counters()["rig1"]["info_foreign"] >= 2
        liar.close()
        node.close()
    finally:
        src.close()
        rx.close()
        tx.close()
        atk.close()


def test_geometry_from_the_owners_info_only() -> None:
    lis, con = loopback_pair()
    rx, tx, atk = open_session(lis), open_session(con), open_session(con)
    src = ZenohSource(rx, "lab", [SourceArray("rig1")], lambda g, d: None,
                      info_retry_s=0.2, info_timeout_s=0.3)
    src.start()
    try:
        g4 = ArrayGeometry(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]), FS,
                           "rig1")
        node = MicNodePublisher(tx, "lab", g4)
        time.sleep(0.3)
        node.publish_chunk(AudioChunk("rig1", 0, 0, 0, FS, AUDIO[:, :N]))
        assert wait_until(lambda: src.owner("rig1") == node.source)
        liar = MicNodePublisher(atk, "lab", ArrayGeometry(
            np.random.default_rng(0).uniform(-1, 1, (48, 3)), FS, "rig1"))
        assert wait_until(lambda: src.geometry("rig1") is not None)
        geometry = src.geometry("rig1")
        assert geometry is not None and geometry.n_mics == 4
        liar.close()
        node.close()
    finally:
        src.close()
        rx.close()
        tx.close()
        atk.close()
