"""Start-up and step memory of one array's loop grows linearly in the mic count M.

What is built per pair is small: GCC-PHAT correlates pairs in blocks of bounded bytes
(AcousticStateExtractor.CORR_BLOCK_BYTES), the reflection search likewise
(ReflectionRanger.BLOCK_BYTES). tracemalloc sees numpy's buffers.
"""

from __future__ import annotations

import tracemalloc

import numpy as np

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.acoustic.reflection_ranging import ReflectionRanger, ReflectorSite
from sim_harness.bench.startup import ring

MIB = 1 << 20


def _peak(fn) -> float:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / MIB
    finally:
        tracemalloc.stop()


def test_a_64_mic_half_second_localization_stays_within_a_byte_bound():
    rng = np.random.default_rng(0)
    loc = ClassicalLocalizer(ArrayGeometry(ring(64), 48000, "big"), full_scale_pa=20.0)
    w = rng.standard_normal((64, 24000)).astype(np.float32)
    peak = _peak(lambda: loc.localize(w, 0.0))
    # all 2016 pairs at once took 2016 x 12k bins x 8 B + their irffts: ~390 MiB
    assert peak < 64, f"{peak:.1f} MiB"


class _SmallBlocks(AcousticStateExtractor):
    CORR_BLOCK_BYTES = 1  # one pair per block


def test_blocked_correlation_equals_one_batch():
    rng = np.random.default_rng(1)
    pos = ring(8)
    x = rng.standard_normal((8, 4800)).astype(np.float32)
    a = AcousticStateExtractor(pos, 48000).probe_cues(x)
    b = _SmallBlocks(pos, 48000).probe_cues(x)
    np.testing.assert_array_equal(a.tau, b.tau)
    np.testing.assert_array_equal(a.q, b.q)
    assert (a.Q, a.D, a.C_clo) == (b.Q, b.D, b.C_clo)


class _SmallRangerBlocks(ReflectionRanger):
    BLOCK_BYTES = 1


def test_reflection_profile_in_blocks_equals_all_pairs_and_is_bounded():
    rng = np.random.default_rng(2)
    site = ReflectorSite(-1.5, 343.0)
    pos = ring(6)
    w = rng.standard_normal((6, 9600))
    u = np.array([0.6, 0.0, 0.8])
    full = ReflectionRanger(pos, 48000, site)
    cc = full.correlations(w)
    ref = full.scores(cc, full.candidates(u))
    prof = full.profile(w, u).scores.reshape(-1)
    # profile() forms the grid's path lengths from ranges and directions, scores() from
    # the positions: the same lags to ~1e-11 of a lag
    np.testing.assert_allclose(prof, ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(_SmallRangerBlocks(pos, 48000, site).profile(w, u).scores
                               .reshape(-1), prof, rtol=1e-12)
    big = ReflectionRanger(ring(24), 48000, site)
    wb = rng.standard_normal((24, 9600))
    peak = _peak(lambda: big.profile(wb, u))
    # all 552 ordered pairs at once: 552 x 32768 lags x 8 B = 138 MiB of correlations alone
    assert peak < 60, f"{peak:.1f} MiB"


def test_triplet_pair_indices_match_the_pair_and_triplet_order():
    from gcs_plugin.acoustic.aacs import pair_indices, triplet_indices, triplet_pair_indices

    for m in (3, 4, 7, 12):
        pidx = {p: k for k, p in enumerate(pair_indices(m))}
        want = [(pidx[(i, j)], pidx[(j, l)], pidx[(i, l)]) for i, j, l in triplet_indices(m)]
        np.testing.assert_array_equal(triplet_pair_indices(m), np.array(want).reshape(-1, 3))
