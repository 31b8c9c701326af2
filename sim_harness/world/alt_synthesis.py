"""A second, structurally different synthesis path: a held-out style, never for training.

`simulate_session` (sources.py + scenes.py) makes a drone a harmonic stack read from a
wavetable over diffuse, isotropic (sinc-coherent) ambient and independent wind. A model
fitted on that world can learn its fingerprints. This module writes sessions of the SAME
flights, array, format and calibration (full scale, fs, meta.toml, truth at 10 Hz) through
other physics, so a localizer's figures on it say how much it learned our simulator:

Source (`pulse_source`): each blade passage of each rotor is one aerodynamic pulse (a
Gaussian-derivative of width `PULSE_WIDTH_FRAC` of the blade-pass period) at the time
the shaft phase crosses the blade, with a fixed per-blade strength mismatch (+-12 %) and a
per-pulse timing jitter (2 % of the period) and strength jitter (8 %): the harmonics come
from the pulse train, not from a table, and fade into broadband as the jitter decorrelates
them. Loading noise: per-rotor band-limited noise (4th order, a vortex hump at 1.5-3 kHz)
amplitude-modulated at that rotor's blade passage (depth 0.3-0.8). Level: the profile's
source level (with its jitter) as the RMS at 1 m over the session, divided by the RMS of
the thrust envelope s(t)^2.

Reflection: frequency dependent (a porous roof): the image path hears the source
low-passed (1st order, 1.5 kHz) times the scene's coefficient, instead of a flat
coefficient.

Noise (`directional_ambient`, `common_gust_wind`): the ambient is three distant point
sources (traffic, a plant, a street) arriving as plane waves from low elevations, each
with its own coloured spectrum (1/f^1.4 with a hump, or mains-hum lines at 50 Hz
multiples) and a slow level drift, plus -20 dB of spatially white sensor self-noise:
directional and partly coherent, not isotropic. Wind: one gust envelope shared by every
capsule (a gust hits the whole rig), a 1st-order spectrum with a 30 Hz corner, bursts up
to x4.

Microphones: the scene's gain and high-pass mismatch (`scenes.apply_mic_mismatch`), drawn
from this module's own stream.

meta.toml [scene] records `synthesis = "alt-1"` beside the usual keys.

Glossary: M microphones, N samples, R rotors, B blades, F STFT frames, Nb bins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, fftconvolve, sosfilt

from adapters.arrays import get_array
from adapters.clock import DEFAULT_SESSION_UTC_START
from adapters.session import Session, Truth
from adapters.types import ArrayGeometry
from sim_harness.world.acoustics import PathSpec, propagate, speed_of_sound
from sim_harness.world.scenes import apply_mic_mismatch, db_to_pa
from sim_harness.world.simulate import (
    BLOCK,
    PRE_ROLL_S,
    TRUTH_RATE_HZ,
    SimConfig,
    _presence,
    _scene_meta,
    _session_duration,
)
from sim_harness.world.sources import CTRL_FS, P_REF, DroneProfile, rotor_speed_factor
from sim_harness.world.trajectories import Trajectory, load_trajectory

ALT_SYNTHESIS_VERSION = "alt-1"
PULSE_WIDTH_FRAC = 0.08  # pulse width / blade-pass period
BLADE_MISMATCH = 0.12
PULSE_TIME_JITTER = 0.02  # of the blade-pass period
PULSE_AMP_JITTER = 0.08
REFLECTION_LOWPASS_HZ = 1500.0
SELF_NOISE_REL_DB = -20.0
NOISE_NFFT = 2048
NOISE_HOP = NOISE_NFFT // 2
_STREAMS = {"source": 11, "ambient": 12, "wind": 13, "mics": 14}


@dataclass(frozen=True)
class AltSimConfig(SimConfig):
    """A `SimConfig` simulated by this module (`simulate_alt`) instead of `simulate_session`.

    Attributes:
        synthesis: the path's version tag (part of the session name's hash).
    """

    synthesis: str = ALT_SYNTHESIS_VERSION


def _rng(seed: int, part: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0xA17, _STREAMS[part]]))


def _slow(rng: np.random.Generator, n: int, rate_hz: float, bw_hz: float) -> np.ndarray:
    """(n,) unit-std noise low-passed to bw_hz at rate_hz."""
    sos = butter(1, bw_hz / (rate_hz / 2), output="sos")
    pad = int(5 * rate_hz / bw_hz)
    x = sosfilt(sos, rng.standard_normal(n + pad))[pad:]
    return x / (np.std(x) + 1e-12)


def pulse_source(profile: DroneProfile, ctrl_t: np.ndarray, speed: np.ndarray, t0_s: float,
                 n: int, fs: int, rng: np.random.Generator, gain: np.ndarray
                 ) -> tuple[np.ndarray, float]:
    """The drone's pressure at 1 m as blade-passage pulses plus modulated loading noise.

    Args:
        profile: blade count, hover blade-pass, level (and its jitter), detuning.
        ctrl_t: (Tc,) session times of the control grid, s. speed: (Tc,) rotor speed factor.
        t0_s: session time of sample 0, s. n: samples. fs: Hz.
        rng: the source's stream. gain: (Tc,) presence envelope in [0, 1].

    Returns:
        ((n,) float32 Pa at 1 m, the session's level in dB SPL at 1 m).
    """
    R, B = profile.n_rotors, profile.n_blades
    level_db = profile.source_level_db + rng.uniform(-profile.level_jitter_db,
                                                     profile.level_jitter_db)
    t = t0_s + np.arange(n) / fs
    g_rate = 2000.0
    tg = t0_s + np.arange(int(n / fs * g_rate) + 2) / g_rate
    sp = np.interp(tg, ctrl_t, speed)
    env_g = sp**2 * np.interp(tg, ctrl_t, gain)
    impulses = np.zeros(n + 1)
    loading = np.zeros(n, dtype=np.float64)
    hump = rng.uniform(1500.0, 3000.0)
    sos_load = butter(4, [300.0 / (fs / 2), min(8000.0, fs * 0.45) / (fs / 2)], btype="band",
                      output="sos")
    sos_hump = butter(2, [0.7 * hump / (fs / 2), 1.3 * hump / (fs / 2)], btype="band",
                      output="sos")
    for _r in range(R):
        detune = 1 + rng.standard_normal() * profile.detune_pct / 100
        wobble = 1 + 0.01 * _slow(rng, tg.size, g_rate, 1.0)
        bpf = profile.hover_bpf_hz * detune * sp * wobble  # (G,) Hz
        phase = rng.uniform() + np.concatenate([[0.0], np.cumsum(bpf[:-1]) / g_rate])
        k = np.arange(int(np.ceil(phase[0])), int(np.floor(phase[-1])))
        tk = np.interp(k, phase, tg)
        period = 1.0 / np.interp(tk, tg, bpf)
        tk = tk + rng.standard_normal(k.size) * PULSE_TIME_JITTER * period
        blade = 1 + BLADE_MISMATCH * rng.uniform(-1, 1, size=B)
        amp = (blade[k % B] * (1 + PULSE_AMP_JITTER * rng.standard_normal(k.size))
               * np.interp(tk, tg, env_g))
        pos = (tk - t0_s) * fs
        ok = (pos >= 0) & (pos < n - 1)
        i0 = pos[ok].astype(np.int64)
        fr = pos[ok] - i0
        np.add.at(impulses, i0, amp[ok] * (1 - fr))
        np.add.at(impulses, i0 + 1, amp[ok] * fr)
        depth = rng.uniform(0.3, 0.8)
        mod = 1 + depth * np.cos(2 * np.pi * np.interp(t, tg, phase))
        noise = sosfilt(sos_load, rng.standard_normal(n)) + 0.7 * sosfilt(
            sos_hump, rng.standard_normal(n))
        loading += noise * mod * np.interp(t, tg, env_g)
    width = PULSE_WIDTH_FRAC / profile.hover_bpf_hz  # s
    tau = np.arange(-4 * width, 4 * width, 1.0 / fs)
    pulse = -tau / width * np.exp(-0.5 * (tau / width) ** 2)  # Gaussian derivative
    tonal = fftconvolve(impulses[:n], pulse, mode="same")
    tonal /= np.sqrt(np.mean(tonal**2)) + 1e-30
    loading /= np.sqrt(np.mean(loading**2)) + 1e-30
    sig = tonal + 10 ** (profile.broadband_db / 20) * loading
    env_rms = float(np.sqrt(np.mean(env_g**2))) + 1e-12
    sig *= P_REF * 10 ** (level_db / 20) / (np.sqrt(np.mean(sig**2)) / env_rms + 1e-30)
    return sig.astype(np.float32), float(level_db)


def _plane_wave_noise(freqs: np.ndarray, shape: np.ndarray, drift: np.ndarray,
                      delay: np.ndarray, n: int, rng: np.random.Generator,
                      step: int = 256) -> np.ndarray:
    """(M, n) float64: Gaussian noise of amplitude spectrum shape (Nb,) times a per-frame
    gain drift (F,), heard at the mics with delays (M,) s; STFT synthesis with a sqrt-Hann
    window, hop NFFT / 2, `step` frames at a time."""
    M, F = delay.size, drift.size
    win = np.sqrt(0.5 - 0.5 * np.cos(2 * np.pi * np.arange(NOISE_NFFT) / NOISE_NFFT))
    steer = np.exp(-2j * np.pi * freqs[:, None] * delay[None, :])  # (Nb, M)
    out = np.zeros((M, (F + 1) * NOISE_HOP))
    for f0 in range(0, F, step):
        f1 = min(f0 + step, F)
        T = f1 - f0
        w = rng.standard_normal((freqs.size, T)) + 1j * rng.standard_normal((freqs.size, T))
        spec = (w * shape[:, None] * drift[None, f0:f1])[:, None, :] * steer[..., None]
        frames = np.fft.irfft(spec, n=NOISE_NFFT, axis=0) * win[:, None, None]  # (NFFT, M, T)
        s0 = f0 * NOISE_HOP
        out[:, s0:s0 + T * NOISE_HOP] += frames[:NOISE_HOP].transpose(1, 2, 0).reshape(M, -1)
        out[:, s0 + NOISE_HOP:s0 + (T + 1) * NOISE_HOP] += (
            frames[NOISE_HOP:].transpose(1, 2, 0).reshape(M, -1))
    return out[:, NOISE_HOP:NOISE_HOP + n]


def directional_ambient(mics: np.ndarray, n: int, fs: int, c: float, level_db: float,
                        rng: np.random.Generator) -> np.ndarray:
    """(M, n) float32 Pa: three coloured plane-wave sources plus sensor self-noise, total
    level `level_db` SPL per mic (module docstring)."""
    M = mics.shape[0]
    freqs = np.fft.rfftfreq(NOISE_NFFT, 1.0 / fs)
    F = n // NOISE_HOP + 2
    out = np.zeros((M, n), dtype=np.float32)
    centre = mics - mics.mean(axis=0)
    f_ok = (freqs >= 20.0) & (freqs <= 16000.0)
    for kind in ("traffic", "plant", "street"):
        az = rng.uniform(0, 2 * np.pi)
        el = rng.uniform(-0.05, 0.25)
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        delay = -(centre @ d) / c  # (M,) s, a plane wave from direction d
        if kind == "plant":  # mains hum lines over a low rumble
            shape = 0.3 * (np.maximum(freqs, 20.0) / 100.0) ** -1.0
            for h in range(1, 8):
                shape = shape + 3.0 * np.exp(-0.5 * ((freqs - 50.0 * h) / 4.0) ** 2) / h
        else:
            f_hump = rng.uniform(60.0, 400.0)
            shape = ((np.maximum(freqs, 20.0) / 1000.0) ** -0.7
                     * (1 + 2.0 * np.exp(-0.5 * (np.log(np.maximum(freqs, 1.0) / f_hump)
                                                 / 0.5) ** 2)))
        shape = np.where(f_ok, shape, 0.0)
        drift = np.exp(0.4 * _slow(rng, F, fs / NOISE_HOP, 0.05))  # (F,)
        x = _plane_wave_noise(freqs, shape, drift, delay, n, rng)
        out += (x * (db_to_pa(level_db - 4.77) / (np.sqrt(np.mean(x**2)) + 1e-30))
                ).astype(np.float32)
    out += (rng.standard_normal((M, n)) * db_to_pa(level_db + SELF_NOISE_REL_DB)
            ).astype(np.float32)
    return out


def common_gust_wind(M: int, n: int, fs: int, level_db: float, rng: np.random.Generator
                     ) -> np.ndarray:
    """(M, n) float32 Pa: independent turbulence per capsule (1st order, 30 Hz corner)
    under one gust envelope shared by all capsules, bursts up to x4; RMS `level_db` SPL."""
    sos = butter(1, 30.0 / (fs / 2), output="sos")
    rate = 20.0
    g = _slow(rng, int(n / fs * rate) + 2, rate, 0.3)
    env = np.clip(np.exp(0.8 * g), 0.2, 4.0)
    e = np.interp(np.arange(n) / fs, np.arange(g.size) / rate, env)
    out = np.empty((M, n), dtype=np.float32)
    for m in range(M):
        x = sosfilt(sos, rng.standard_normal(n)) * e
        out[m] = x * db_to_pa(level_db) / (np.sqrt(np.mean(x**2)) + 1e-30)
    return out


def simulate_alt(cfg: SimConfig, progress: bool = False) -> Session:
    """Simulate one session through this module's physics (module docstring). One drone,
    no site placement, no machinery (ValueError otherwise)."""
    del progress  # no progress bar: a session of 300 s takes well under a minute
    if cfg.extra_drones:
        raise ValueError("the alternate synthesis path simulates one drone; got extra_drones")
    scene = cfg.resolved_scene()
    profile = cfg.resolved_drone()
    mics = get_array(cfg.array)
    M = mics.shape[0]
    fs = cfg.fs
    c = speed_of_sound(scene.temp_c)
    tr = load_trajectory(cfg.trajectory, cfg.seed, cfg.duration_s, scene.max_range_m)
    if tr is None:
        raise ValueError("the alternate synthesis path needs a drone (trajectory 'none')")
    if cfg.range_scale != 1.0:
        tr = tr.scaled(cfg.range_scale)
    if cfg.rotate_deg != 0.0:
        tr = tr.rotated(cfg.rotate_deg)
    traj: Trajectory = tr
    dur = _session_duration(cfg, traj)
    n = int(round(dur * fs))
    start = cfg.start_s
    ground_z = scene.ground_z_m

    def direct(t: np.ndarray) -> np.ndarray:
        return np.asarray(traj.position(start + t))

    def image(t: np.ndarray) -> np.ndarray:
        p = direct(t).copy()
        p[..., 2] = 2 * ground_z - p[..., 2]
        return p

    t0 = -PRE_ROLL_S
    n_src = int(np.ceil((dur + PRE_ROLL_S + 0.05) * fs))
    ctrl_t = np.arange(t0 - 0.2, dur + 0.3, 1.0 / CTRL_FS)
    vel = np.asarray(traj.velocity(start + ctrl_t))
    acc = np.asarray(traj.acceleration(start + ctrl_t))
    speed = rotor_speed_factor(vel, acc, profile.drag_per_m)
    src, level_db = pulse_source(profile, ctrl_t, speed, t0, n_src, fs, _rng(cfg.seed, "source"),
                                 _presence(cfg, ctrl_t))
    absorption = ((scene.temp_c, scene.humidity_pct, scene.pressure_kpa)
                  if scene.air_absorption else None)
    audio = propagate(src, t0, fs, [PathSpec("direct", direct, 1.0)], mics, n, c, absorption,
                      BLOCK)
    if scene.reflection_coeff > 0:
        lp = sosfilt(butter(1, REFLECTION_LOWPASS_HZ / (fs / 2), output="sos"),
                     src.astype(np.float64)).astype(np.float32)
        audio += propagate(lp, t0, fs, [PathSpec("reflection", image, scene.reflection_coeff)],
                           mics, n, c, absorption, BLOCK)
    if scene.ambient_db is not None:
        audio += directional_ambient(mics, n, fs, c, scene.ambient_db, _rng(cfg.seed, "ambient"))
    if scene.wind_db is not None:
        audio += common_gust_wind(M, n, fs, scene.wind_db, _rng(cfg.seed, "wind"))
    rng_m = _rng(cfg.seed, "mics")
    gains_db = rng_m.standard_normal(M) * scene.mic_gain_std_db
    hp = None if scene.mic_highpass_hz is None else rng_m.uniform(*scene.mic_highpass_hz, size=M)
    if scene.mic_gain_std_db > 0 or hp is not None:
        audio = apply_mic_mismatch(audio, fs, gains_db, hp)
    audio /= np.float32(scene.full_scale_pa)
    tk = np.arange(int(np.ceil(dur * TRUTH_RATE_HZ - 1e-9))) / TRUTH_RATE_HZ
    truth = Truth(t=tk, pos=direct(tk), present=_presence(cfg, tk) > 0.5)
    meta = _scene_meta(cfg, scene, profile, dur, c, traj)
    meta |= {"synthesis": ALT_SYNTHESIS_VERSION, "source_level_db": round(level_db, 3),
             "hover_bpf_hz": profile.hover_bpf_hz,
             "mic_gain_db": [round(float(v), 4) for v in gains_db],
             "mic_highpass_hz": [] if hp is None else [round(float(v), 3) for v in hp],
             "clipped_fraction": float(np.mean(np.abs(audio) >= 1.0))}
    geometry = ArrayGeometry(mic_positions=mics, fs=fs, array_id=cfg.array_id or cfg.array)
    return Session(geometry=geometry, audio=audio, sample_format=cfg.sample_format,
                   full_scale_pa=scene.full_scale_pa, site=scene.site, scene=meta,
                   truth=truth, utc_start=DEFAULT_SESSION_UTC_START, simulated=True)
