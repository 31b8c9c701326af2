"""Scenes and their noise.

A `Scene` says where the array is and what it hears besides the drone:

- `anechoic`: free field, no noise, no reflection, ideal microphones (verification).
- `rooftop`: MMAUD V1-like. Moderate urban ambient (52 dB SPL, -3 dB/octave),
  wind, one roof reflection (the roof 1.5 m below the array, coefficient 0.8:
  concrete/gravel), 30 degC / 75 % RH, drone ranges up to ~30 m.
- `carpark`: MMAUD V2-like. Louder ambient with a steeper traffic-like tilt
  (62 dB SPL, -4.5 dB/octave), a static machinery source (engine/generator hum)
  40-80 m away, asphalt reflection 0.9, drone ranges up to ~100 m.

Ambient noise is diffuse: it is synthesised in the STFT domain with the
cross-spectral coherence of a spherically isotropic field, Gamma_ij(f) =
sinc(2 pi f d_ij / c) (Cook et al., JASA 27, 1955), by mixing independent
Gaussian spectra with a square root of Gamma per bin (eigendecomposition). Wind
noise (turbulence at each capsule) is independent per microphone, low-pass
(2nd order at `wind_corner_hz`) with a slow log-normal gust envelope.

Microphone mismatch: per-mic gain (Gaussian, std `mic_gain_std_db`) and a
per-mic first-order high-pass corner drawn in `mic_highpass_hz`, which gives a
frequency-dependent phase mismatch (several degrees at the blade-pass
frequency), as MEMS capsules have.

Glossary: M microphones, N samples, B STFT bins, F frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfilt

from adapters.session import Site
from sim_harness.world.sources import P_REF

NOISE_NFFT = 1024
NOISE_HOP = NOISE_NFFT // 2


@dataclass(frozen=True)
class Scene:
    """A scene preset (every field may be overridden per session).

    Attributes:
        name: scene name.
        site: the array's site (written to meta.toml [site]).
        max_range_m: the largest drone range the scene is meant for, m.
        ambient_db: diffuse ambient level, dB SPL (broadband, 20 Hz-20 kHz); None = none.
        ambient_tilt_db_per_oct: spectral tilt of the ambient PSD, dB/octave.
        wind_db: wind noise level per mic, dB SPL; None = none.
        wind_corner_hz: corner of the wind-noise low-pass, Hz.
        gust_depth: std of the log-amplitude of the gust envelope (nepers).
        reflection_coeff: amplitude reflection coefficient of the ground/roof (0 = none).
        ground_z_m: height of the reflecting plane in the array frame, m (negative: below).
        temp_c: air temperature, deg C. humidity_pct: relative humidity, %.
        pressure_kpa: ambient pressure, kPa.
        air_absorption: apply ISO 9613-1 absorption.
        machinery_db: level at the array of a static machinery source, dB SPL; None = none.
        machinery_range_m: (min, max) distance of that source, m.
        mic_gain_std_db: std of per-mic gain mismatch, dB.
        mic_highpass_hz: (low, high) range of per-mic high-pass corners, Hz; None = none.
        full_scale_pa: pascals at digital full scale (120 dB SPL peak ~ a MEMS mic of
            -26 dBFS sensitivity at 94 dB SPL).
    """

    name: str
    site: Site
    max_range_m: float = 30.0
    ambient_db: float | None = None
    ambient_tilt_db_per_oct: float = -3.0
    wind_db: float | None = None
    wind_corner_hz: float = 100.0
    gust_depth: float = 0.5
    reflection_coeff: float = 0.0
    ground_z_m: float = -1.5
    temp_c: float = 20.0
    humidity_pct: float = 50.0
    pressure_kpa: float = 101.325
    air_absorption: bool = True
    machinery_db: float | None = None
    machinery_range_m: tuple[float, float] = (40.0, 80.0)
    mic_gain_std_db: float = 0.0
    mic_highpass_hz: tuple[float, float] | None = None
    full_scale_pa: float = 20.0


_NTU = Site(name="mmaud-ntu-rooftop", lat=1.34830, lon=103.68310, alt_amsl=45.0)
_CARPARK = Site(name="mmaud-carpark", lat=1.34560, lon=103.68020, alt_amsl=15.0)

SCENES: dict[str, Scene] = {
    "anechoic": Scene(name="anechoic", site=_NTU, max_range_m=30.0),
    "rooftop": Scene(
        name="rooftop", site=_NTU, max_range_m=30.0, ambient_db=52.0,
        ambient_tilt_db_per_oct=-3.0, wind_db=50.0, wind_corner_hz=100.0,
        reflection_coeff=0.8, ground_z_m=-1.5, temp_c=30.0, humidity_pct=75.0,
        mic_gain_std_db=0.5, mic_highpass_hz=(20.0, 60.0)),
    "carpark": Scene(
        name="carpark", site=_CARPARK, max_range_m=100.0, ambient_db=62.0,
        ambient_tilt_db_per_oct=-4.5, wind_db=52.0, wind_corner_hz=120.0,
        reflection_coeff=0.9, ground_z_m=-1.5, temp_c=30.0, humidity_pct=75.0,
        machinery_db=58.0, mic_gain_std_db=0.5, mic_highpass_hz=(20.0, 60.0)),
}


def get_scene(name: str) -> Scene:
    """Scene preset `name`; ValueError listing the known ones."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; choose from {', '.join(SCENES)}")
    return SCENES[name]


