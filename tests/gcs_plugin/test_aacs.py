"""AACS probe cues against synthetic truth (fractional-delay broadband noise in free field)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_plugin.acoustic.aacs import AcousticStateExtractor, pair_indices, probe_cues_reference

FS = 48_000
C = 343.0
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
COMPACT = np.array([[0.023, 0.023, 0.0], [-0.023, 0.023, 0.0], [-0.023, -0.023, 0.0],
                    [0.023, -0.023, 0.0]])


def free_field(src: np.ndarray, mics: np.ndarray, n: int, rng: np.random.Generator,
               noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Broadband noise from `src` (3,) m at each mic (M, 3), fractional delays by FFT phase.

    Returns (M, n) float32 audio and the true arrival times (M,) s (up to a common offset).
    """
    pad = 16384
    s = rng.standard_normal(n + pad)
    S = np.fft.rfft(s)
    f = np.fft.rfftfreq(n + pad, 1 / FS)
    r = np.linalg.norm(mics - src, axis=1)
    t = r / C
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * tm), n + pad) / rm
                  for tm, rm in zip(t, r, strict=True)])[:, pad // 2: pad // 2 + n]
    x = x / np.abs(x).max() * 0.5
    x = x + noise * rng.standard_normal(x.shape)
    return x.astype(np.float32), t


def true_tau(t: np.ndarray) -> np.ndarray:
    return np.array([t[j] - t[i] for i, j in pair_indices(len(t))])


@pytest.mark.parametrize("mics", [RIG, COMPACT], ids=["rig", "compact"])
@pytest.mark.parametrize("src", [(12.0, 7.0, 5.0), (-3.0, 20.0, 2.0), (5.0, -8.0, 15.0),
                                 (-30.0, -10.0, 4.0)])
def test_tau_within_tenth_of_a_sample_and_high_quality(mics: np.ndarray, src: tuple) -> None:
    rng = np.random.default_rng(abs(hash(src)) % 2**32)
    x, t = free_field(np.array(src), mics, 4800, rng)
    cues = AcousticStateExtractor(mics, FS).probe_cues(x)
    err = np.abs(cues.tau - true_tau(t)) * FS
    assert err.max() < 0.1, err
    assert cues.Q > 0.8
    assert cues.C_clo > 0.95
    assert cues.D < 0.05
    assert cues.tau.shape == (6,) and cues.q.shape == (6,)


def test_independent_noise_has_low_quality() -> None:
    rng = np.random.default_rng(1)
    ex = AcousticStateExtractor(RIG, FS)
    for _ in range(5):
        x = rng.standard_normal((4, 4800)).astype(np.float32)
        assert ex.probe_cues(x).Q < 0.3


def test_source_jumping_between_halves_gives_higher_drift() -> None:
    rng = np.random.default_rng(2)
    ex = AcousticStateExtractor(RIG, FS)
    a, _ = free_field(np.array([10.0, 0.0, 3.0]), RIG, 2400, rng)
    b, _ = free_field(np.array([-2.0, 10.0, 3.0]), RIG, 2400, rng)
    jump = ex.probe_cues(np.concatenate([a, b], axis=1))
    static, _ = free_field(np.array([10.0, 0.0, 3.0]), RIG, 4800, rng)
    still = ex.probe_cues(static)
    assert jump.D > 0.2
    assert still.D < 0.02
    assert jump.D > 10 * still.D


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_matches_per_pair_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    src = rng.uniform(-20, 20, 3) + np.array([0, 0, 25])
    x, _ = free_field(src, RIG, 4800, rng, noise=0.05 * seed)
    fast = AcousticStateExtractor(RIG, FS).probe_cues(x)
    ref = probe_cues_reference(x, RIG, FS)
    np.testing.assert_allclose(fast.tau, ref.tau, atol=0.02 / FS)
    np.testing.assert_allclose(fast.q, ref.q, atol=5e-3)
    assert abs(fast.Q - ref.Q) < 5e-3
    assert abs(fast.D - ref.D) < 5e-3
    assert abs(fast.C_clo - ref.C_clo) < 5e-3


def test_noise_vectorised_matches_reference() -> None:
    x = np.random.default_rng(5).standard_normal((4, 4800)).astype(np.float32)
    fast = AcousticStateExtractor(RIG, FS).probe_cues(x)
    ref = probe_cues_reference(x, RIG, FS)
    assert abs(fast.Q - ref.Q) < 5e-3
    np.testing.assert_allclose(fast.q, ref.q, atol=5e-3)


def test_bad_probe_shape_names_the_shape() -> None:
    ex = AcousticStateExtractor(RIG, FS)
    with pytest.raises(ValueError, match=r"\(M=4, N\)"):
        ex.probe_cues(np.zeros((3, 4800), dtype=np.float32))
