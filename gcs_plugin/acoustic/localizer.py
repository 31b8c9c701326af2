"""Localizers: a selected window (M, N) in, a 3D position (ENU m, array frame) out.

`Localizer` is the interface the pipeline calls; `ClassicalLocalizer` is the signal
processing baseline; `OnnxLocalizer` (gcs_plugin.acoustic.onnx_localizer) runs the learned
model. `make_localizer(name, geometry, **kwargs)` (gcs_plugin.acoustic.registry) builds one
by name.

Names (`LOCALIZER_NAMES` in gcs_plugin.acoustic.registry, the one list `--localizer`,
site.toml's `[models] localizer`, `cuas eval`, the report and the model cards use):

- `classical`: the method below with range from the received level; never the reflection,
  whatever the session's meta.toml or the array's config records.
- `classical+refl` (`REFLECTION_LOCALIZER`): the same direction, with range from the
  ground reflection fused in; it needs a reflecting plane and an air temperature (a
  `ReflectorSite`) and is refused without one.
- `onnx`: the learned model (gcs_plugin.acoustic.onnx_localizer); no reflection.

Classical method (and what it cannot see):

- Direction: GCC-PHAT delays of every pair over the whole selected window (the same
  estimator as the AACS probe, `AcousticStateExtractor.gcc_tdoa`, sinc-refined to a
  fraction of a sample), then a least-squares plane-wave fit. With u the unit vector
  from the array towards the source, a far-field wave gives
  tau_ij = t_j - t_i = -(m_j - m_i) . u / c, so u solves A u = -c tau with
  A = [m_j - m_i] (P, 3), weighted by the pair qualities q_ij. We chose the LS fit
  over an SRP-PHAT grid because it is exact (no grid quantisation), costs one 3x3
  solve, and the pairs' delays are already sub-sample accurate.
- Elevation sign: a planar array (all mics at one height) cannot tell up from down;
  then u_z = +sqrt(1 - |u_xy|^2) (the drone is assumed above the array plane).
  A non-planar array resolves it from the fit.
- Range: a compact array sees an almost flat wavefront at drone ranges, so TDOAs carry
  little range. The first guess comes from the received level:
  L_rx = L_src - 20 log10(r) (spherical spreading), with L_src, the band source
  level at 1 m, calibrated on training sessions with truth
  (`models.train_classical.calibrate_source_level`, stored as JSON in
  models/artifacts/classical.json).
  Range is therefore only as good as the assumption that every drone is as loud as
  the calibration drones: a louder drone reads nearer, a quieter one farther;
  ambient noise in the band biases far ranges short. With a range calibration in
  the JSON (`gcs_plugin.acoustic.range_calibration`, fitted on validation by `cuas train
  classical`), log r is pulled towards log r0 of the training flights:
  log r' = w log r + (1 - w) log r0, which errs less for a drone of unknown
  loudness. Range is clipped to [r_min, r_max].
- Range from the ground reflection (`reflector=ReflectorSite(...)`, off by default: the
  site must know the plane and the air temperature): the level range is fused with the
  range the direct x mirror-image delays give (`gcs_plugin.acoustic.reflection_ranging`; measured
  in docs/core.md).
- Curvature refinement (`curvature=True`, off by default): the position is refined by
  a MAP fit of the spherical-wave model tau_ij(p) = (|p - m_j| - |p - m_i|) / c to the
  measured delays (std `sigma_tau_samples` / fs, weighted by q_ij), with the level
  range as a log-normal prior (std from the calibration spread). Near the array the
  wavefront curvature pins the range (mmaud-rig, 0.85 m diagonal: about 1.6 samples of
  delay change per metre at 4 m range); far away (or on a 6.5 cm board everywhere) the
  curvature term is flat and the level prior decides. It is off by default because
  on the simulated `rooftop` scene (per-mic phase mismatch, roof reflection) the
  sub-sample delays are not accurate enough: measured on a 10 s Mavic2 rooftop
  session (1 s windows every 0.2 s), mean error E 8.9 m with it vs 3.9 m without,
  and consecutive ranges jump by metres, which breaks the tracker's gate.
"""

