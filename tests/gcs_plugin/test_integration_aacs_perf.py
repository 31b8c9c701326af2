"""The performance pass changed no result: the current AACS extractor and classical
localizer against the code before it (sim_harness.bench.core_previous), on probes of even and
odd length and on windows long enough for the pair-by-pair correlation path."""

from __future__ import annotations

import numpy as np
import pytest

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from sim_harness.bench.core import _source
from sim_harness.bench.core_previous import (
    PreviousAcousticStateExtractor,
    PreviousClassicalLocalizer,
)

FS = 48_000
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


@pytest.mark.parametrize("n", [4800, 4801, 7203])
def test_probe_cues_equal_the_previous_code(n: int) -> None:
    rng = np.random.default_rng(n)
    new, old = AcousticStateExtractor(RIG, FS), PreviousAcousticStateExtractor(RIG, FS)
    for seed in range(3):
        x = _source(0.2, rng.uniform(-20, 20, 3) + [0, 0, 10], seed=seed)[:, :n]
        x[:, n // 3:] += 0.2 * rng.standard_normal((4, n - n // 3)).astype(np.float32)
        a, b = new.probe_cues(x), old.probe_cues(x)
        np.testing.assert_array_equal(a.tau, b.tau)
        np.testing.assert_array_equal(a.q, b.q)
        assert a.Q == b.Q  # D and C_clo: same terms, summed in another order
        assert pytest.approx(b.D, rel=1e-6, abs=1e-12) == a.D
        assert a.C_clo == pytest.approx(b.C_clo, rel=1e-9)


@pytest.mark.parametrize("W", [0.1, 0.5, 1.0, 2.0])
def test_classical_localizer_equals_the_previous_code(W: float) -> None:
    geom = ArrayGeometry(RIG, FS, "t")
    new, old = ClassicalLocalizer(geom, full_scale_pa=20.0), \
        PreviousClassicalLocalizer(geom, full_scale_pa=20.0)
    assert (int(W * FS) // 2 + 1 >= AcousticStateExtractor.STREAM_BINS) == (W >= 1.0)
    for seed in range(2):
        w = _source(W, np.array([15.0, -6.0, 8.0]) + seed, seed=seed)
        np.testing.assert_allclose(new.localize(w, 1.0), old.localize(w, 1.0), atol=1e-6)
        ta, qa = new._gcc.gcc_tdoa(w)
        tb, qb = old._prev.gcc_tdoa(w)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(qa, qb)


def test_this_pass_changed_no_result_against_its_baseline_copy() -> None:
    """sim_harness.bench.core_baseline (the hot path before the current pass, the bench's
    same-run baseline): probe cues and classical positions identical; with the ground
    reflection (float32 correlations, the grid's paths from ranges x directions) the same
    grid point, so the same position to float rounding."""
    from gcs_plugin.acoustic.reflection_ranging import ReflectorSite
    from sim_harness.bench.core_baseline import (
        BaselineAcousticStateExtractor,
        BaselineClassicalLocalizer,
    )

    geom = ArrayGeometry(RIG, FS, "t")
    site = ReflectorSite(plane_z_m=-1.5, speed_of_sound_m_s=343.0)
    rng = np.random.default_rng(7)
    new_ex, old_ex = AcousticStateExtractor(RIG, FS), BaselineAcousticStateExtractor(RIG, FS)
    for seed, n in enumerate((4800, 4801)):
        x = _source(0.2, rng.uniform(-20, 20, 3) + [0, 0, 10], seed=seed)[:, :n]
        a, b = new_ex.probe_cues(x), old_ex.probe_cues(x)
        np.testing.assert_array_equal(a.tau, b.tau)
        np.testing.assert_array_equal(a.q, b.q)
        assert (a.Q, a.D, a.C_clo) == (b.Q, b.D, b.C_clo)
    for refl in (None, site):
        new = ClassicalLocalizer(geom, full_scale_pa=20.0, reflector=refl)
        old = BaselineClassicalLocalizer(geom, full_scale_pa=20.0, reflector=refl)
        for seed, W in enumerate((0.1, 0.23, 1.0)):
            w = _source(W, np.array([9.0, -4.0, 5.0]) * (1 + seed), seed=seed)
            w += 0.02 * rng.standard_normal(w.shape).astype(np.float32)
            np.testing.assert_allclose(new.localize(w, 1.0), old.localize(w, 1.0),
                                       rtol=1e-6, atol=1e-6)
