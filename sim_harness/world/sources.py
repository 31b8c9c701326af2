"""Drone source signals: the pressure a drone radiates, referred to 1 m.

Model, per rotor r of R rotors with B blades (a wavetable of one shaft
revolution, read at the instantaneous shaft rate):

- shaft rate f_r(t) = f_hover (1 + d_r) s(t) (1 + FM_r(t)); blade-pass frequency
  BPF = B f_r. d_r is a fixed per-rotor detuning (Gaussian, std `detune_pct`),
  FM_r a slow random process (std `fm_pct`, ~2 Hz bandwidth: turbulence and
  attitude control), s(t) the rotor speed factor from thrust (`rotor_speed_factor`:
  thrust T ~ omega^2 so s = sqrt(T / T_hover), T from the trajectory's acceleration,
  gravity and a quadratic drag term).
- blade-pass harmonics h = 1..H decaying `harmonic_decay_db` per harmonic; shaft-rate
  orders between them (blade/rotor imbalance) `shaft_order_db` below; motor whine
  at shaft order `whine_order` (electrical commutation: 7 pole pairs x 6 steps = 42,
  which lands in 2-8 kHz for these shaft rates), `whine_db` relative to the BPF line.
- random AM per rotor (depth `am_depth`, ~5 Hz bandwidth), amplitude ~ s(t)^2.
- broadband rotor noise: band-pass noise (`broadband_band_hz`), `broadband_db`
  relative to the tonal power, modulated at the blade passage of rotor 0.
- level: total hover power at 1 m = `source_level_db` SPL (re 20 uPa), plus a
  seeded per-session offset uniform in +-`level_jitter_db`, so that level alone
  does not give range.

Where the numbers come from (they are engineering estimates, not measurements):
rotor and blade counts and prop sizes are from the DJI product specifications
(Mavic 2: 8743F 2-blade; Mavic 3: 9453F 2-blade; Phantom 4: 9450 2-blade;
Avata: 2.9-inch 3-blade ducted; Matrice 300 RTK: 2110 21-inch 2-blade). Hover
BPFs follow the figures the simulator was specified with (Phantom 4 ~185 Hz, Mavic 2 ~200 Hz, all in
150-400 Hz), consistent with the BPF ranges reported for small quadcopters in
Kloet, Watkins & Clothier, "Acoustic signature measurement of small multi-rotor
unmanned aircraft systems", Int. J. Micro Air Vehicles 9(1), 2017; larger props
turn slower (M300 at the low end, the small ducted 3-blade Avata at the top).
Source levels 70-80 dB SPL at 1 m follow the same specification; heavier/FPV types louder.
Harmonic decay, detuning, AM/FM depths and the broadband share are chosen to
give the comb-of-lines-over-broadband look of MMAUD spectrograms.

Glossary: R rotors, N samples, Tc control-rate samples, K wavetable orders.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

P_REF = 20e-6  # Pa, reference pressure of dB SPL
G = 9.81  # m/s^2
TABLE_SIZE = 8192
CTRL_FS = 100.0  # Hz, rate of the slow control signals (rotor speed, AM, FM)
CHUNK = 48000  # samples per synthesis chunk (fixed: same seed -> same bytes)


@dataclass(frozen=True)
class DroneProfile:
    """Acoustic profile of one drone type (see the module docstring for sources).

    Attributes:
        name: profile name (`mavic2`, ...).
        n_rotors: R.
        n_blades: B, blades per rotor.
        hover_bpf_hz: blade-pass frequency in hover, Hz.
        n_harmonics: H, blade-pass harmonics synthesised.
        harmonic_decay_db: level drop per blade-pass harmonic, dB.
        shaft_order_db: level of non-blade shaft orders relative to the decayed comb, dB.
        whine_order: shaft order of the motor whine.
        whine_db: whine level relative to the BPF line, dB.
        detune_pct: std of the fixed per-rotor speed detuning, %.
        fm_pct: std of the random per-rotor speed modulation, %.
        am_depth: std of the random per-rotor amplitude modulation (fraction).
        broadband_db: broadband power relative to tonal power, dB.
        broadband_band_hz: (low, high) band of the broadband noise, Hz.
        source_level_db: hover level at 1 m, dB SPL.
        level_jitter_db: per-session level offset drawn uniformly in +-this, dB.
        drag_per_m: quadratic drag / mass, 1/m (thrust needed against airspeed).
    """

    name: str
    n_rotors: int
    n_blades: int
    hover_bpf_hz: float
    n_harmonics: int = 10
    harmonic_decay_db: float = 3.0
    shaft_order_db: float = -18.0
    whine_order: int = 42
    whine_db: float = -15.0
    detune_pct: float = 1.5
    fm_pct: float = 0.6
    am_depth: float = 0.15
    broadband_db: float = -8.0
    broadband_band_hz: tuple[float, float] = (400.0, 6000.0)
    source_level_db: float = 75.0
    level_jitter_db: float = 3.0
    drag_per_m: float = 0.02

    @property
    def hover_shaft_hz(self) -> float:
        """Shaft (rotor revolution) rate in hover, Hz."""
        return self.hover_bpf_hz / self.n_blades

    def harmonic_bpfs_hz(self, speed_factor: float = 1.0) -> np.ndarray:
        """(H,) blade-pass harmonic frequencies at a rotor speed factor, Hz."""
        return self.hover_bpf_hz * speed_factor * np.arange(1, self.n_harmonics + 1)


DRONE_PROFILES: dict[str, DroneProfile] = {
    "mavic2": DroneProfile("mavic2", 4, 2, 200.0, source_level_db=75.0),
    "mavic3": DroneProfile("mavic3", 4, 2, 175.0, source_level_db=76.0),
    "phantom4": DroneProfile("phantom4", 4, 2, 185.0, source_level_db=78.0),
    "avata": DroneProfile("avata", 4, 3, 380.0, n_harmonics=8, harmonic_decay_db=4.0,
                          broadband_db=-5.0, source_level_db=80.0),
    "m300": DroneProfile("m300", 4, 2, 150.0, n_harmonics=12, harmonic_decay_db=2.5,
                         source_level_db=80.0),
}


# A prior over small multirotor types, for drones a localizer never heard (the
# policy's training and validation sets `rooftop-train-types`, `rooftop-val-types`).
# Ranges are generic, not fitted to any profile above: hover blade-pass 150-400 Hz
# and source levels 70-80 dB SPL at 1 m are the figures the simulator was specified with for small
# quadcopters (the profiles above follow them too); 2- or 3-blade props; the comb's
# shape (harmonic count and decay, broadband share, whine, modulation depths) around
# the DroneProfile defaults. A draw is a `drone_overrides` mapping for SimConfig.
NOVEL_TYPE_PRIOR: dict[str, tuple[float, float]] = {
    "hover_bpf_hz": (150.0, 400.0),  # log-uniform
    "source_level_db": (70.0, 80.0),
    "n_harmonics": (8, 12),  # integer, inclusive
    "harmonic_decay_db": (2.0, 4.5),
    "broadband_db": (-10.0, -4.0),
    "whine_db": (-20.0, -10.0),
    "detune_pct": (0.8, 2.2),
    "fm_pct": (0.3, 1.0),
    "am_depth": (0.08, 0.22),
}
NOVEL_TYPE_BLADES = (2, 3)


def novel_drone_overrides(seed: int) -> dict[str, float | int | str]:
    """`drone_overrides` of a drone type drawn from NOVEL_TYPE_PRIOR (same seed, same type).

    The draw sets every acoustic field of DroneProfile but the rotor count (4) and the
    drag; its `name` is `novel-SEED`.
    """
    rng = np.random.default_rng([0x6E6F76, int(seed)])
    pr = NOVEL_TYPE_PRIOR
    lo, hi = pr["hover_bpf_hz"]
    out: dict[str, float | int | str] = {
        "name": f"novel-{int(seed)}",
        "n_blades": int(rng.choice(NOVEL_TYPE_BLADES)),
        "hover_bpf_hz": round(float(np.exp(rng.uniform(np.log(lo), np.log(hi)))), 1),
        "n_harmonics": int(rng.integers(int(pr["n_harmonics"][0]), int(pr["n_harmonics"][1]) + 1)),
    }
    for k, bounds in pr.items():  # the uniform ones, in the prior's order
        if k not in out:
            out[k] = round(float(rng.uniform(*bounds)), 3)
    return out


def get_profile(name: str) -> DroneProfile:
    """Profile `name`; ValueError listing the known ones."""
    if name not in DRONE_PROFILES:
        raise ValueError(f"unknown drone {name!r}; choose from {', '.join(DRONE_PROFILES)}")
    return DRONE_PROFILES[name]


@dataclass(frozen=True)
class SourceSignal:
    """A synthesised source signal.

    Attributes:
        signal: (N,) float32 pressure referred to 1 m, Pa, sampled at fs.
        t0_s: session time of sample 0 (emission time), s (may be negative: pre-roll).
        fs: sample rate, Hz.
        ctrl_t: (Tc,) session times of the control signals, s.
        shaft_hz: (R, Tc) instantaneous shaft rate of each rotor, Hz.
        level_db: this session's hover level at 1 m, dB SPL (profile + seeded offset).
    """

    signal: np.ndarray
    t0_s: float
    fs: int
    ctrl_t: np.ndarray
    shaft_hz: np.ndarray
    level_db: float


def rotor_speed_factor(vel: np.ndarray, acc: np.ndarray, drag_per_m: float) -> np.ndarray:
    """Rotor speed relative to hover from the flight: s = sqrt(|a + g z + k v|v|| / g).

    Args:
        vel: (T, 3) m/s. acc: (T, 3) m/s^2. drag_per_m: k, 1/m.

    Returns:
        (T,) speed factor, clipped to [0.6, 1.5] (motor limits).
    """
    need = acc + np.array([0.0, 0.0, G]) + drag_per_m * vel * np.linalg.norm(vel, axis=-1,
                                                                            keepdims=True)
    return np.clip(np.sqrt(np.linalg.norm(need, axis=-1) / G), 0.6, 1.5)


def _slow_noise(rng: np.random.Generator, n: int, bandwidth_hz: float) -> np.ndarray:
    """(n,) unit-std Gaussian noise low-passed to `bandwidth_hz` at CTRL_FS."""
    sos = butter(2, bandwidth_hz / (CTRL_FS / 2), output="sos")
    pad = int(5 * CTRL_FS / bandwidth_hz)
    x = sosfilt(sos, rng.standard_normal(n + pad))[pad:]
    return x / (np.std(x) + 1e-12)


def _wavetable(profile: DroneProfile, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """One shaft revolution (TABLE_SIZE,) with random order phases, and its mean power."""
    B, H = profile.n_blades, profile.n_harmonics
    orders = np.arange(1, B * H + 1)
    amp = 10 ** (-profile.harmonic_decay_db * (orders / B - 1) / 20)
    amp = np.where(orders % B == 0, amp, amp * 10 ** (profile.shaft_order_db / 20))
    orders = np.append(orders, profile.whine_order)
    amp = np.append(amp, 10 ** (profile.whine_db / 20))
    phase = rng.uniform(0, 2 * np.pi, size=orders.size)
    theta = 2 * np.pi * np.arange(TABLE_SIZE) / TABLE_SIZE
    table = (amp[:, None] * np.cos(orders[:, None] * theta[None, :] + phase[:, None])).sum(0)
    return np.append(table, table[0]), float(np.sum(amp**2) / 2)


def _lerp_rows(v: np.ndarray, step: int) -> np.ndarray:
    """Linear interpolation of (R, G) values spaced `step` samples apart: (R, (G-1) step)."""
    frac = np.arange(step) / step
    return (v[:, :-1, None] + np.diff(v, axis=1)[:, :, None] * frac).reshape(v.shape[0], -1)


def synthesize_source(profile: DroneProfile, ctrl_t: np.ndarray, speed_factor: np.ndarray,
                      t0_s: float, n_samples: int, fs: int, rng: np.random.Generator,
                      gain: np.ndarray | None = None) -> SourceSignal:
    """Synthesise the drone's pressure at 1 m.

    Args:
        profile: drone type.
        ctrl_t: (Tc,) session times of the control grid (at CTRL_FS), s; must cover
            [t0_s, t0_s + n_samples / fs].
        speed_factor: (Tc,) rotor speed factor s(t) on that grid (`rotor_speed_factor`).
        t0_s: session time of the first sample, s.
        n_samples: N.
        fs: sample rate, Hz.
        rng: the source's random stream (detuning, phases, AM/FM, broadband, level).
        gain: optional (Tc,) extra envelope in [0, 1] (0 = drone absent).

    Returns:
        SourceSignal with signal (N,) float32 Pa at 1 m.
    """
    R = profile.n_rotors
    Tc = ctrl_t.size
    level_db = profile.source_level_db + rng.uniform(-profile.level_jitter_db,
                                                     profile.level_jitter_db)
    detune = 1 + rng.standard_normal(R) * profile.detune_pct / 100
    fm = np.stack([_slow_noise(rng, Tc, 2.0) for _ in range(R)]) * profile.fm_pct / 100
    am = np.stack([_slow_noise(rng, Tc, 5.0) for _ in range(R)]) * profile.am_depth
    shaft_hz = profile.hover_shaft_hz * detune[:, None] * speed_factor[None, :] * (1 + fm)
    env = np.clip(1 + am, 0.0, None) * speed_factor[None, :] ** 2
    if gain is not None:
        env = env * gain[None, :]
    tables, powers = zip(*(_wavetable(profile, rng) for _ in range(R)), strict=True)
    tonal_power = float(np.sum(powers))
    bb_power = tonal_power * 10 ** (profile.broadband_db / 10)
    lo, hi = profile.broadband_band_hz
    sos = butter(2, [lo / (fs / 2), min(hi / (fs / 2), 0.95)], btype="band", output="sos")
    imp = np.zeros(fs)
    imp[0] = 1.0
    bb_gain = np.sqrt(bb_power / np.sum(sosfilt(sos, imp) ** 2))
    scale = P_REF * 10 ** (level_db / 20) / np.sqrt(tonal_power + bb_power)
    zi = sosfilt_zi(sos) * 0.0
    cycles = rng.uniform(0, 1, size=R)
    # control signals on a grid aligned with the samples (every `step` samples)
    step = max(int(round(fs / CTRL_FS)), 1)
    g_t = t0_s + np.arange(n_samples // step + 3) * step / fs
    f_g = np.stack([np.interp(g_t, ctrl_t, shaft_hz[r]) for r in range(R)])
    e_g = np.stack([np.interp(g_t, ctrl_t, env[r]) for r in range(R)])
    flat = np.concatenate(tables)  # R tables of TABLE_SIZE + 1
    dflat = np.append(np.diff(flat), 0.0)  # slope to the next entry (lerp in one gather)
    base = (np.arange(R) * (TABLE_SIZE + 1))[:, None]
    chunk = step * max(CHUNK // step, 1)
    out = np.empty(n_samples, dtype=np.float32)
    for i0 in range(0, n_samples, chunk):
        i1 = min(i0 + chunk, n_samples)
        j0 = i0 // step
        j1 = -(-i1 // step) + 1
        f = _lerp_rows(f_g[:, j0:j1], step)[:, :i1 - i0]  # (R, L) Hz
        e = _lerp_rows(e_g[:, j0:j1], step)[:, :i1 - i0]
        cyc = cycles[:, None] + np.cumsum(f, axis=1) / fs
        cycles = cyc[:, -1] % 1.0
        pos = (cyc % 1.0) * TABLE_SIZE
        k = pos.astype(np.int64)
        frac = pos - k
        k += base
        tone = flat[k] + frac * dflat[k]
        sig = np.einsum("rl,rl->l", tone, e)
        blade = 1 + 0.5 * np.cos(2 * np.pi * profile.n_blades * cyc[0])
        bb, zi = sosfilt(sos, rng.standard_normal(i1 - i0), zi=zi)
        sig += bb_gain * bb * blade * e[0]
        out[i0:i1] = scale * sig
    return SourceSignal(signal=out, t0_s=float(t0_s), fs=int(fs), ctrl_t=ctrl_t,
                        shaft_hz=shaft_hz, level_db=float(level_db))