from __future__ import annotations

import abc
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize as so

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.range_calibration import RangeCalibration
from gcs_plugin.acoustic.reflection_ranging import (
    RANGE_GRID_M,
    ReflectionFusion,
    ReflectionRanger,
    ReflectorSite,
)

P_REF = 20e-6  # Pa, reference pressure of dB SPL


class Localizer(abc.ABC):
    """Maps a selected window to a position.

    Attributes:
        name: registry name ("classical", "onnx").
        n_mics: M expected.
        fs: sample rate expected, Hz.
    """

    name: str
    n_mics: int
    fs: int

    @abc.abstractmethod
    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        """window (M, N) float32 -> (3,) float64 position, ENU m in the array frame."""

    def _check_window(self, window: np.ndarray) -> np.ndarray:
        w = np.asarray(window)
        if w.ndim != 2 or w.shape[0] != self.n_mics:
            raise ValueError(f"window must have shape (M={self.n_mics}, N), got {w.shape}")
        return w


@dataclass(frozen=True)
class ClassicalCalibration:
    """Band source level of the classical range estimate.

    Attributes:
        source_level_db: band level at 1 m, dB re 20 uPa.
        band_hz: (lo, hi) analysis band, Hz.
        n_steps: steps the calibration used.
        spread_db: standard deviation of the per-step levels, dB (range error ~ this).
        sessions: the session directories it came from.
        range_calibration: the range calibration for drones of unknown loudness
            (`gcs_plugin.acoustic.range_calibration`, fitted on validation), or None (off).
        range_calibration_fit: how it was fitted (benchmark, objective, E by weight).
        reflection: how a reflection range fix is weighed against the level range
            (`gcs_plugin.acoustic.reflection_ranging`, fitted on validation), or None (the
            reflection ranging then uses `DEFAULT_REFLECTION_FUSION`).
        reflection_fit: how it was fitted.
    """

    source_level_db: float
    band_hz: tuple[float, float]
    n_steps: int
    spread_db: float
    sessions: tuple[str, ...] = ()
    range_calibration: RangeCalibration | None = None
    range_calibration_fit: dict[str, Any] | None = field(default=None, compare=False)
    reflection: ReflectionFusion | None = None
    reflection_fit: dict[str, Any] | None = field(default=None, compare=False)

    def to_json(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        d = asdict(self)
        d["band_hz"] = list(self.band_hz)
        d["sessions"] = list(self.sessions)
        if self.range_calibration is None:
            del d["range_calibration"], d["range_calibration_fit"]
        else:
            d["range_calibration"] = {**self.range_calibration.to_json_dict(),
                                      **(self.range_calibration_fit or {})}
            del d["range_calibration_fit"]
        if self.reflection is None:
            del d["reflection"], d["reflection_fit"]
        else:
            d["reflection"] = {**asdict(self.reflection), **(self.reflection_fit or {})}
            del d["reflection_fit"]
        p.write_text(json.dumps(d, indent=2) + "\n")
        return p

    @classmethod
    def from_json(cls, path: str | Path) -> ClassicalCalibration:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"classical calibration {p} does not exist "
                                    "(run `cuas train classical`)")
        try:
            d = json.loads(p.read_text())
            rc = d.get("range_calibration")
            rf = d.get("reflection")
            return cls(source_level_db=float(d["source_level_db"]),
                       band_hz=(float(d["band_hz"][0]), float(d["band_hz"][1])),
                       n_steps=int(d["n_steps"]), spread_db=float(d["spread_db"]),
                       sessions=tuple(str(s) for s in d.get("sessions", [])),
                       range_calibration=(None if rc is None
                                          else RangeCalibration.from_json_dict(rc)),
                       range_calibration_fit=(None if rc is None else {
                           k: v for k, v in rc.items()
                           if k not in ("weight", "prior_range_m")}),
                       reflection=(None if rf is None else ReflectionFusion(
                           width_scale=float(rf["width_scale"]),
                           delay_sigma_m=float(rf.get("delay_sigma_m", 0.0)),
                           min_peak_score=float(rf.get("min_peak_score", 0.0)))),
                       reflection_fit=(None if rf is None else {
                           k: v for k, v in rf.items()
                           if k not in ("width_scale", "delay_sigma_m", "min_peak_score")}))
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise ValueError(f"{p}: not a classical calibration ({exc})") from exc


