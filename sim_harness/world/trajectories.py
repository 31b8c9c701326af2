"""Drone trajectories: MMAUD flights, CSV files, synthetic flights.

A `Trajectory` holds knots `t (K,)` seconds and `pos (K, 3)` metres in the
array's ENU frame and interpolates them smoothly (C2 cubic spline) to any time,
e.g. the audio rate; before the first / after the last knot it holds the end
position (velocity 0).

Specs understood by `load_trajectory`:

- `mmaud:NAME`  one of the MMAUD V1 ground-truth flights packaged in
  `sim_harness/data/NAME_gt.csv` (Mavic2, Mavic3, Phantom4, Avata, M300).
  Time is re-based to start at 0; the ~10 Hz knots are resampled onto an exact
  10 Hz grid and smoothed with a Gaussian of sigma 0.15 s, because the raw
  ground truth jitters by centimetres per step, which as a spline would mean
  unphysical accelerations (rotor-speed and Doppler artefacts).
- `csv:PATH`    a CSV with header `t,x,y,z` (or `timestamp,x,y,z`); time re-based
  to 0, knots used as given (no smoothing).
- `synthetic:KIND` with KIND in hover, pass, orbit, approach: a flight drawn
  from the seed, within the scene's maximum range.
- `none`        no drone (`load_trajectory` returns None).

Glossary: K knots, T query times.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

DATA_DIR = Path(__file__).resolve().parent / "data"
MMAUD_FLIGHTS = ("Mavic2", "Mavic3", "Phantom4", "Avata", "M300")
SYNTHETIC_KINDS = ("hover", "pass", "orbit", "approach")
MMAUD_SMOOTH_SIGMA_S = 0.15
MMAUD_GRID_DT_S = 0.1


@dataclass(frozen=True)
class Trajectory:
    """A smooth flight path.

    Attributes:
        t: (K,) float64 knot times, seconds, strictly increasing, K >= 2.
        pos: (K, 3) float64 knot positions, metres, array ENU frame.
        name: the spec it came from (for meta.toml).
    """

    t: np.ndarray
    pos: np.ndarray
    name: str = ""
    _spline: CubicSpline = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        pos = np.asarray(self.pos, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 2 or pos.shape != (t.shape[0], 3):
            raise ValueError(
                f"trajectory needs t (K>=2,) and pos (K,3), got {t.shape}, {pos.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(pos))):
            raise ValueError(f"trajectory {self.name!r} has non-finite values")
        if np.any(np.diff(t) <= 0):
            raise ValueError(f"trajectory {self.name!r}: t is not strictly increasing")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "pos", pos)
        object.__setattr__(self, "_spline", CubicSpline(t, pos, axis=0))

    @property
    def duration_s(self) -> float:
        """Seconds from the first to the last knot."""
        return float(self.t[-1] - self.t[0])

    def _eval(self, tq: np.ndarray | float, nu: int) -> np.ndarray:
        tt = np.asarray(tq, dtype=np.float64)
        tc = np.clip(tt, self.t[0], self.t[-1])
        out = np.asarray(self._spline(tc, nu))
        if nu > 0:
            out = np.where(((tt < self.t[0]) | (tt > self.t[-1]))[..., None], 0.0, out)
        return out

    def position(self, tq: np.ndarray | float) -> np.ndarray:
        """Position(s) at times tq: (..., 3) metres (held constant outside the knots)."""
        return self._eval(tq, 0)

    def velocity(self, tq: np.ndarray | float) -> np.ndarray:
        """Velocity (..., 3) m/s."""
        return self._eval(tq, 1)

    def acceleration(self, tq: np.ndarray | float) -> np.ndarray:
        """Acceleration (..., 3) m/s^2."""
        return self._eval(tq, 2)

    def scaled(self, factor: float) -> Trajectory:
        """The same flight with every position scaled by `factor` about the array origin."""
        if not factor > 0:
            raise ValueError(f"range scale must be > 0, got {factor!r}")
        return Trajectory(t=self.t, pos=self.pos * factor, name=self.name)

    def rotated(self, deg: float) -> Trajectory:
        """The same flight rotated by `deg` degrees counter-clockwise about the array's z axis.

        Heights, speeds, turns and the roof reflection geometry are unchanged; only the
        directions from which the array hears the drone change (used to augment training).
        """
        a = np.radians(float(deg))
        rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0],
                        [0.0, 0.0, 1.0]])
        return Trajectory(t=self.t, pos=self.pos @ rot.T, name=self.name)


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"trajectory CSV {path} does not exist")
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r]
    if not rows:
        raise ValueError(f"trajectory CSV {path} is empty")
    header = [h.strip().lower() for h in rows[0]]
    if header[:4] not in (["t", "x", "y", "z"], ["timestamp", "x", "y", "z"]):
        raise ValueError(f"trajectory CSV {path}: header {rows[0]} is not t,x,y,z")
    try:
        body = np.array([[float(v) for v in r[:4]] for r in rows[1:]], dtype=np.float64)
    except (ValueError, IndexError) as exc:
        raise ValueError(f"trajectory CSV {path}: malformed row ({exc})") from exc
    if body.ndim != 2 or body.shape[0] < 2:
        raise ValueError(f"trajectory CSV {path}: needs at least 2 rows")
    return body[:, 0] - body[0, 0], body[:, 1:4]


def load_mmaud(name: str) -> Trajectory:
    """The packaged MMAUD V1 flight `name` (see module docstring for the smoothing)."""
    match = [f for f in MMAUD_FLIGHTS if f.lower() == name.lower()]
    if not match:
        raise ValueError(f"unknown MMAUD flight {name!r}; choose from {', '.join(MMAUD_FLIGHTS)}")
    t, pos = _read_csv(DATA_DIR / f"{match[0]}_gt.csv")
    grid = np.arange(0.0, t[-1] + 1e-9, MMAUD_GRID_DT_S)
    p = np.stack([np.interp(grid, t, pos[:, a]) for a in range(3)], axis=-1)
    p = gaussian_filter1d(p, MMAUD_SMOOTH_SIGMA_S / MMAUD_GRID_DT_S, axis=0, mode="nearest")
    return Trajectory(t=grid, pos=p, name=f"mmaud:{match[0]}")


def synthetic_trajectory(kind: str, seed: int, duration_s: float, max_range_m: float) -> Trajectory:
    """A seeded synthetic flight of `duration_s` seconds within `max_range_m` of the array.

    hover: wanders within ~0.5 m of a point; pass: a straight pass at 3-10 m/s;
    orbit: a circle around the array at 2-6 m/s; approach: a radial run from
    near max range to ~5 m at 2-8 m/s. Heights 3-25 m above the array.
    """
    if kind not in SYNTHETIC_KINDS:
        raise ValueError(f"unknown synthetic trajectory {kind!r}; choose from {SYNTHETIC_KINDS}")
    if not duration_s > 0:
        raise ValueError(f"synthetic trajectory needs duration_s > 0, got {duration_s!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7, SYNTHETIC_KINDS.index(kind)]))
    t = np.arange(0.0, duration_s + 0.1 + 1e-9, 0.1)
    az = rng.uniform(0, 2 * np.pi)
    height = rng.uniform(3.0, min(25.0, 0.5 * max_range_m))
    horiz_max = np.sqrt(max(max_range_m**2 - height**2, 25.0))
    if kind == "hover":
        r = rng.uniform(4.0, 0.8 * horiz_max)
        centre = np.array([r * np.cos(az), r * np.sin(az), height])
        wander = np.zeros((t.size, 3))
        for a in range(3):
            for f in rng.uniform(0.02, 0.2, size=3):
                wander[:, a] += 0.15 * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
        pos = centre + wander
    elif kind == "pass":
        d = rng.uniform(3.0, 0.5 * horiz_max)
        half_len = np.sqrt(horiz_max**2 - d**2)  # keep both ends within max range
        speed = min(rng.uniform(3.0, 10.0), 2 * half_len / duration_s)
        heading = az + np.pi / 2
        closest = np.array([d * np.cos(az), d * np.sin(az), height])
        s = speed * (t - duration_s / 2)
        pos = closest + s[:, None] * np.array([np.cos(heading), np.sin(heading), 0.0])
    elif kind == "orbit":
        speed = rng.uniform(2.0, 6.0)
        r = rng.uniform(5.0, 0.7 * horiz_max)
        ang = az + np.sign(rng.uniform(-1, 1)) * speed / r * t
        pos = np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(t, height)], axis=-1)
    else:  # approach
        r0 = 0.95 * horiz_max
        speed = min(rng.uniform(2.0, 8.0), max(r0 - 5.0, 1.0) / duration_s)
        r = r0 - speed * t
        pos = np.stack([r * np.cos(az), r * np.sin(az), np.full_like(t, height)], axis=-1)
    return Trajectory(t=t, pos=pos, name=f"synthetic:{kind}")


def load_trajectory(spec: str, seed: int = 0, duration_s: float | None = None,
                    max_range_m: float = 30.0) -> Trajectory | None:
    """Parse a trajectory spec (see module docstring). Returns None for `none`.

    Args:
        spec: `mmaud:NAME`, `csv:PATH`, `synthetic:KIND` or `none`.
        seed: seed of synthetic flights.
        duration_s: length of synthetic flights (default 60 s).
        max_range_m: range limit of synthetic flights (the scene's).

    Raises:
        ValueError / FileNotFoundError naming the bad spec or file.
    """
    if spec == "none":
        return None
    kind, sep, arg = spec.partition(":")
    if not sep or not arg:
        raise ValueError(
            f"trajectory spec {spec!r} is not mmaud:NAME, csv:PATH, synthetic:KIND or none")
    if kind == "mmaud":
        return load_mmaud(arg)
    if kind == "csv":
        t, pos = _read_csv(Path(arg))
        return Trajectory(t=t, pos=pos, name=spec)
    if kind == "synthetic":
        return synthetic_trajectory(arg, seed, 60.0 if duration_s is None else duration_s,
                                    max_range_m)
    raise ValueError(
        f"trajectory spec {spec!r}: unknown kind {kind!r} (mmaud, csv, synthetic, none)")
