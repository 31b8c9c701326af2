"""Localizers: a selected window (M, N) in, a 3D position (ENU m, array frame) out.

`Localizer` is the interface the pipeline calls; `ClassicalLocalizer` is the signal
processing baseline; `OnnxLocalizer` (gcs_plugin.onnx_localizer) runs the learned
model. `make_localizer(name, geometry, **kwargs)` builds one by name.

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
- Range: a compact array (aperture of tens of cm) sees a flat wavefront at drone
  ranges, so TDOAs carry no usable range. Range comes from the received level:
  L_rx = L_src - 20 log10(r) (spherical spreading), with L_src, the band source
  level at 1 m, calibrated on training sessions with truth
  (`calibrate_source_level`, stored as JSON in models/artifacts/classical.json).
  Range is therefore only as good as the assumption that every drone is as loud as
  the calibration drones: a louder drone reads nearer, a quieter one farther;
  ambient noise in the band biases far ranges short. Range is clipped to
  [r_min, r_max].
"""

from __future__ import annotations

import abc
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal as ss

from adapters.types import ArrayGeometry
from gcs_plugin.aacs import AcousticStateExtractor

DEFAULT_CALIBRATION_PATH = Path(__file__).resolve().parent.parent / "models" / "artifacts" / \
    "classical.json"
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
    """

    source_level_db: float
    band_hz: tuple[float, float]
    n_steps: int
    spread_db: float
    sessions: tuple[str, ...] = ()

    def to_json(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        d = asdict(self)
        d["band_hz"] = list(self.band_hz)
        d["sessions"] = list(self.sessions)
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
            return cls(source_level_db=float(d["source_level_db"]),
                       band_hz=(float(d["band_hz"][0]), float(d["band_hz"][1])),
                       n_steps=int(d["n_steps"]), spread_db=float(d["spread_db"]),
                       sessions=tuple(str(s) for s in d.get("sessions", [])))
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise ValueError(f"{p}: not a classical calibration ({exc})") from exc


DEFAULT_BAND_HZ = (100.0, 4000.0)
UNCALIBRATED = ClassicalCalibration(source_level_db=80.0, band_hz=DEFAULT_BAND_HZ, n_steps=0,
                                    spread_db=float("nan"))
"""Used when no calibration file exists: 80 dB SPL at 1 m in 100-4000 Hz, a typical
small multirotor; ranges from it are rough (say so wherever it is used)."""


class BandLevel:
    """Mean band level of a window in dB SPL (re 20 uPa).

    Args:
        fs: Hz. band_hz: (lo, hi) Hz. full_scale_pa: pascals at digital full scale.
    """

    def __init__(self, fs: int, band_hz: tuple[float, float], full_scale_pa: float) -> None:
        lo, hi = band_hz
        if not 0 < lo < hi < fs / 2:
            raise ValueError(f"band {band_hz} Hz must satisfy 0 < lo < hi < fs/2 = {fs / 2}")
        if full_scale_pa <= 0:
            raise ValueError(f"full_scale_pa must be positive, got {full_scale_pa}")
        self._sos = ss.butter(4, [lo, hi], btype="bandpass", fs=fs, output="sos")
        self.full_scale_pa = float(full_scale_pa)

    def level_db(self, window: np.ndarray) -> float:
        """window (M, N) full-scale units -> band level, dB SPL, mean power over mics."""
        y = ss.sosfiltfilt(self._sos, np.asarray(window, dtype=np.float64), axis=-1)
        p2 = float(np.mean(y * y)) * self.full_scale_pa ** 2
        return 10.0 * math.log10(p2 / P_REF ** 2 + 1e-30)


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
        c: m/s. r_min, r_max: range clip, m.
    """

    name = "classical"

    def __init__(self, geometry: ArrayGeometry, calibration: ClassicalCalibration | None = None,
                 full_scale_pa: float = 1.0, c: float = 343.0, r_min: float = 1.0,
                 r_max: float = 500.0) -> None:
        self.geometry = geometry
        self.n_mics = geometry.n_mics
        self.fs = geometry.fs
        self.c = float(c)
        self.calibration = calibration if calibration is not None else UNCALIBRATED
        self.r_min, self.r_max = float(r_min), float(r_max)
        if not 0 < self.r_min < self.r_max:
            raise ValueError(f"need 0 < r_min < r_max, got {r_min}, {r_max}")
        self._gcc = AcousticStateExtractor(geometry.mic_positions, geometry.fs, c=c)
        pos = geometry.mic_positions
        self._pair_vec = np.array([pos[j] - pos[i] for i, j in self._gcc.pairs])
        centred = pos - pos.mean(axis=0)
        self._planar = bool(np.linalg.svd(centred, compute_uv=False)[-1] < 1e-3)
        self._level = BandLevel(self.fs, self.calibration.band_hz, full_scale_pa)

    def direction(self, window: np.ndarray) -> np.ndarray:
        """(M, N) -> (3,) unit vector towards the source."""
        tau, q = self._gcc.gcc_tdoa(self._check_window(window))
        return plane_wave_direction(tau, q, self._pair_vec, self.c, self._planar)

    def range_m(self, window: np.ndarray) -> float:
        """(M, N) -> range from the band level, m, clipped to [r_min, r_max]."""
        lvl = self._level.level_db(self._check_window(window))
        r = 10.0 ** ((self.calibration.source_level_db - lvl) / 20.0)
        return float(min(max(r, self.r_min), self.r_max))

    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        """window (M, N) -> (3,) ENU m; alpha is ignored (no temporal features here)."""
        w = self._check_window(window)
        return self.direction(w) * self.range_m(w) + self.geometry.mic_positions.mean(axis=0)