def db_to_pa(level_db: float) -> float:
    """RMS pressure (Pa) of a level in dB SPL."""
    return P_REF * 10 ** (level_db / 20)


def diffuse_coherence(mics: np.ndarray, freqs: np.ndarray, c: float) -> np.ndarray:
    """(B, M, M) coherence sinc(2 pi f d_ij / c) of a spherically isotropic field."""
    d = np.linalg.norm(mics[:, None, :] - mics[None, :, :], axis=-1)
    return np.sinc(2 * freqs[:, None, None] * d[None, :, :] / c)


def diffuse_noise(mics: np.ndarray, n: int, fs: int, c: float, level_db: float,
                  tilt_db_per_oct: float, rng: np.random.Generator) -> np.ndarray:
    """Diffuse ambient noise at the mics.

    Args:
        mics: (M, 3) m. n: N samples. fs: Hz. c: m/s.
        level_db: broadband level per mic, dB SPL. tilt_db_per_oct: PSD slope.
        rng: the noise's random stream.

    Returns:
        (M, N) float32 Pa with coherence sinc(k d) between mics and the given level.
    """
    M = mics.shape[0]
    freqs = np.fft.rfftfreq(NOISE_NFFT, 1.0 / fs)
    gam = diffuse_coherence(mics, freqs, c)
    lam, vec = np.linalg.eigh(gam)
    mix = vec * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]  # (B, M, M): mix mix^T = gam
    shape = np.where((freqs >= 20.0) & (freqs <= 20000.0),
                     (np.maximum(freqs, 20.0) / 1000.0) ** (tilt_db_per_oct / (20 * np.log10(2))),
                     0.0)
    win = np.sqrt(0.5 - 0.5 * np.cos(2 * np.pi * np.arange(NOISE_NFFT) / NOISE_NFFT)).astype(
        np.float32)
    mix32 = (mix * shape[:, None, None]).astype(np.float32)  # (B, M, M), spectral shape folded in
    n_frames = n // NOISE_HOP + 2
    out = np.zeros((M, (n_frames + 1) * NOISE_HOP), dtype=np.float32)
    step = 256
    for f0 in range(0, n_frames, step):
        f1 = min(f0 + step, n_frames)
        T = f1 - f0
        w = rng.standard_normal((freqs.size, M, 2 * T), dtype=np.float32)  # re/im interleaved
        # a real mixing matrix mixes re and im alike: mix the floats, then view as complex
        spec = np.matmul(mix32, w).view(np.complex64)  # (B, M, T)
        frames = np.fft.irfft(spec, n=NOISE_NFFT, axis=0).astype(np.float32, copy=False)
        frames *= win[:, None, None]  # (NFFT, M, T)
        s0 = f0 * NOISE_HOP
        out[:, s0:s0 + T * NOISE_HOP] += frames[:NOISE_HOP].transpose(1, 2, 0).reshape(M, -1)
        out[:, s0 + NOISE_HOP:s0 + (T + 1) * NOISE_HOP] += (
            frames[NOISE_HOP:].transpose(1, 2, 0).reshape(M, -1))
    x = out[:, NOISE_HOP:NOISE_HOP + n]
    power = sum(float(np.dot(row, row)) for row in x) / x.size
    x *= np.float32(db_to_pa(level_db) / (np.sqrt(power) + 1e-30))
    return x


