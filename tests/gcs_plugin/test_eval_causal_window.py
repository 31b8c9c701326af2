"""Causal windows (`Pipeline(window_anchor="causal")`), the evaluation's ablation of centring."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from adapters.types import ArrayGeometry, AudioChunk
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.loop.pipeline import Pipeline, StepResult
from gcs_plugin.loop.policy import FixedPolicy
from gcs_plugin.loop.tracker import Tracker
from sim_harness.eval.metrics import compute_metrics

FS = 48_000
C = 343.0
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
GEOM = ArrayGeometry(RIG, FS, "rig1")
SRC = np.array([12.0, 9.0, 6.0])


def _stream(seconds: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n, pad = int(seconds * FS), 8192
    S = np.fft.rfft(rng.standard_normal(n + pad))
    f = np.fft.rfftfreq(n + pad, 1 / FS)
    r = np.linalg.norm(RIG - SRC, axis=1)
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * rm / C), n + pad) / rm for rm in r])
    x = x[:, pad // 2: pad // 2 + n]
    return (0.3 * x / np.abs(x).max()).astype(np.float32)


class _Recording(ClassicalLocalizer):
    """The real classical localizer, remembering each window it was given."""

    def __init__(self) -> None:
        super().__init__(GEOM, full_scale_pa=1.0)
        self.windows: list[np.ndarray] = []

    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        self.windows.append(np.array(window))
        return super().localize(window, alpha)


def _run(anchor: str, W: float, audio: np.ndarray) -> tuple[list[StepResult], _Recording]:
    ticks = itertools.count()
    loc = _Recording()
    pipe = Pipeline(GEOM, AcousticStateExtractor(RIG, FS), FixedPolicy(W), loc, Tracker(),
                    clock=lambda: next(ticks) * 1e-3, window_anchor=anchor)
    out: list[StepResult] = []
    for seq, a in enumerate(range(0, audio.shape[1], 960)):
        out += pipe.push(AudioChunk("rig1", seq, a, 0, FS, audio[:, a:a + 960]))
    return out + pipe.flush(), loc


def test_causal_window_ends_at_t_k_and_equals_the_centred_window_half_a_window_earlier() -> None:
    audio = _stream(2.0)
    W = 0.2  # half a window = one 10 Hz step
    causal, loc = _run("causal", W, audio)
    centred, _ = _run("centre", W, audio)
    N = int(W * FS)
    assert causal[0].t_k == pytest.approx(0.1)  # first step whose probe [t_k - 0.1, t_k) fits
    full = [(s, w) for s, w in zip(causal, loc.windows, strict=True) if w.shape[1] == N]
    assert len(full) >= 15
    for s, w in full:
        c = int(round(s.t_k * FS))
        np.testing.assert_array_equal(w, audio[:, c - N:c])
        assert s.estimate.t_out == pytest.approx(s.t_k + s.estimate.L_i)
    by_t = {round(s.t_k, 3): s for s in centred}
    twins = 0
    for s, _ in full:
        twin = by_t.get(round(s.t_k - W / 2, 3))
        if twin is not None and abs(twin.estimate.W - W) < 1e-9:
            np.testing.assert_allclose(s.estimate.p, twin.estimate.p, rtol=0, atol=1e-9)
            twins += 1
    assert twins >= 15
    assert causal[-1].t_k == pytest.approx(2.0)  # the last step's window ends at the stream end


def test_causal_latency_metric_and_bad_anchor() -> None:
    est = np.zeros((3, 3))
    W = np.full(3, 1.0)
    L_i = np.full(3, 0.01)
    assert compute_metrics(est, est, W, L_i, window_anchor="causal").Lt == pytest.approx(0.01)
    assert compute_metrics(est, est, W, L_i).Lt == pytest.approx(0.51)
    with pytest.raises(ValueError, match="window_anchor"):
        compute_metrics(est, est, W, L_i, window_anchor="left")
    with pytest.raises(ValueError, match="window_anchor"):
        Pipeline(GEOM, AcousticStateExtractor(RIG, FS), FixedPolicy(0.5), _Recording(), Tracker(),
                 window_anchor="end")
