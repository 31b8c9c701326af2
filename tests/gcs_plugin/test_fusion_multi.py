"""FusionTracker with several drones: two crossing drones heard by the three arrays of
triangle-3 (ids kept, no ghost confirmed), two drones on one array (two tracks), and a
drone that appears while another is tracked."""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from adapters.clock import Utc
from adapters.placement import ArrayPlacement
from gcs_plugin.loop.association import gnn_assign
from gcs_plugin.loop.fusion import FusionStep, FusionTracker, tangent_basis
from gcs_plugin.types import Measurement, ProbeCues, TrackStatus

UTC0 = Utc.parse("2025-01-01T00:00:00Z")
DT = 0.1
SIGMA_U = math.radians(1.0)
MERGE_RAD = math.radians(3.0)
"""Two drones' bearings nearer than this at one array give one measurement (the louder's):
what a multi-source front-end does when the peaks merge."""
CUES = ProbeCues(Q=0.8, D=0.1, C_clo=0.95, tau=np.zeros(6), q=np.ones(6))
TRIANGLE_3 = [ArrayPlacement("a", 0.0, 0.0, 0.0, 0.0),
              ArrayPlacement("b", 14.0, 14.5, 1.5, 115.0),
              ArrayPlacement("c", -5.5, 19.0, 3.0, 235.0)]
"""sim_harness.world.layouts' triangle-3."""
MATCH_M = 2.0
"""A confirmed track within this of a drone is that drone's (for id switches)."""
GHOST_M = 4.0
"""A confirmed track farther than this from every drone is a ghost."""


def drone_paths(k: int) -> np.ndarray:
    """(2, k, 3): two straight lines that cross 2.5 m apart in height over the triangle at
    t = 4 s (6.5 m/s east at 12 m, 5 m/s north-west at 14.5 m)."""
    t = np.arange(k) * DT - 4.0
    p1 = np.stack([3.0 + 6.5 * t, np.full(k, 9.0), np.full(k, 12.0)], axis=1)
    v2 = 5.0 * np.array([-0.6, 0.8, 0.0])
    p2 = np.array([3.0, 9.0, 14.5]) + t[:, None] * v2
    return np.stack([p1, p2])


def bearings(pl: ArrayPlacement, points: list[np.ndarray], t_k: float,
             rng: np.random.Generator, range_sigma: float | None = None) -> list[Measurement]:
    """One step of one array: a noisy bearing per point (the first the dominant), merged
    into the first when nearer than MERGE_RAD; with `range_sigma` each carries a range with
    that log error."""
    out: list[Measurement] = []
    dirs: list[np.ndarray] = []
    for p in points:
        d = p - pl.origin
        u = d / np.linalg.norm(d)
        if any(math.acos(min(1.0, float(u @ v))) < MERGE_RAD for v in dirs):
            continue
        dirs.append(u)
        v = u + tangent_basis(u) @ (SIGMA_U * rng.standard_normal(2))
        if range_sigma is None:
            r, s = math.nan, math.inf
        else:
            r, s = float(np.linalg.norm(d) * math.exp(range_sigma * rng.standard_normal())), \
                range_sigma
        out.append(Measurement(array_id=pl.array_id, t_k=t_k, utc=UTC0 + t_k,
                               u=v / np.linalg.norm(v), origin=pl.origin, sigma_u_rad=SIGMA_U,
                               range_m=r, sigma_log_range=s, W=0.23, alpha=1.0, cues=CUES))
    return out


def run(ms: list[Measurement], xi_min: float | None = None) -> list[FusionStep]:
    f = FusionTracker(lag_s=0.0, xi_min=xi_min)
    out: list[FusionStep] = []
    for m in ms:
        out.extend(f.push(m))
    return out + f.flush()


def mot_counts(steps: list[FusionStep], truth: np.ndarray
               ) -> tuple[list[list[int | None]], set[int], int]:
    """(per drone the id of its matched confirmed track at each scan (None: none within
    MATCH_M), ids of confirmed tracks that were ever a ghost, id switches)."""
    ids: list[list[int | None]] = [[] for _ in truth]
    ghosts: set[int] = set()
    for k, s in enumerate(steps):
        conf = [t for t in s.tracks if t.status == TrackStatus.CONFIRMED]
        dist = np.array([[np.linalg.norm(t.x[:3] - truth[d, k]) for t in conf]
                         for d in range(len(truth))]).reshape(len(truth), len(conf))
        rows, cols = linear_sum_assignment(dist) if conf else ([], [])
        got = {int(r): conf[c].track_id for r, c in zip(rows, cols, strict=True)
               if dist[r, c] <= MATCH_M}
        for d in range(len(truth)):
            ids[d].append(got.get(d))
        for j, t in enumerate(conf):
            if dist[:, j].min() > GHOST_M:
                ghosts.add(t.track_id)
    switches = 0
    for seq in ids:
        seen = [i for i in seq if i is not None]
        switches += sum(a != b for a, b in zip(seen, seen[1:], strict=False))
    return ids, ghosts, switches


