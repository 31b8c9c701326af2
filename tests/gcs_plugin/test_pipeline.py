"""Chunk-driven pipeline: chunking invariance, step grid, edges, gaps, latency bookkeeping."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from adapters.clock import Utc
from adapters.types import ArrayGeometry, AudioChunk
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.loop.pipeline import Pipeline, StepResult
from gcs_plugin.loop.policy import FixedPolicy, Policy
from gcs_plugin.loop.ring_buffer import RingBuffer
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import AcousticState, Action, TrackStatus

FS = 48_000
C = 343.0
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
GEOM = ArrayGeometry(RIG, FS, "rig1")
SRC = np.array([12.0, 9.0, 6.0])


def stream(seconds: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    pad = 8192
    S = np.fft.rfft(rng.standard_normal(n + pad))
    f = np.fft.rfftfreq(n + pad, 1 / FS)
    r = np.linalg.norm(RIG - SRC, axis=1)
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * rm / C), n + pad) / rm for rm in r])
    x = x[:, pad // 2: pad // 2 + n]
    return (0.3 * x / np.abs(x).max()).astype(np.float32)


def make_pipe(policy: Policy | None = None) -> Pipeline:
    ticks = itertools.count()
    return Pipeline(GEOM, AcousticStateExtractor(RIG, FS), policy or FixedPolicy(0.5, 1.0),
                    ClassicalLocalizer(GEOM, full_scale_pa=1.0), Tracker(),
                    clock=lambda: next(ticks) * 1e-3)


def feed(pipe: Pipeline, audio: np.ndarray, chunk: int, skip: tuple[int, int] | None = None,
         ) -> list[StepResult]:
    out: list[StepResult] = []
    for seq, a in enumerate(range(0, audio.shape[1], chunk)):
        b = min(a + chunk, audio.shape[1])
        if skip is not None and a < skip[1] and b > skip[0]:
            continue
        out += pipe.push(AudioChunk("rig1", seq, a, 0, FS, audio[:, a:b]))
    return out + pipe.flush()


def test_estimates_do_not_depend_on_chunking() -> None:
    audio = stream(2.5)
    runs = [feed(make_pipe(), audio, n) for n in (960, 336, audio.shape[1])]
    ref = runs[0]
    assert len(ref) == 24  # t_k = 0.1 .. 2.4 s
    for other in runs[1:]:
        assert [s.t_k for s in other] == [s.t_k for s in ref]
        np.testing.assert_array_equal(np.array([s.estimate.p for s in other]),
                                      np.array([s.estimate.p for s in ref]))
        assert [s.estimate.W for s in other] == [s.estimate.W for s in ref]
        assert [s.cues.Q for s in other] == [s.cues.Q for s in ref]
        np.testing.assert_array_equal(np.array([s.track.x for s in other]),
                                      np.array([s.track.x for s in ref]))


def test_step_grid_edges_and_latency() -> None:
    audio = stream(2.0)
    steps = feed(make_pipe(), audio, 960)
    tk = np.array([s.t_k for s in steps])
    assert tk[0] == pytest.approx(0.1)  # earliest t_k whose W_min probe fits (t=0.05 -> start 0)
    np.testing.assert_allclose(np.diff(tk), 0.1)
    assert tk[-1] == pytest.approx(1.9)
    W = np.array([s.estimate.W for s in steps])
    assert W[0] == pytest.approx(0.2)  # shrunk symmetrically at the stream start
    assert W[5] == pytest.approx(0.5)
    assert W[-1] == pytest.approx(0.2)  # shrunk at the end (flush)
    for s in steps:
        assert s.action == Action(0.5, 1.0)
        assert s.localized and not s.gap
        assert s.estimate.L_i > 0
        assert s.estimate.t_out == pytest.approx(s.t_k + s.estimate.W / 2 + s.estimate.L_i)
    dirs = np.array([s.estimate.p / np.linalg.norm(s.estimate.p) for s in steps])
    cosang = dirs @ (SRC / np.linalg.norm(SRC))
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 1.5
    assert steps[-1].track.status == TrackStatus.CONFIRMED


def test_gap_is_not_localized_and_tracker_coasts() -> None:
    audio = stream(3.0)
    steps = feed(make_pipe(), audio, 960, skip=(int(1.5 * FS), int(1.6 * FS)))
    by_t = {round(s.t_k, 3): s for s in steps}
    assert len(steps) == 29
    gap = [s for s in steps if s.gap]
    # windows of 0.5 s touching [1.5, 1.6) s: t_k in (1.25, 1.85)
    assert [round(s.t_k, 2) for s in gap] == [1.3, 1.4, 1.5, 1.6, 1.7, 1.8]
    for s in gap:
        assert not s.localized and np.all(np.isnan(s.estimate.p))
        assert s.track.status == TrackStatus.COASTING
    assert by_t[1.2].localized and by_t[1.9].localized
    assert by_t[2.0].track.status == TrackStatus.CONFIRMED


class StateRecorder(Policy):
    def __init__(self) -> None:
        self.states: list[AcousticState] = []

    def act(self, state: AcousticState) -> Action:
        self.states.append(state)
        return Action(W=2.0 if len(self.states) % 2 else 0.1, alpha=0.5)


def test_policy_sees_previous_xi_bar_and_long_windows_wait() -> None:
    audio = stream(4.0)
    pol = StateRecorder()
    pipe = make_pipe(pol)
    first = pipe.push(AudioChunk("rig1", 0, 0, 0, FS, audio[:, : int(1.2 * FS)]))
    # odd steps want W=2.0, shrunk about t_k to 2 t_k near the start: step 0.7 (W 1.4) needs
    # samples to 1.4 s and must wait (pending, not blocking); 0.2, 0.4, 0.6 take W=0.1
    assert [round(s.t_k, 2) for s in first] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    assert [round(s.estimate.W, 3) for s in first] == [0.2, 0.1, 0.6, 0.1, 1.0, 0.1]
    rest = pipe.push(AudioChunk("rig1", 1, int(1.2 * FS), 0, FS, audio[:, int(1.2 * FS):]))
    rest += pipe.flush()
    steps = first + rest
    assert round(rest[0].t_k, 2) == 0.7 and pytest.approx(1.4) == rest[0].estimate.W
    assert pytest.approx(2.0) == rest[4].estimate.W  # t_k = 1.1 s
    assert pol.states[0].xi_bar == 0.0
    for k in range(1, len(steps)):
        assert pol.states[k].xi_bar == steps[k - 1].track.xi_bar


def test_ring_buffer_knows_gaps_and_start() -> None:
    rb = RingBuffer(2, 100)
    rb.write(10, np.ones((2, 20), np.float32))
    rb.write(40, np.ones((2, 10), np.float32))
    assert rb.start == 10 and rb.end == 50
    assert rb.read(10, 30)[1] and not rb.read(25, 45)[1]
    data, ok = rb.read(5, 15)
    assert not ok and np.all(data[:, :5] == 0) and np.all(data[:, 5:] == 1)
    with pytest.raises(ValueError, match="past the newest"):
        rb.read(40, 60)
    rb.write(50, np.full((2, 150), 2.0, np.float32))
    assert rb.oldest == 100 and not rb.read(90, 110)[1] and rb.read(100, 200)[1]


def test_rejects_chunk_of_wrong_shape() -> None:
    with pytest.raises(ValueError, match="M=3"):
        make_pipe().push(AudioChunk("rig1", 0, 0, 0, FS, np.zeros((3, 960), np.float32)))


def test_steps_carry_utc_from_the_chunks_capture_time_and_a_reset_takes_a_new_clock():
    """UTC of t = capture_time_ns of the first chunk - first_sample / fs + t (one clock)."""
    audio = stream(2.0)
    utc_a = Utc.parse("2026-12-17T11:26:07Z")
    pipe = make_pipe()
    n = 960
    steps = []
    for a in range(0, audio.shape[1], n):  # first chunk at sample 0 captured at utc_a
        steps += pipe.push(AudioChunk("rig1", a // n, a, utc_a.ns + a * 10**9 // FS, FS,
                                      audio[:, a:a + n]))
    assert steps
    for s in steps:
        assert s.utc_k.seconds_since(utc_a) == pytest.approx(s.t_k, abs=1e-9)
        assert s.utc_out.seconds_since(utc_a) == pytest.approx(s.estimate.t_out, abs=1e-9)
        assert s.track.utc is not None
        assert s.track.utc.seconds_since(utc_a) == pytest.approx(s.track.t, abs=1e-9)
    pipe.reset()  # a new stream: starts at sample 96000, captured at utc_b
    utc_b = Utc.parse("2026-12-17T12:00:00Z")
    after = pipe.push(AudioChunk("rig1", 0, 96_000, utc_b.ns, FS, audio))
    assert after and after[0].utc_k.seconds_since(utc_b) == pytest.approx(after[0].t_k - 2.0,
                                                                           abs=1e-9)
