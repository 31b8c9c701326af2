"""Metrics of multi-target tracking: GOSPA, per-drone error and detection, false tracks,
id switches and fragmentation.

Input: the truth of one or several drones (`adapters.session.Truth`, drone i =
`truth.for_drone(i)`), the step times t_k at which the tracker reported (S,), and the
confirmed tracks at those steps (`TrackRows`: one row per track per step; what a user is
sent). At each step the present drones X (positions at t_k, linearly interpolated) and
the tracks Y are matched by `scipy.optimize.linear_sum_assignment` on the cost
min(d, c)^p, d the 3D distance; a matched pair with d < c is an assignment (the drone is
tracked by that track), any other drone is missed and any other track is unassigned.

GOSPA (Rahmathullah, Garcia-Fernandez and Svensson, "Generalized optimal sub-pattern
assignment metric", FUSION 2017), order p = 2, alpha = 2, cut-off c:

    GOSPA_k^p = sum over assignments d^p + c^p / 2 (missed_k + false_k)

where false_k counts the tracks without an assignment. Its three terms are reported
apart (`loc_m2`, `missed_m2`, `false_m2`, means over the steps in m^p), so a figure says
whether it comes from error, misses or extra tracks. A perfect match is 0; one missed
drone (or one extra track) alone is c / 2^(1/p).

Cut-off c = GOSPA_CUTOFF_M = 5 m: a track farther than that from every drone is as bad as
no track plus a false one. It is ten times the fused-site goal (E <= 0.5 m), so an honest
fused track never meets it, and below the median distance between the two drones of the
pair benchmarks (9 m), so a track cannot stand near both drones of a pair at once. A
single array's range error is often larger than 5 m: score it in direction as well (the
single-target metrics' direction error) rather than read its GOSPA alone.

Other figures (over the steps; a drone counts at the steps it is present at t_k):
    E[i]          mean 3D error of drone i's assigned track, m (nan if never tracked)
    detect[i]     fraction of drone i's present steps with an assigned track, [0, 1]
    false_track_steps  track rows with no present drone within c (CLEAR-MOT false
                  positives, duplicates near a drone excluded)
    false_tracks  track ids with no present drone within c at half or more of their rows
                  (ghosts: e.g. the crossing of two drones' bearings where no drone is)
    id_switches   CLEAR-MOT count: a drone's assigned track id differs from the id it was
                  last assigned (per drone, so two tracks exchanging two drones is 2)
    id_swap_events the same with each exchange of two drones' tracks counted once (what
                  "a switch per crossing" counts)
    fragmentations a drone's tracking interrupted (an assigned step, then unassigned
                  present steps, then assigned again), per interruption

Glossary: S steps, R track rows, D drones.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from adapters.session import Truth

__all__ = ["GOSPA_ALPHA", "GOSPA_CUTOFF_M", "GOSPA_ORDER", "MotMetrics", "StepGospa",
           "TrackRows", "compute_mot_metrics", "gospa_step", "track_rows"]

GOSPA_ORDER = 2
GOSPA_ALPHA = 2
GOSPA_CUTOFF_M = 5.0
STEP_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class TrackRows:
    """Confirmed tracks, one row per track per step.

    Attributes:
        t: (R,) float64 step time, s (the same clock as the truth's t).
        track_id: (R,) int64 track id.
        pos: (R, 3) float64 track position, m (the truth's frame).
    """

    t: np.ndarray
    track_id: np.ndarray
    pos: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "track_id", np.asarray(self.track_id, dtype=np.int64).reshape(-1))
        object.__setattr__(self, "pos", np.asarray(self.pos, dtype=np.float64).reshape(-1, 3))
        if not self.t.shape == self.track_id.shape == self.pos.shape[:1]:
            raise ValueError(f"track rows disagree: t {self.t.shape}, track_id "
                             f"{self.track_id.shape}, pos {self.pos.shape}")
        if not np.all(np.isfinite(self.pos)):
            raise ValueError("track positions must be finite")


@dataclass(frozen=True)
class StepGospa:
    """GOSPA of one step and its terms (m^p), with the assignment.

    Attributes:
        gospa: GOSPA, m. loc: sum of assigned distances^p. missed: c^p/2 x missed drones.
        false: c^p/2 x unassigned tracks. pairs: (drone row, track row) assigned (d < c).
        distances: (len(pairs),) their distances, m.
    """

    gospa: float
    loc: float
    missed: float
    false: float
    pairs: tuple[tuple[int, int], ...]
    distances: np.ndarray


def gospa_step(x: np.ndarray, y: np.ndarray, cutoff_m: float = GOSPA_CUTOFF_M,
               p: int = GOSPA_ORDER) -> StepGospa:
    """GOSPA (alpha = 2) between drones x (n, 3) and tracks y (m, 3), m.

    Raises:
        ValueError: non-positive cut-off or order below 1.
    """
    if not cutoff_m > 0 or p < 1:
        raise ValueError(f"GOSPA needs cut-off > 0 and order >= 1, got c={cutoff_m}, p={p}")
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(y, dtype=np.float64).reshape(-1, 3)
    half = cutoff_m**p / 2.0
    pairs: list[tuple[int, int]] = []
    dist: list[float] = []
    if x.shape[0] and y.shape[0]:
        d = np.linalg.norm(x[:, None, :] - y[None, :, :], axis=-1)
        rows, cols = linear_sum_assignment(np.minimum(d, cutoff_m) ** p)
        for r, c in zip(rows, cols, strict=True):
            if d[r, c] < cutoff_m:
                pairs.append((int(r), int(c)))
                dist.append(float(d[r, c]))
    dd = np.asarray(dist, dtype=np.float64)
    loc = float(np.sum(dd**p))
    missed = half * (x.shape[0] - len(pairs))
    false = half * (y.shape[0] - len(pairs))
    return StepGospa(gospa=(loc + missed + false) ** (1.0 / p), loc=loc, missed=missed,
                     false=false, pairs=tuple(pairs), distances=dd)


@dataclass(frozen=True)
class MotMetrics:
    """Multi-target figures of one session (see the module docstring).

    `gospa` (S,) per step, m; `E`, `detect`, `present_steps` per drone (index = drone).
    """

    cutoff_m: float
    order: int
    gospa: np.ndarray
    gospa_mean: float
    loc_m2: float
    missed_m2: float
    false_m2: float
    E: tuple[float, ...]
    detect: tuple[float, ...]
    present_steps: tuple[int, ...]
    false_track_steps: int
    false_tracks: tuple[int, ...]
    id_switches: int
    id_swap_events: int
    fragmentations: int
    steps: int
    per_drone_switches: tuple[int, ...] = field(default=())

    def as_dict(self) -> dict[str, object]:
        """JSON-ready figures (per-step GOSPA left out; nan as None)."""
        def num(v: float) -> float | None:
            return None if not np.isfinite(v) else round(float(v), 4)
        return {"cutoff_m": self.cutoff_m, "order": self.order, "alpha": GOSPA_ALPHA,
                "gospa_mean": num(self.gospa_mean), "loc_m2": num(self.loc_m2),
                "missed_m2": num(self.missed_m2), "false_m2": num(self.false_m2),
                "E": [num(v) for v in self.E], "detect": [num(v) for v in self.detect],
                "present_steps": list(self.present_steps),
                "false_track_steps": self.false_track_steps,
                "false_tracks": len(self.false_tracks),
                "false_track_ids": list(self.false_tracks),
                "id_switches": self.id_switches, "id_swap_events": self.id_swap_events,
                "per_drone_switches": list(self.per_drone_switches),
                "fragmentations": self.fragmentations, "steps": self.steps}


def _rows_at_steps(tracks: TrackRows, step_t: np.ndarray) -> np.ndarray:
    """(R,) the step index of every track row; ValueError for a row at no step."""
    idx = np.clip(np.searchsorted(step_t, tracks.t), 0, max(step_t.size - 1, 0))
    prev = np.clip(idx - 1, 0, None)
    idx = np.where(np.abs(step_t[prev] - tracks.t) < np.abs(step_t[idx] - tracks.t), prev, idx)
    off = np.abs(step_t[idx] - tracks.t) if step_t.size else np.abs(tracks.t)
    bad = np.flatnonzero(off > STEP_TOLERANCE_S)
    if bad.size:
        raise ValueError(f"track row {int(bad[0])} at t = {tracks.t[bad[0]]} s is at none of "
                         "the step times")
    return idx


def compute_mot_metrics(truth: Truth, step_t: np.ndarray, tracks: TrackRows,
                        cutoff_m: float = GOSPA_CUTOFF_M, p: int = GOSPA_ORDER) -> MotMetrics:
    """The multi-target figures of confirmed `tracks` against `truth` at steps `step_t`.

    Args:
        truth: one or several drones, in the tracks' frame and clock.
        step_t: (S,) strictly increasing step times, s.
        tracks: confirmed track rows, each at one of the step times.
        cutoff_m: GOSPA cut-off c, m (also the radius of an assignment and a false track).
        p: GOSPA order.

    Raises:
        ValueError: step times not increasing, a track row at no step, a bad c or p.
    """
    step_t = np.asarray(step_t, dtype=np.float64).reshape(-1)
    if np.any(np.diff(step_t) <= 0):
        raise ValueError("step times must be strictly increasing")
    drones = truth.drones
    n_d = max(drones) + 1
    per = [truth.for_drone(i) if i in drones else None for i in range(n_d)]
    pos = np.zeros((n_d, step_t.size, 3))
    pres = np.zeros((n_d, step_t.size), dtype=bool)
    for i, tr in enumerate(per):
        if tr is not None and step_t.size:
            pos[i] = tr.position_at(step_t)
            pres[i] = tr.present_at(step_t)
    step_of = _rows_at_steps(tracks, step_t) if tracks.t.size else np.zeros(0, dtype=np.int64)
    order = np.argsort(step_of, kind="stable")
    bounds = np.searchsorted(step_of[order], np.arange(step_t.size + 1))
    gospa = np.zeros(step_t.size)
    loc = missed = false = 0.0
    err: list[list[float]] = [[] for _ in range(n_d)]
    last_id: list[int | None] = [None] * n_d
    switches = [0] * n_d
    swap_events = 0
    frag = 0
    gap = [False] * n_d  # tracked before, untracked present steps since
    false_rows = 0
    rows_per_id: dict[int, int] = {}
    false_per_id: dict[int, int] = {}
    for k in range(step_t.size):
        rows = order[bounds[k]:bounds[k + 1]]
        here = np.flatnonzero(pres[:, k])
        x = pos[here, k]
        y = tracks.pos[rows]
        g = gospa_step(x, y, cutoff_m, p)
        gospa[k] = g.gospa
        loc, missed, false = loc + g.loc, missed + g.missed, false + g.false
        if y.shape[0]:
            near = (np.linalg.norm(y[:, None, :] - x[None, :, :], axis=-1) < cutoff_m
                    ).any(axis=1) if x.shape[0] else np.zeros(y.shape[0], dtype=bool)
            for j, r in enumerate(rows):
                tid = int(tracks.track_id[r])
                rows_per_id[tid] = rows_per_id.get(tid, 0) + 1
                if not near[j]:
                    false_rows += 1
                    false_per_id[tid] = false_per_id.get(tid, 0) + 1
        assigned = {int(here[a]): (int(tracks.track_id[rows[b]]), float(dv))
                    for (a, b), dv in zip(g.pairs, g.distances, strict=True)}
        changed: dict[int, tuple[int, int]] = {}
        for i in here:
            i = int(i)
            if i in assigned:
                tid, dv = assigned[i]
                err[i].append(dv)
                if last_id[i] is not None and last_id[i] != tid:
                    switches[i] += 1
                    changed[i] = (int(last_id[i]), tid)  # type: ignore[arg-type]
                if gap[i]:
                    frag += 1
                gap[i] = False
                last_id[i] = tid
            elif last_id[i] is not None:
                gap[i] = True
        pairs_swapped = sum(1 for a in changed for b in changed
                            if a < b and changed[a] == (changed[b][1], changed[b][0]))
        swap_events += len(changed) - pairs_swapped
    n = max(step_t.size, 1)
    present_steps = tuple(int(v) for v in pres.sum(axis=1))
    return MotMetrics(
        cutoff_m=float(cutoff_m), order=int(p), gospa=gospa,
        gospa_mean=float(np.mean(gospa)) if step_t.size else float("nan"),
        loc_m2=loc / n, missed_m2=missed / n, false_m2=false / n,
        E=tuple(float(np.mean(e)) if e else float("nan") for e in err),
        detect=tuple(len(e) / s if s else float("nan") for e, s in zip(err, present_steps,
                                                                         strict=True)),
        present_steps=present_steps, false_track_steps=false_rows,
        false_tracks=tuple(sorted(t for t, c in false_per_id.items()
                                  if 2 * c >= rows_per_id[t])),
        id_switches=sum(switches), id_swap_events=swap_events, fragmentations=frag,
        steps=int(step_t.size), per_drone_switches=tuple(switches))


def track_rows(rows: Sequence[tuple[float, int, Sequence[float]]]) -> TrackRows:
    """TrackRows from (t, track_id, (x, y, z)) tuples (tests, small callers)."""
    if not rows:
        return TrackRows(t=np.zeros(0), track_id=np.zeros(0, dtype=np.int64), pos=np.zeros((0, 3)))
    return TrackRows(t=np.array([r[0] for r in rows]), track_id=np.array([r[1] for r in rows]),
                     pos=np.array([r[2] for r in rows]))