DEFAULT_BAND_HZ = (100.0, 4000.0)
UNCALIBRATED = ClassicalCalibration(source_level_db=80.0, band_hz=DEFAULT_BAND_HZ, n_steps=0,
                                    spread_db=float("nan"))
"""Used when no calibration file exists: 80 dB SPL at 1 m in 100-4000 Hz, a typical
small multirotor; ranges from it are rough (say so wherever it is used)."""
DEFAULT_REFLECTION_FUSION = ReflectionFusion(width_scale=0.25, delay_sigma_m=0.01)
"""Used when the calibration has no fitted reflection fusion: a point in the middle of the
fit's grid (the fitted values are in classical.json: `cuas train classical` chose
width_scale 0.1, delay_sigma_m 0.02 on rooftop-val-levels)."""


class BandLevel:
    """Mean band level of a window in dB SPL (re 20 uPa), from its spectrum.

    The band power is the Parseval sum of |X(f)|^2 over the rfft bins in [lo, hi),
    averaged over mics: a brick-wall band, computed from the FFT the delay estimate
    already made (no extra filtering).

    Args:
        fs: Hz. band_hz: (lo, hi) Hz. full_scale_pa: pascals at digital full scale.
    """

    def __init__(self, fs: int, band_hz: tuple[float, float], full_scale_pa: float) -> None:
        lo, hi = band_hz
        if not 0 < lo < hi < fs / 2:
            raise ValueError(f"band {band_hz} Hz must satisfy 0 < lo < hi < fs/2 = {fs / 2}")
        if full_scale_pa <= 0:
            raise ValueError(f"full_scale_pa must be positive, got {full_scale_pa}")
        self.fs = int(fs)
        self.band_hz = (float(lo), float(hi))
        self.full_scale_pa = float(full_scale_pa)
        self._bins: dict[tuple[int, int], tuple[int, int]] = {}

    def band_bins(self, n_bins: int, nfft: int) -> tuple[int, int]:
        """[lo, hi) rfft bin range of the band for an nfft-point rfft with n_bins bins."""
        key = (n_bins, nfft)
        r = self._bins.get(key)
        if r is None:
            f = np.arange(n_bins) * (self.fs / nfft)
            idx = np.flatnonzero((f >= self.band_hz[0]) & (f < self.band_hz[1]))
            r = self._bins[key] = (int(idx[0]), int(idx[-1]) + 1) if idx.size else (0, 0)
        return r

    def level_from_spectrum(self, X: np.ndarray, nfft: int, n: int) -> float:
        """X (M, F) rfft of n samples zero-padded to nfft -> band level, dB SPL."""
        lo, hi = self.band_bins(X.shape[-1], nfft)
        e = 0.0
        for row in X[:, lo:hi]:  # M BLAS dot products, no |X|^2 temporary
            e += float(np.vdot(row, row).real)
        p2 = 2.0 * e / X.shape[0] / nfft / n * self.full_scale_pa ** 2
        return 10.0 * math.log10(p2 / P_REF ** 2 + 1e-30)

    def level_db(self, window: np.ndarray) -> float:
        """window (M, N) full-scale units -> band level, dB SPL, mean power over mics."""
        x = np.asarray(window, dtype=np.float64)
        return self.level_from_spectrum(np.fft.rfft(x, axis=-1), x.shape[1], x.shape[1])


