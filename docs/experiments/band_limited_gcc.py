"""Experiment: the classical localizer's GCC-PHAT from the low part of the 48 kHz spectrum.

The drone's energy lies under about 8 kHz; PHAT whitens every bin to the same weight, so at
48 kHz the bins above it (noise) count as much as the drone's. Here the window's rfft is cut
to its lowest 1/DEC (0-12 kHz for DEC = 2, 0-8 kHz for DEC = 3) and correlated at fs/DEC
(an extractor built at that rate: its lags, sinc refinement and peak rules), which is also
DEC times fewer irfft points per pair. Range (the band level) and the probe cues are
unchanged. Replayed on every rooftop-val session against the shipped localizer:

    .venv/bin/python docs/experiments/band_limited_gcc.py 2 6
    .venv/bin/python docs/experiments/band_limited_gcc.py 3 3

Measured (mean over sessions of E and of the per-session median bearing error; L_i the whole
step, on the shared 2-core machine with other work running):

| window | variant | E | bearing | L_i |
|---|---|---|---|---|
| 0.23 s | full band (shipped) | 3.437 m | 1.002 deg | 3.45 ms |
| 0.23 s | 0-12 kHz (DEC 2) | 2.727 m | 0.427 deg | 3.49 ms |
| 1.0 s | full band (shipped) | 2.301 m | 0.366 deg | 8.78 ms |
| 1.0 s | 0-12 kHz (DEC 2) | 2.240 m | 0.379 deg | 5.77 ms |

(6 sessions, DEC 2.) On the first 3 sessions, DEC 3 (0-8 kHz): 0.23 s E 4.619 -> 2.854 m,
bearing 1.630 -> 0.539 deg; 1.0 s E 2.546 -> 2.399 m but bearing 0.390 -> 0.459 deg. The cut
helps short windows a lot and long ones in E, but the 1.0 s bearing gets 3.5 % (DEC 2) to
18 % (DEC 3) worse, outside the 2 % the performance pass allows itself, and every classical
cell of the eval tables would move; so it is not shipped. It is the largest single lever on
the classical step's cost left (docs/performance.md).
"""
from __future__ import annotations

import glob
import sys
import tempfile
from typing import Any

import numpy as np
import scipy.fft as sfft

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic import localizer as loc_mod
from gcs_plugin.acoustic import registry
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from sim_harness.eval.metrics import direction_error_deg
from sim_harness.eval.replay import replay_session


class BandLimitedClassicalLocalizer(loc_mod.ClassicalLocalizer):
    """ClassicalLocalizer whose GCC uses the lowest 1/dec of the spectrum, at fs / dec."""

    dec = 2

    def __init__(self, geometry: ArrayGeometry, *args: Any, **kwargs: Any) -> None:
        super().__init__(geometry, *args, **kwargs)
        self._low = AcousticStateExtractor(geometry.mic_positions, geometry.fs // self.dec,
                                           c=self.c)

    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        w = self._check_window(window)
        n = w.shape[1]
        m = sfft.next_fast_len(-(-(n + self._gcc.Lmax + 2) // (2 * self.dec)), real=True)
        nfft = 2 * self.dec * m  # nfft / dec is even: the low band is a real spectrum's
        X = sfft.rfft(w.astype(np.float32), n=nfft, axis=-1, workers=1)
        r = self._range_from_level(self._level.level_from_spectrum(X, nfft, n))
        nl = nfft // self.dec
        tau, q = self._low.tdoa_from_spectrum(np.ascontiguousarray(X[:, :nl // 2 + 1]), nl,
                                              overwrite=True)
        u = loc_mod.plane_wave_direction(tau, q, self._pair_vec, self.c, self._planar)
        if self._ranger is not None:
            return self._ranger.fuse(w, u, r, self.sigma_logr, self._fusion).position
        return self._centre + u * r


def main(argv: list[str]) -> None:
    BandLimitedClassicalLocalizer.dec = int(argv[0]) if argv else 2
    n_sessions = int(argv[1]) if len(argv) > 1 else 6
    sessions = sorted(glob.glob("data_cache/rooftop-val/*"))[:n_sessions]
    shipped = loc_mod.ClassicalLocalizer
    for pol in ("fixed:0.23", "fixed:1.0"):
        for variant, cls in (("full band", shipped),
                             ("band-limited", BandLimitedClassicalLocalizer)):
            registry.ClassicalLocalizer = cls  # type: ignore[misc]  # what the registry builds
            Es, bearings, lis = [], [], []
            try:
                for s in sessions:
                    res = replay_session(s, pol, localizer_name="classical",
                                         out_dir=tempfile.mkdtemp())
                    assert res.metrics is not None and res.truth is not None
                    est = np.array([st.estimate.p for st in res.steps])
                    ok = np.isfinite(est[:, 0])
                    if res.present is not None:
                        ok &= res.present
                    Es.append(res.metrics.E)
                    lis.append(res.metrics.Li)
                    bearings.append(float(np.median(direction_error_deg(est[ok],
                                                                        res.truth[ok]))))
            finally:
                registry.ClassicalLocalizer = shipped  # type: ignore[misc]
            print(f"{pol:10s} {variant:12s} E {np.mean(Es):.3f} m  bearing "
                  f"{np.mean(bearings):.3f} deg  L_i {np.mean(lis) * 1e3:.2f} ms", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
