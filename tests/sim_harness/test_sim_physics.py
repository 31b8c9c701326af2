"""Physics acceptance tests of the simulator on anechoic sessions (issue 2 acceptance).

Each test has a seed and a tolerance; the GCC-PHAT here is our own small one.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from sim_harness.world.simulate import SimConfig, simulate_session

FS = 48000
QUIET = {"detune_pct": 0.0, "fm_pct": 0.0, "am_depth": 0.0, "drag_per_m": 0.0}


def gcc_phat_lag(x: np.ndarray, y: np.ndarray, max_lag: float, up: int = 32) -> float:
    """Lag (samples) of the GCC-PHAT peak of y relative to x (y(t) ~ x(t - lag))."""
    n = 2 * x.size
    w = np.hanning(x.size)  # no common rectangular edges at lag 0
    X = np.fft.rfft(x * w, n)
    Y = np.fft.rfft(y * w, n)
    R = np.conj(X) * Y
    R /= np.abs(R) + 1e-20
    cc = np.fft.irfft(R, n * up)
    cc = np.concatenate([cc[-int(max_lag * up) - 2:], cc[:int(max_lag * up) + 3]])
    lags = np.arange(-int(max_lag * up) - 2, int(max_lag * up) + 3) / up
    i = int(np.argmax(cc))
    a, b, c = cc[i - 1], cc[i], cc[i + 1]
    return float(lags[i] + 0.5 * (a - c) / (a - 2 * b + c) / up)


def write_csv(path: Path, t: np.ndarray, pos: np.ndarray) -> str:
    rows = ["t,x,y,z"] + [f"{a:.6f},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}"
                          for a, p in zip(t, pos, strict=True)]
    path.write_text("\n".join(rows) + "\n")
    return f"csv:{path}"


def static_csv(path: Path, p: tuple[float, float, float]) -> str:
    t = np.array([0.0, 100.0])
    return write_csv(path, t, np.array([p, p], dtype=float))


@pytest.mark.parametrize(("array", "traj", "seed"), [
    ("mmaud-rig", "synthetic:hover", 3),
    ("distributed-4", "synthetic:hover", 5),
    ("compact-4", "synthetic:hover", 7),
])
def test_gcc_phat_peak_matches_geometric_tdoa(array: str, traj: str, seed: int) -> None:
    # a hovering (slowly wandering) drone: over a 0.2 s window the TDOA moves << 0.25 samples
    s = simulate_session(SimConfig(scene="anechoic", array=array, trajectory=traj, drone="mavic2",
                                   duration_s=1.2, seed=seed, sample_format="float32"))
    c = s.scene["speed_of_sound_m_s"]
    mics = s.geometry.mic_positions
    assert s.truth is not None
    for tc in (0.4, 0.8):
        i0, i1 = int((tc - 0.1) * FS), int((tc + 0.1) * FS)
        # the window's sound left the drone r/c earlier: geometric TDOA at emission time
        p = s.truth.position_at(tc - np.linalg.norm(s.truth.position_at(tc)) / c)
        dist = np.linalg.norm(p - mics, axis=1)
        for i, j in combinations(range(mics.shape[0]), 2):
            expected = (dist[j] - dist[i]) / c * FS
            max_lag = np.linalg.norm(mics[i] - mics[j]) / c * FS + 2
            got = gcc_phat_lag(s.audio[i, i0:i1], s.audio[j, i0:i1], max_lag)
            assert abs(got - expected) < 0.25, (array, tc, i, j, got, expected)


def test_level_falls_6_db_per_doubling(tmp_path: Path) -> None:
    u = np.array([0.6, 0.64, 0.48])
    u /= np.linalg.norm(u)
    levels, dists = [], []
    for r in (4.0, 8.0, 16.0, 32.0):
        spec = static_csv(tmp_path / f"r{r}.csv", tuple(r * u))
        s = simulate_session(SimConfig(scene="anechoic", trajectory=spec, duration_s=2.0,
                                       seed=11, sample_format="float32"))
        x = s.audio[:, int(0.2 * FS):].astype(np.float64)
        levels.append(10 * np.log10(np.mean(x**2, axis=1)))
        dists.append(np.linalg.norm(r * u - s.geometry.mic_positions, axis=1))
    # dB drop per doubling of each mic's own distance, for each doubling step
    per_doubling = -np.diff(np.array(levels), axis=0) / np.diff(np.log2(np.array(dists)), axis=0)
    assert np.all(np.abs(per_doubling - 6.02) < 0.5), per_doubling


@pytest.mark.parametrize("direction", [+1, -1])
def test_doppler_of_radial_motion(tmp_path: Path, direction: int) -> None:
    v = 12.0
    u = np.array([0.8, 0.6, 0.0])
    t = np.linspace(0.0, 4.0, 41)
    r = 60.0 - v * t if direction > 0 else 12.0 + v * t
    spec = write_csv(tmp_path / "radial.csv", t, r[:, None] * u[None, :])
    s = simulate_session(SimConfig(scene="anechoic", drone="mavic2", trajectory=spec,
                                   duration_s=4.0, seed=2, sample_format="float32",
                                   drone_overrides=QUIET))
    c = s.scene["speed_of_sound_m_s"]
    f0 = s.scene["hover_bpf_hz"]
    x = s.audio[0, FS:3 * FS].astype(np.float64)
    nfft = 1 << 22
    spec_ = np.abs(np.fft.rfft(x * np.hanning(x.size), nfft))
    freqs = np.fft.rfftfreq(nfft, 1 / FS)
    for h in (1, 3):
        expected = h * f0 * c / (c - direction * v)
        band = (freqs > expected * 0.985) & (freqs < expected * 1.015)
        got = freqs[band][np.argmax(spec_[band])]
        assert abs(got / expected - 1) < 0.005, (h, got, expected)
        # and it is not the unshifted line
        assert abs(got / (h * f0) - 1) > 0.02


def test_ground_reflection_arrives_at_image_source_delay(tmp_path: Path) -> None:
    p = np.array([9.0, 5.0, 2.5])
    zg = -2.0
    spec = static_csv(tmp_path / "p.csv", tuple(p))
    base = SimConfig(scene="anechoic", trajectory=spec, duration_s=1.0, seed=4,
                     sample_format="float32")
    refl = SimConfig(**{**{k: getattr(base, k) for k in base.__dataclass_fields__},
                        "scene_overrides": {"reflection_coeff": 0.7, "ground_z_m": zg}})
    a = simulate_session(base)
    b = simulate_session(refl)
    c = a.scene["speed_of_sound_m_s"]
    img = p * [1, 1, -1] + [0, 0, 2 * zg]
    mics = a.geometry.mic_positions
    x = a.audio[:, int(0.2 * FS):].astype(np.float64)
    echo = b.audio[:, int(0.2 * FS):].astype(np.float64) - x
    for m in range(mics.shape[0]):
        r_d = np.linalg.norm(p - mics[m])
        r_i = np.linalg.norm(img - mics[m])
        expected = (r_i - r_d) / c * FS
        got = gcc_phat_lag(x[m], echo[m], expected + 20)
        assert abs(got - expected) < 0.25, (m, got, expected)
        ratio_db = 10 * np.log10(np.mean(echo[m] ** 2) / np.mean(x[m] ** 2))
        assert abs(ratio_db - 20 * np.log10(0.7 * r_d / r_i)) < 0.3, ratio_db