def plane_wave_direction(tau: np.ndarray, weights: np.ndarray, pair_vectors: np.ndarray,
                         c: float, planar: bool) -> np.ndarray:
    """LS plane-wave direction.

    Args:
        tau: (P,) s, t_j - t_i. weights: (P,) >= 0. pair_vectors: (P, 3) m_j - m_i (m).
        c: m/s. planar: the mics span only a plane (z unobservable, taken >= 0).

    Returns:
        (3,) unit vector from the array towards the source.
    """
    w = np.sqrt(np.maximum(weights, 1e-6))[:, None]
    A = pair_vectors * w
    b = -c * tau * w[:, 0]
    if planar:
        uxy, *_ = np.linalg.lstsq(A[:, :2], b, rcond=None)
        n = float(np.hypot(uxy[0], uxy[1]))
        if n > 1.0:
            uxy = uxy / n
            n = 1.0
        return np.array([uxy[0], uxy[1], math.sqrt(max(0.0, 1.0 - n * n))])
    u, *_ = np.linalg.lstsq(A, b, rcond=None)
    nu = float(np.linalg.norm(u))
    if nu < 1e-12:
        return np.array([0.0, 0.0, 1.0])
    return u / nu


class ClassicalLocalizer(Localizer):
    """GCC-PHAT + LS plane wave for direction, calibrated band level for range.

    Args:
        geometry: the array.
        calibration: source level and band; `UNCALIBRATED` if None.
        full_scale_pa: pascals at digital full scale of the input audio.
        c: speed of sound, m/s (None: the reflector's, else 343). r_min, r_max: range
            clip, m.
        curvature: refine by the spherical-wave MAP fit (module docstring).
        sigma_tau_samples: delay std of that fit, samples.
        reflector: the reflecting plane and speed of sound of the site: range from the
            ground reflection fused with the level range (module docstring); None: off.
    """

    name = "classical"

    def __init__(self, geometry: ArrayGeometry, calibration: ClassicalCalibration | None = None,
                 full_scale_pa: float = 1.0, c: float | None = None, r_min: float = 1.0,
                 r_max: float = 500.0, curvature: bool = False,
                 sigma_tau_samples: float = 0.25, reflector: ReflectorSite | None = None,
                 ) -> None:
        self.geometry = geometry
        self.n_mics = geometry.n_mics
        self.fs = geometry.fs
        self.c = float(c if c is not None else
                       reflector.speed_of_sound_m_s if reflector is not None else 343.0)
        self.calibration = calibration if calibration is not None else UNCALIBRATED
        self.r_min, self.r_max = float(r_min), float(r_max)
        if not 0 < self.r_min < self.r_max:
            raise ValueError(f"need 0 < r_min < r_max, got {r_min}, {r_max}")
        self._gcc = AcousticStateExtractor(geometry.mic_positions, geometry.fs, c=self.c)
        pos = geometry.mic_positions
        self._pair_vec = np.array([pos[j] - pos[i] for i, j in self._gcc.pairs])
        centred = pos - pos.mean(axis=0)
        self._planar = bool(np.linalg.svd(centred, compute_uv=False)[-1] < 1e-3)
        self._level = BandLevel(self.fs, self.calibration.band_hz, full_scale_pa)
        self.curvature = bool(curvature)
        if sigma_tau_samples <= 0:
            raise ValueError(f"sigma_tau_samples must be positive, got {sigma_tau_samples}")
        self.sigma_tau = float(sigma_tau_samples) / self.fs
        spread = self.calibration.spread_db
        self.sigma_logr = max(0.3, (spread if np.isfinite(spread) else 6.0) * math.log(10) / 20)
        self._centre = pos.mean(axis=0)
        self._pi = np.array([i for i, _ in self._gcc.pairs])
        self._pj = np.array([j for _, j in self._gcc.pairs])
        self.reflector = reflector
        self._ranger = (None if reflector is None else
                        ReflectionRanger(pos, self.fs, reflector, ranges_m=(
                            max(self.r_min, RANGE_GRID_M[0]), min(self.r_max, RANGE_GRID_M[1]),
                            RANGE_GRID_M[2])))
        self._fusion = self.calibration.reflection or DEFAULT_REFLECTION_FUSION

    def direction(self, window: np.ndarray) -> np.ndarray:
        """(M, N) -> (3,) unit vector towards the source."""
        tau, q = self._gcc.gcc_tdoa(self._check_window(window))
        return plane_wave_direction(tau, q, self._pair_vec, self.c, self._planar)

    def range_m(self, window: np.ndarray) -> float:
        """(M, N) -> range from the band level, m, clipped to [r_min, r_max]."""
        return self._range_from_level(self._level.level_db(self._check_window(window)))

    def _range_from_level(self, level_db: float) -> float:
        r = 10.0 ** ((self.calibration.source_level_db - level_db) / 20.0)
        rc = self.calibration.range_calibration
        if rc is not None:
            r = rc.range_m(r)
        return float(min(max(r, self.r_min), self.r_max))

    def refine(self, p0: np.ndarray, tau: np.ndarray, q: np.ndarray, r_level: float,
               ) -> np.ndarray:
        """Spherical-wave MAP fit of the position (3,) m from delays tau (P,) s, weights q (P,),
        starting at p0 (3,), with the level range r_level (m) as log-normal prior."""
        mics = self.geometry.mic_positions
        w = np.sqrt(np.maximum(q, 1e-3)) / self.sigma_tau
        log_r0 = math.log(r_level)

        def resid(p: np.ndarray) -> np.ndarray:
            d = np.linalg.norm(p[None, :] - mics, axis=1)
            model = (d[self._pj] - d[self._pi]) / self.c
            r = max(float(np.linalg.norm(p - self._centre)), 1e-6)
            return np.concatenate([(model - tau) * w, [(math.log(r) - log_r0) / self.sigma_logr]])

        def jac(p: np.ndarray) -> np.ndarray:
            diff = p[None, :] - mics
            d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
            g = diff / d[:, None]  # (M, 3) d|p - m| / dp
            jt = (g[self._pj] - g[self._pi]) / self.c * w[:, None]
            v = p - self._centre
            r2 = max(float(v @ v), 1e-12)
            return np.vstack([jt, v / r2 / self.sigma_logr])

        sol = so.least_squares(resid, p0, jac=jac, method="lm", max_nfev=50)
        p = sol.x if np.all(np.isfinite(sol.x)) else p0
        if self._planar and p[2] < self._centre[2]:
            p = p.copy()
            p[2] = 2 * self._centre[2] - p[2]  # mirror into the upper half-space
        v = p - self._centre
        r = float(np.linalg.norm(v))
        if r > self.r_max or r < self.r_min:
            p = self._centre + v / max(r, 1e-9) * min(max(r, self.r_min), self.r_max)
        return p

    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        """window (M, N) -> (3,) ENU m; alpha is ignored (no temporal features here)."""
        w = self._check_window(window)
        X, nfft = self._gcc.spectrum(w)
        r = self._range_from_level(self._level.level_from_spectrum(X, nfft, w.shape[1]))
        tau, q = self._gcc.tdoa_from_spectrum(X, nfft, overwrite=True)  # X is ours
        u = plane_wave_direction(tau, q, self._pair_vec, self.c, self._planar)
        p0 = self._centre + u * r
        if self._ranger is not None:
            return self._ranger.fuse(w, u, r, self.sigma_logr, self._fusion).position
        if not self.curvature:
            return p0
        return self.refine(p0, tau, q, r)