def test_two_crossing_drones_heard_by_triangle_3_keep_their_ids_and_no_ghost() -> None:
    """10 seeds x 8 s: two confirmed tracks, each drone matched in >= 90 % of scans after
    the first second, at most one id switch per crossing, no ghost ever confirmed."""
    k = 80
    truth = drone_paths(k)
    total_switches, total_ghosts, cover = 0, 0, []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        ms = [m for i in range(k) for pl in TRIANGLE_3
              for m in bearings(pl, [truth[0, i], truth[1, i]], i * DT, rng)]
        steps = run(ms)
        assert len(steps) == k
        ids, ghosts, switches = mot_counts(steps, truth)
        total_switches += switches
        total_ghosts += len(ghosts)
        assert switches <= 1, (seed, switches)
        assert not ghosts, (seed, ghosts)
        for seq in ids:
            cover.append(np.mean([i is not None for i in seq[10:]]))
        conf = [t for t in steps[-1].tracks if t.status == TrackStatus.CONFIRMED]
        assert len(conf) == 2, (seed, [(t.track_id, t.status) for t in steps[-1].tracks])
    print(f"crossing, 10 seeds: id switches {total_switches}, ghosts {total_ghosts}, "
          f"matched min {min(cover):.3f} mean {np.mean(cover):.3f}")
    assert min(cover) >= 0.9


def test_a_second_drone_that_appears_later_gets_its_own_track() -> None:
    k = 60
    truth = drone_paths(k)
    rng = np.random.default_rng(3)
    ms = [m for i in range(k) for pl in TRIANGLE_3
          for m in bearings(pl, [truth[0, i]] + ([truth[1, i]] if i >= 30 else []), i * DT,
                            rng)]
    steps = run(ms)
    ids, ghosts, switches = mot_counts(steps, truth)
    assert not ghosts and switches == 0
    assert ids[0][5] is not None and ids[1][29] is None and ids[1][-1] is not None
    assert ids[0][-1] != ids[1][-1]


def test_two_drones_on_one_array_give_two_tracks() -> None:
    """One array with ranges (a single-array site): two drones 40 deg apart in azimuth, each
    bearing with a range, give two confirmed tracks, one per drone (xi_min 0.3: an honest
    bearing-and-range measurement has E[xi] = 0.35, FusionTracker's docstring)."""
    pl = ArrayPlacement("a", 0.0, 0.0, 0.0, 0.0)
    k = 50
    t = np.arange(k) * DT
    p1 = np.stack([10.0 + 1.0 * t, np.full(k, 15.0), np.full(k, 8.0)], axis=1)
    az = math.radians(40.0)
    rot = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0],
                    [0, 0, 1]])
    p2 = p1 @ rot.T + np.array([0.0, 0.0, 3.0])
    rng = np.random.default_rng(0)
    ms = [m for i in range(k) for m in bearings(pl, [p1[i], p2[i]], i * DT, rng,
                                                 range_sigma=0.15)]
    steps = run(ms, xi_min=0.3)
    for s in steps[10:]:  # from 1 s on: one confirmed track per drone, in direction
        conf = [tr for tr in s.tracks if tr.status == TrackStatus.CONFIRMED]
        assert len(conf) == 2, (s.t, [(tr.track_id, tr.status) for tr in s.tracks])
        k = round(s.t / DT)
        ang = np.array([[angle_deg(tr.x[:3], p[k]) for tr in conf] for p in (p1, p2)])
        assert ang[0].argmin() != ang[1].argmin()
        assert ang.min(axis=1).max() < 2.0, (s.t, ang)
    assert {t.track_id for t in steps[-1].tracks} == {1, 2}  # the same two all along


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def test_gnn_takes_the_assignment_of_least_total_d2() -> None:
    """Nearest neighbour row by row would give row 0 column 0 (d2 1) and leave row 1 with
    column 1 (d2 9): total 10; the assignment (0, 1), (1, 0) has total 2 + 2 = 4."""
    d2 = np.array([[1.0, 2.0], [2.0, 9.0]])
    assert gnn_assign(d2, np.ones((2, 2), dtype=bool)) == [(0, 1), (1, 0)]
    # a forbidden pair is never used, even when that leaves a row out
    allowed = np.array([[True, False], [True, False]])
    assert gnn_assign(d2, allowed) == [(0, 0)]
    assert gnn_assign(np.zeros((0, 3)), np.zeros((0, 3), dtype=bool)) == []
    # one bearing and one track: joined when allowed, not otherwise
    assert gnn_assign(np.array([[4.0]]), np.array([[True]])) == [(0, 0)]
    assert gnn_assign(np.array([[4.0]]), np.array([[False]])) == []
