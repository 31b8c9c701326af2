"""Domain randomization: draws of what a real field varies and a scene preset fixes.

A learned localizer trained on one scene preset and five drone profiles learns that
world (its reflection, its ambient spectrum, its five combs). `randomized(cfg, seed)`
returns the same flight with one seeded draw of every such quantity, as ordinary
`SimConfig` overrides (so the session is an ordinary session, its meta.toml records
every drawn value):

- the drone's source model beyond the profiles: hover blade-pass 120-450 Hz (log-uniform),
  2 or 3 blades, 6-14 harmonics decaying 1.5-5 dB each, broadband share -14..-2 dB and
  its band, whine, rotor detuning, FM and AM depths, source level 68-84 dB SPL at 1 m;
- the roof: reflection coefficient 0.3-0.95, plane 0.8-3 m below the array;
- the air: 0-40 degC (speed of sound 331-355 m/s), 30-95 % RH;
- ambient level 42-64 dB SPL and tilt -6..-1.5 dB/octave; wind 35-58 dB SPL, corner
  50-250 Hz, gust depth 0.2-0.9;
- the microphones within a MEMS datasheet's tolerances: gain std 0.2-1.0 dB (a +-1..3 dB
  sensitivity spec), high-pass corners drawn in 10-100 Hz (phase mismatch of several
  degrees at the blade-pass frequency);
- the sample clock: -5..+5 ppm against the truth's clock (`SimConfig.clock_offset_ppm`);
- the flight's heading: rotated by 0-360 deg about z.

The bounds are engineering ranges (what differs between sites and units), not fits.

Glossary: none (scalars only).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from sim_harness.world.simulate import SimConfig

DR_SEED_TAG = 0x4452  # "DR": keeps these draws apart from every other stream of a seed

DR_DRONE_PRIOR: dict[str, tuple[float, float]] = {
    "hover_bpf_hz": (120.0, 450.0),  # log-uniform
    "n_harmonics": (6, 14),  # integer, inclusive
    "harmonic_decay_db": (1.5, 5.0),
    "shaft_order_db": (-26.0, -12.0),
    "whine_db": (-25.0, -8.0),
    "detune_pct": (0.3, 3.0),
    "fm_pct": (0.2, 1.5),
    "am_depth": (0.05, 0.3),
    "broadband_db": (-14.0, -2.0),
    "source_level_db": (68.0, 84.0),
}
DR_BROADBAND_LOW_HZ = (200.0, 800.0)
DR_BROADBAND_HIGH_HZ = (3000.0, 10000.0)
DR_BLADES = (2, 3)

DR_SCENE_PRIOR: dict[str, tuple[float, float]] = {
    "reflection_coeff": (0.3, 0.95),
    "ground_z_m": (-3.0, -0.8),
    "temp_c": (0.0, 40.0),
    "humidity_pct": (30.0, 95.0),
    "ambient_db": (42.0, 64.0),
    "ambient_tilt_db_per_oct": (-6.0, -1.5),
    "wind_db": (35.0, 58.0),
    "wind_corner_hz": (50.0, 250.0),
    "gust_depth": (0.2, 0.9),
    "mic_gain_std_db": (0.2, 1.0),
}
DR_HIGHPASS_HZ = (10.0, 100.0)  # per-mic corners are drawn in [lo, hi] with lo < hi in this
DR_CLOCK_PPM = 5.0  # |offset| <= this


def draw_overrides(seed: int) -> tuple[dict[str, Any], dict[str, Any], float, float]:
    """One draw: (drone_overrides, scene_overrides, clock_offset_ppm, rotate_deg).
    The same seed gives the same draw."""
    rng = np.random.default_rng([DR_SEED_TAG, int(seed)])
    lo, hi = DR_DRONE_PRIOR["hover_bpf_hz"]
    drone: dict[str, Any] = {
        "name": f"dr-{int(seed)}",
        "n_blades": int(rng.choice(DR_BLADES)),
        "hover_bpf_hz": round(float(np.exp(rng.uniform(np.log(lo), np.log(hi)))), 1),
        "n_harmonics": int(rng.integers(int(DR_DRONE_PRIOR["n_harmonics"][0]),
                                        int(DR_DRONE_PRIOR["n_harmonics"][1]) + 1)),
    }
    for k, bounds in DR_DRONE_PRIOR.items():
        if k not in drone:
            drone[k] = round(float(rng.uniform(*bounds)), 3)
    drone["broadband_band_hz"] = (round(float(rng.uniform(*DR_BROADBAND_LOW_HZ)), 1),
                                  round(float(rng.uniform(*DR_BROADBAND_HIGH_HZ)), 1))
    scene: dict[str, Any] = {k: round(float(rng.uniform(*b)), 3)
                             for k, b in DR_SCENE_PRIOR.items()}
    a, b = np.sort(rng.uniform(*DR_HIGHPASS_HZ, size=2))
    scene["mic_highpass_hz"] = (round(float(a), 2), round(float(max(b, a + 1.0)), 2))
    ppm = round(float(rng.uniform(-DR_CLOCK_PPM, DR_CLOCK_PPM)), 3)
    rot = round(float(rng.uniform(0.0, 360.0)), 2)
    return drone, scene, ppm, rot


def randomized(cfg: SimConfig, seed: int) -> SimConfig:
    """`cfg` with one domain-randomization draw (module docstring) and noise seed `seed`;
    its own overrides are replaced by the draw's where both set a field."""
    drone, scene, ppm, rot = draw_overrides(seed)
    return dataclasses.replace(cfg, seed=int(seed),
                               drone_overrides={**cfg.drone_overrides, **drone},
                               scene_overrides={**cfg.scene_overrides, **scene},
                               clock_offset_ppm=ppm,
                               rotate_deg=(cfg.rotate_deg + rot) % 360.0)