def wind_noise(M: int, n: int, fs: int, level_db: float, corner_hz: float, gust_depth: float,
               rng: np.random.Generator, decimation: int = 8) -> np.ndarray:
    """(M, N) float32 Pa of wind noise, independent per mic, with gusts.

    Synthesised at fs / decimation (the 2nd-order low-pass at corner_hz leaves
    nothing above a few hundred Hz) and brought to fs by linear interpolation.
    """
    fs_w = fs / decimation
    n_w = n // decimation + 2
    sos = butter(2, corner_hz / (fs_w / 2), output="sos")
    pad = int(fs_w)
    out = np.empty((M, n), dtype=np.float32)
    n_ctrl = int(n / fs * 10) + 4
    t_ctrl = np.arange(n_ctrl) / 10.0
    frac = (np.arange(decimation) / decimation)[None, :]
    for m in range(M):
        x = sosfilt(sos, rng.standard_normal(n_w + pad))[pad:]
        g = sosfilt(butter(1, 0.5 / 5.0, output="sos"), rng.standard_normal(n_ctrl + 40))[40:]
        g = np.exp(gust_depth * g / (np.std(g) + 1e-12))
        x = x * np.interp(np.arange(n_w) / fs_w, t_ctrl, g)
        up = (x[:-1, None] + np.diff(x)[:, None] * frac).reshape(-1)[:n]
        out[m] = up * db_to_pa(level_db) / (np.sqrt(np.mean(up**2)) + 1e-30)
    return out


def apply_mic_mismatch(audio: np.ndarray, fs: int, gains_db: np.ndarray,
                       highpass_hz: np.ndarray | None) -> np.ndarray:
    """Per-mic gain (gains_db (M,)) and first-order high-pass (highpass_hz (M,) or None)."""
    out = np.empty_like(audio)
    for m in range(audio.shape[0]):
        x = audio[m].astype(np.float64)
        if highpass_hz is not None:
            x = sosfilt(butter(1, highpass_hz[m] / (fs / 2), btype="high", output="sos"), x)
        out[m] = (x * 10 ** (gains_db[m] / 20)).astype(np.float32)
    return out


def machinery_signal(n: int, fs: int, rng: np.random.Generator) -> np.ndarray:
    """(N,) float64 unit-RMS engine/generator hum: a 25-40 Hz firing comb plus rumble."""
    t = np.arange(n) / fs
    f0 = rng.uniform(25.0, 40.0)
    x = np.zeros(n)
    for h in range(1, 25):
        x += h**-0.7 * np.cos(2 * np.pi * f0 * h * t * (1 + 0.002 * np.sin(0.3 * t))
                              + rng.uniform(0, 2 * np.pi))
    rumble = sosfilt(butter(2, [30 / (fs / 2), 800 / (fs / 2)], btype="band", output="sos"),
                     rng.standard_normal(n))
    x = x / np.std(x) + 0.7 * rumble / np.std(rumble)
    return x / np.std(x)