def calibrate_source_level(sessions: list[Any], band_hz: tuple[float, float] = DEFAULT_BAND_HZ,
                           window_s: float = 1.0, hop_s: float = 0.5,
                           ) -> ClassicalCalibration:
    """Fit the band source level at 1 m from sessions with truth.

    For each window (window_s long, every hop_s) where the drone is present:
    L_src = L_rx + 20 log10(r_true), r_true the truth range at the window centre.
    The calibration is the median over all such windows.

    Args:
        sessions: `adapters.session.Session` objects or session directories.
        band_hz: analysis band, Hz.

    Raises:
        ValueError: no session has truth with the drone present.
    """
    from adapters.session import Session, read_session

    levels: list[float] = []
    names: list[str] = []
    for s in sessions:
        sess: Session = s if isinstance(s, Session) else read_session(s)
        names.append(str(s) if not isinstance(s, Session) else sess.geometry.array_id)
        if sess.truth is None:
            continue
        bl = BandLevel(sess.fs, band_hz, sess.full_scale_pa)
        n = int(window_s * sess.fs)
        hop = int(hop_s * sess.fs)
        centre = sess.geometry.mic_positions.mean(axis=0)
        for start in range(0, sess.audio.shape[1] - n + 1, hop):
            tc = (start + n / 2) / sess.fs
            if not bool(sess.truth.present_at(tc)):
                continue
            r = float(np.linalg.norm(sess.truth.position_at(tc) - centre))
            levels.append(bl.level_db(sess.audio[:, start:start + n]) + 20 * math.log10(r))
    if not levels:
        raise ValueError("calibrate_source_level: no session has truth with the drone present")
    arr = np.asarray(levels)
    return ClassicalCalibration(source_level_db=float(np.median(arr)), band_hz=band_hz,
                                n_steps=len(levels), spread_db=float(arr.std()),
                                sessions=tuple(names))


def make_localizer(name: str, geometry: ArrayGeometry, **kwargs: Any) -> Localizer:
    """Build a localizer by name.

    Args:
        name: "classical" or "onnx".
        geometry: the array.
        kwargs: classical: `calibration_path` (default models/artifacts/classical.json,
            uncalibrated default level if that file is missing), `full_scale_pa`, `c`,
            `r_min`, `r_max`; onnx: `model_path` (default models/artifacts/localizer.onnx).

    Raises:
        ValueError: unknown name. FileNotFoundError: a named file is missing.
    """
    if name == "classical":
        cal_path = kwargs.pop("calibration_path", None)
        kwargs.pop("model_path", None)
        if cal_path is not None:
            cal: ClassicalCalibration | None = ClassicalCalibration.from_json(cal_path)
        elif DEFAULT_CALIBRATION_PATH.is_file():
            cal = ClassicalCalibration.from_json(DEFAULT_CALIBRATION_PATH)
        else:
            cal = None
        return ClassicalLocalizer(geometry, calibration=cal, **kwargs)
    if name == "onnx":
        from gcs_plugin.onnx_localizer import OnnxLocalizer

        model_path = kwargs.get("model_path") or (DEFAULT_CALIBRATION_PATH.parent /
                                                  "localizer.onnx")
        return OnnxLocalizer(model_path, geometry)  # type: ignore[no-any-return]
    raise ValueError(f"unknown localizer {name!r} (choose from classical, onnx)")
