"""The site's fusion tracker: one track per drone from the measurements of every array.

Filter: an extended Kalman filter (EKF), written out here (numpy), not filterpy's UKF. Why:
the two measurement models (a bearing's 2-D tangent-plane residual and ln range) are smooth
and, at the ranges where the arrays hear a drone (metres to ~100 m) against a track's
position std (centimetres to metres), nearly linear across the covariance: the sigma points
of a UKF would land where the first-order Jacobian already is, at 13 model evaluations per
update instead of one closed-form 3x6 Jacobian. The one strongly non-linear case, a track
started from one bearing with no range, is made only on a single-array site for an extra
source (below), where the direction is what is tracked: elsewhere a track is born only where
its position is already known (two crossing bearings, or a bearing with a range).

State x = [x, y, z, vx, vy, vz] in the site ENU frame (m, m/s); nearly-constant velocity
with white acceleration of spectral density q (the single-array Tracker's q):
F(dt) = [[I, dt I], [0, I]], Q(dt) = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]], dt from
the measurements' UTC (any spacing).

Measurement models (one `Measurement` of array a: origin o, unit vector u, sigma_u, and
maybe range r with sigma_log_range), with d = p - o, rho = |d|, u_hat = d / rho:

- bearing (2 dof, no angle wrap): B (3, 2) an orthonormal basis of the plane perpendicular
  to the *measured* u; z = B^T u = 0, h(x) = B^T u_hat, H = B^T (I - u_hat u_hat^T) / rho,
  R = sigma_u^2 I_2 (sigma_u per tangent axis: gcs_plugin.acoustic.uncertainty).
- range (1 dof, only when finite): z = ln r, h(x) = ln rho, H = u_hat^T / rho,
  R = sigma_log_range^2.

Both are stacked into one update (2 or 3 rows); its innovation nu and S = H P H^T + R give
d2 = nu^T S^-1 nu (Mahalanobis).

Scans and the lag buffer: time is cut into scans of `dt` (the Tracker's dt, 0.1 s: one
decision step) centred on a grid anchored at the first measurement's UTC; a measurement
belongs to the scan nearest its UTC. Measurements wait in a buffer and a scan is processed
only once the newest UTC seen (by `push` or `tick`) is `lag_s` past the scan's end, so any
measurement that arrives up to `lag_s` late is applied in UTC order exactly as if it had
arrived in order. One arriving later than that (its scan already processed) is dropped
and counted in `dropped_late`. `flush()` processes everything left.

Within a scan, the measurements are applied in (UTC, array_id) order, one array's step at a
time (an array may give several: the dominant bearing and the extra sources of a
multi-source front-end). Association is global nearest neighbour (GNN,
gcs_plugin.loop.association): the step's measurements against the live tracks, each pair's
d2 from the track predicted to the step's UTC; a pair may be joined when d2 is inside the
gate, the measurement passed the presence gate (the Tracker's q_min, c_min on its cues; for
a multi-source detection, its detection test: `FusionTracker.present`) and the track has not
yet taken a measurement of that array in this scan; the assignment joins
at most one measurement to a track and one track to a measurement, as many pairs as
possible, then least total d2. Verified tracks are assigned first, unverified ones (below)
get what is left. The gate: d2 <= the chi-square quantile (of the measurement's 2 or 3 dof)
at the probability the Tracker's 3-dof `gate_d2` stands for (16.27: 99.9 %). With one
measurement per array this is plain nearest neighbour (the track of least d2).

Why GNN and not JPDA, a PHD filter or MHT (Stone Soup has them; it is not installed here and
is not needed): an array gives one to three bearings per step, clutter is low (the presence
gate and the front-end's detection test pass few false bearings), and the tracks of two
drones are rarely in one gate for long: where they are (a crossing), the per-array rule and
the velocity in the state keep the ids (tests/gcs_plugin/test_fusion_multi.py: two drones
crossing 2.5 m apart over triangle-3, 10 seeds, 0 id switches, 0 ghosts). JPDA would blend
two drones' bearings into both tracks exactly at a crossing, and MHT's deferred decisions
cost a hypothesis tree for a case the birth rules below already handle.

Birth (from the measurements of a scan that no track took, presence passed):

- candidates: every pair of free bearings of different arrays that cross at
  >= `min_crossing_deg` (so the rays are not near-parallel), whose least-squares point
  (weighted by 1 / (rho_i sigma_u_i)^2) is in front of both arrays and whose miss distance
  is consistent with their sigmas (d2 inside the 1-dof gate: 4 rows, 3 unknowns). Each
  candidate takes, of every other array, the free bearing whose ray passes nearest the
  point, if inside its 2-dof gate (S with the point's covariance), when all of them
  together still pass the joint miss gate (2n - 3 dof).
- supported (three or more arrays): born at once, verified. The candidates with most
  arrays first, then least d2 per dof; a bearing births at most one track.
- unsupported pairs (only two arrays agree): born, least miss d2 first (then largest
  crossing), each bearing at most once, as unverified tracks (least miss first: a
  front-end's weak spurious bearing crossing another drone's true one misses by more than
  that drone's two true bearings, and must not take one of them; in the simulated
  two-drone triangle-3 test, largest-crossing-first gave drone 2 detect 0.18 and a false
  track, least-miss-first 0.95 and none; rooftop-val-tri3-pair unchanged): tracked like
  any other but in no FusionStep and not in
  `tracks_at` until verified, by `birth_scans` hits in a row (default BIRTH_SCANS = 3, so
  with the Tracker's n_confirm 3 it is shown on the scan it can be confirmed) or by a
  bearing of an array other than its two. A ghost (bearings of two different drones that
  cross where no drone is) is first kept out by the bearings it would need being taken: the
  real drones' tracks, born from triples, take theirs first. With two arrays only, a ghost
  whose two bearings keep meeting (two drones moving so that the four points stay nearly
  coplanar) does persist and is shown: two arrays cannot tell it from a drone.
- no birth inside a live track's 3-dof position gate (that drone has a track: e.g. a split
  peak of one drone).
- single-range: a free measurement with a finite range whose bearing is outside the 2-dof
  gate of every live track: position o + r u with its bearing and range covariance, quality
  "single-range" (lower: a 0.6 m array sees range only through loudness); while there is no
  track it is verified at once (the Tracker's rule), beside a live track it is unverified
  (one array's loudness range cannot tell a second drone from a bad range of the first; its
  bearing persisting can). With `lone_birth_sigma_log` (a single-array site, set by
  SiteFusion) an extra bearing without a range is born at its step's dominant range with
  that ln-range sigma, so one array holds one track per drone bearing. No single-range birth
  on a scan that deletes a track (as the Tracker, which starts again a step later).

The triangulated track starts at the best-crossing pair's point and covariance (the inverse
of the rays' information, plus the ranges' where finite), quality "triangulated".
A new track starts tentative with zero velocity (std: the Tracker's init_vel_std) and
xi_bar = the Tracker's xi_bar_init.

Lifecycle: the rules and thresholds of gcs_plugin.loop.tracker (read from a `Tracker`, not
restated), with one scan as one step: a scan in which a track took at least one measurement
is a hit, any other scan a miss. xi of a scan is the mean of exp(-0.5 d2) over the
measurements the track took (or, without one, of the nearest measurement of the scan, even
out of gate or without presence, so an outlier lowers it as it does in the Tracker); a scan
without any measurement keeps xi and xi_bar. Deleted tracks are reported once, then dropped.

With one array this is the Tracker's loop: one measurement per scan at the step's t_k, the
same lifecycle, a single-range birth; it differs in the measurement model (bearing and log
range with calibrated sigmas instead of an isotropic sigma_r on the Cartesian estimate).

API (what a replay or a live fusion node calls):

    fusion = FusionTracker(lag_s=0.3)
    for m in measurements:            # any order within the lag
        for step in fusion.push(m):   # completed scans, in UTC order
            ...step.utc, step.tracks (list[Track], site frame, utc set)
    fusion.tick(utc)                  # time passes without a measurement (an array's
                                      # step that did not localize): releases scans
    fusion.flush()                    # end of stream: every remaining scan
    fusion.tracks_at(utc)             # live tracks predicted to a UTC (for cues)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import chi2

from adapters.clock import Utc
from gcs_plugin.loop.association import gnn_assign
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import Measurement, Track, TrackStatus

QUALITY_TRIANGULATED = "triangulated"
QUALITY_SINGLE_RANGE = "single-range"

BIRTH_SCANS = 3
"""Scans in a row a pair of two arrays' bearings must persist before a track is born from
it when only two arrays hear (module docstring, "Birth")."""


def cv_transition(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(F (6, 6), Q (6, 6)) of the nearly-constant-velocity model over dt s (dt may be 0)."""
    # filled in place, the same values as the block form (np.block was a fifth of a
    # 16-array fusion step: cuas bench --suite fusion)
    F = np.eye(6)
    Qm = np.zeros((6, 6))
    a, b, c = q * (dt ** 3 / 3), q * (dt ** 2 / 2), q * dt
    for i in range(3):
        F[i, i + 3] = dt
        Qm[i, i] = a
        Qm[i, i + 3] = Qm[i + 3, i] = b
        Qm[i + 3, i + 3] = c
    return F, Qm


def tangent_basis(u: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to unit vector u.

    The cross products are written out: `np.cross` on (3,) vectors costs about 10 us each in
    numpy's generic path (axis handling), over half of a 16-array fusion step
    (`cuas bench --suite fusion`)."""
    ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
    if abs(ux) < 0.9:  # e1 = u x (1, 0, 0)
        e1x, e1y, e1z = 0.0, uz, -uy
    else:  # e1 = u x (0, 1, 0)
        e1x, e1y, e1z = -uz, 0.0, ux
    n = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / n, e1y / n, e1z / n
    return np.array([[e1x, uy * e1z - uz * e1y],
                     [e1y, uz * e1x - ux * e1z],
                     [e1z, ux * e1y - uy * e1x]])


def measurement_model(x: np.ndarray, m: Measurement) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray]:
    """(nu (D,), H (D, 6), R (D, D)) of measurement m at state x; D = 2 or 3 (with range)."""
    d = x[:3] - m.origin
    rho = max(math.sqrt(float(d @ d)), 1e-6)
    uh = d / rho
    Bt = tangent_basis(m.u).T
    Bu = Bt @ uh
    rng = m.has_range
    D = 3 if rng else 2
    nu = np.empty(D)
    nu[:2] = -Bu
    H = np.zeros((D, 6))
    H[:2, :3] = (Bt - np.outer(Bu, uh)) / rho  # B^T (I - uh uh^T) / rho
    R = np.zeros((D, D))
    R[0, 0] = R[1, 1] = m.sigma_u_rad ** 2
    if rng:
        nu[2] = math.log(m.range_m) - math.log(rho)
        H[2, :3] = uh / rho
        R[2, 2] = m.sigma_log_range ** 2
    return nu, H, R


def measurement_position_info(m: Measurement, rho: float) -> np.ndarray:
    """(3, 3) information (inverse covariance) a measurement gives about a point at range rho
    along its ray: 1/(rho sigma_u)^2 across, plus 1/(rho sigma_logr)^2 along with a range."""
    P_perp = np.eye(3) - np.outer(m.u, m.u)
    info = P_perp / (rho * m.sigma_u_rad) ** 2
    if m.has_range:
        info = info + np.outer(m.u, m.u) / (rho * m.sigma_log_range) ** 2
    return info


def triangulate(ms: list[Measurement]) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares point nearest the rays of `ms` (>= 2 bearings), weighted by their
    across-ray information at the point's range (two passes: unit weights, then at the
    first point's ranges).

    Returns:
        (p (3,), P (3, 3) position covariance, m^2).
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for m in ms:
        Pp = np.eye(3) - np.outer(m.u, m.u)
        A += Pp
        b += Pp @ m.origin
    p = np.linalg.solve(A, b)
    for _ in range(2):
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for m in ms:
            rho = max(float(np.linalg.norm(p - m.origin)), 1e-3)
            info = measurement_position_info(m, rho)
            A += info
            if m.has_range:
                b += info @ m.position
            else:
                b += info @ m.origin
        p = np.linalg.solve(A, b)
    return p, np.linalg.inv(A)


@dataclass(frozen=True)
class FusionStep:
    """One processed scan.

    Attributes:
        utc: the scan's centre. t: the same on the fusion's reference clock, s.
        tracks: every track after the scan (deleted ones on the scan they are deleted),
            site frame, `utc` set; sorted by track_id.
        n_measurements: measurements of the scan. n_used: how many updated a track.
        updated: ids of the tracks that took at least one measurement in the scan.
    """

    utc: Utc
    t: float
    tracks: list[Track]
    n_measurements: int
    n_used: int
    updated: tuple[int, ...] = ()


@dataclass
class _FusedTrack:
    track_id: int
    x: np.ndarray
    P: np.ndarray
    utc: Utc
    quality: str
    status: TrackStatus = TrackStatus.TENTATIVE
    xi: float = float("nan")
    xi_bar: float = 0.5
    hits: int = 1
    misses: int = 0
    arrays_seen: set[str] = field(default_factory=set)
    birth_arrays: frozenset[str] = frozenset()
    verified: bool = True


@dataclass(frozen=True)
class _Candidate:
    """A birth candidate: indices `members` of free bearings (>= 2 arrays, one each), the
    miss d2 of all of them at their least-squares point (`dof` degrees of freedom), and the
    point p (3,) and covariance Pp (3, 3), m^2, of its best-crossing pair (crossing angle
    `ang`, rad), where the track starts."""

    members: tuple[int, ...]
    p: np.ndarray
    Pp: np.ndarray
    d2: float
    dof: int
    ang: float


class FusionTracker:
    """Fuses `Measurement`s of any number of arrays into tracks (see the module docstring).

    Args:
        lifecycle: the Tracker whose thresholds (q, q_min, c_min, xi_min, n_confirm,
            max_tentative_misses, max_coast, gate_d2, init_vel_std, xi_bar_init, beta_xi,
            dt as the scan length) apply; default `Tracker()`.
        lag_s: how late (UTC) a measurement may arrive and still be applied in order, s.
        min_crossing_deg: smallest angle between two bearings a track may be born from.
        epoch: UTC of t = 0 for Track.t; default the first measurement's stream (its
            utc - t_k), so a single-array site's Track.t is that array's t_k.
        xi_min: the xi_bar needed to confirm (default the lifecycle's). An honest k-dof
            measurement has E[exp(-0.5 d2)] = 2^(-k/2) (0.5 for a bearing, 0.35 with a
            range), below the Tracker's 0.5, which was set for its isotropic sigma_r: a
            site chooses its own on validation sets (sim_harness.eval.site_replay).
    """

    def __init__(self, lifecycle: Tracker | None = None, lag_s: float = 0.3,
                 min_crossing_deg: float = 10.0, epoch: Utc | None = None,
                 xi_min: float | None = None, birth_scans: int = BIRTH_SCANS,
                 lone_birth_sigma_log: float | None = None) -> None:
        self.lc = lifecycle if lifecycle is not None else Tracker()
        if lone_birth_sigma_log is not None and not (math.isfinite(lone_birth_sigma_log)
                                                     and lone_birth_sigma_log > 0):
            raise ValueError(f"lone_birth_sigma_log must be > 0, got {lone_birth_sigma_log}")
        self.lone_birth_sigma_log = lone_birth_sigma_log
        if isinstance(birth_scans, bool) or not isinstance(birth_scans, int) or birth_scans < 1:
            raise ValueError(f"birth_scans must be an integer >= 1, got {birth_scans!r}")
        self.birth_scans = birth_scans
        if not lag_s >= 0:
            raise ValueError(f"lag_s must be >= 0, got {lag_s}")
        if not 0 < min_crossing_deg < 90:
            raise ValueError(f"min_crossing_deg must be in (0, 90), got {min_crossing_deg}")
        self.lag_s = float(lag_s)
        self.min_crossing_rad = math.radians(min_crossing_deg)
        self.dt = self.lc.dt
        self.gate_p = float(chi2.cdf(self.lc.gate_d2, 3))
        self._gate: dict[int, float] = {}  # dof -> d2 gate, filled by gate()
        self.epoch = epoch
        self.xi_min = self.lc.xi_min if xi_min is None else float(xi_min)
        if not 0.0 <= self.xi_min <= 1.0:
            raise ValueError(f"xi_min must be in [0, 1], got {xi_min}")
        self._grid0: Utc | None = None
        self._next_scan = 0
        self._buffer: dict[int, list[Measurement]] = {}
        self._newest: Utc | None = None
        self._tracks: list[_FusedTrack] = []
        self._step_range: dict[tuple[str, int], float] = {}
        self._next_id = 1
        self.dropped_late = 0

    # -- public --------------------------------------------------------------------------
    def gate(self, dof: int) -> float:
        """The d2 gate of a `dof`-row measurement or joint miss (same probability as the
        Tracker's); any dof >= 1 (a birth from n arrays' bearings has 2n - 3)."""
        g = self._gate.get(dof)
        if g is None:
            if dof < 1:
                raise ValueError(f"gate dof must be >= 1, got {dof}")
            g = self._gate[dof] = float(chi2.ppf(self.gate_p, dof))
        return g

    def push(self, m: Measurement) -> list[FusionStep]:
        """Add one measurement; returns the scans it completed (maybe none), in UTC order."""
        if not isinstance(m, Measurement):
            raise TypeError(f"push takes a Measurement, got {type(m).__name__}")
        if self._grid0 is None:
            self._grid0 = m.utc
            if self.epoch is None:
                self.epoch = m.utc - m.t_k  # type: ignore[assignment]
        n = self._scan_of(m.utc)
        if n < self._next_scan:
            self.dropped_late += 1
        else:
            self._buffer.setdefault(n, []).append(m)
        return self.tick(m.utc)

    def tick(self, utc: Utc) -> list[FusionStep]:
        """Time has reached `utc` (e.g. a step of some array that gave no measurement):
        process every scan that is now more than lag_s old."""
        if self._newest is None or utc > self._newest:
            self._newest = utc
        if self._grid0 is None:
            return []
        out = []
        now = self._newest.seconds_since(self._grid0)
        while self._scan_end(self._next_scan) + self.lag_s <= now + 1e-9:
            out.append(self._process(self._next_scan))
            self._next_scan += 1
        return out

    def flush(self) -> list[FusionStep]:
        """End of stream: process every scan up to the newest UTC seen."""
        if self._grid0 is None or self._newest is None:
            return []
        last = self._scan_of(self._newest)
        if self._buffer:
            last = max(last, max(self._buffer))
        out = []
        while self._next_scan <= last:
            out.append(self._process(self._next_scan))
            self._next_scan += 1
        return out

    def tracks_at(self, utc: Utc) -> list[Track]:
        """Every live (not deleted) track predicted to `utc` (never backwards)."""
        out = []
        for tr in self._tracks:
            if tr.status == TrackStatus.DELETED or not tr.verified:
                continue
            dt = max(utc.seconds_since(tr.utc), 0.0)
            F, Qm = cv_transition(dt, self.lc.q)
            out.append(self._snapshot(tr, F @ tr.x, F @ tr.P @ F.T + Qm, tr.utc + dt))
        return out

    # -- scans ---------------------------------------------------------------------------
    def _scan_of(self, utc: Utc) -> int:
        assert self._grid0 is not None
        return int(math.floor(utc.seconds_since(self._grid0) / self.dt + 0.5))

    def _scan_end(self, n: int) -> float:
        """Scan n's end, s after grid0."""
        return (n + 0.5) * self.dt

    def _scan_utc(self, n: int) -> Utc:
        assert self._grid0 is not None
        return self._grid0 + n * self.dt

    def _process(self, n: int) -> FusionStep:
        ms = sorted(self._buffer.pop(n, []), key=lambda m: (m.utc, m.array_id))
        scan_utc = self._scan_utc(n)
        took: dict[int, list[float]] = {tr.track_id: [] for tr in self._tracks}
        nearest: dict[int, float] = {}
        used_arrays: dict[int, set[str]] = {tr.track_id: set() for tr in self._tracks}
        free: list[Measurement] = []
        self._step_range = {(m.array_id, m.utc.ns): m.range_m for m in ms
                            if m.source_index == 0 and m.has_range}
        i = 0
        while i < len(ms):  # one group: one array's measurements of one step
            j = i + 1
            while j < len(ms) and (ms[j].utc, ms[j].array_id) == (ms[i].utc, ms[i].array_id):
                j += 1
            left = self._associate(ms[i:j], [t for t in self._tracks if t.verified], took,
                                   nearest, used_arrays)
            free += self._associate(left, [t for t in self._tracks if not t.verified], took,
                                    nearest, used_arrays)
            i = j
        n_used = sum(len(v) for v in took.values())
        for tr in list(self._tracks):
            if tr.utc < scan_utc:
                tr.x, tr.P = self._predicted(tr, scan_utc)
                tr.utc = scan_utc
            xis = took.get(tr.track_id, [])
            hit = bool(xis)
            if hit:
                tr.xi = float(np.mean(xis))
            elif tr.track_id in nearest:
                tr.xi = math.exp(-0.5 * nearest[tr.track_id])
            if hit or tr.track_id in nearest:
                tr.xi_bar = self.lc.beta_xi * tr.xi_bar + (1 - self.lc.beta_xi) * tr.xi
            self._lifecycle(tr, hit)
            if not tr.verified and tr.status != TrackStatus.DELETED and (
                    tr.hits >= self.birth_scans or tr.arrays_seen - tr.birth_arrays):
                tr.verified = True
        self._births(free, scan_utc)
        out_tracks = [self._snapshot(tr, tr.x, tr.P, tr.utc)
                      for tr in sorted(self._tracks, key=lambda t: t.track_id) if tr.verified]
        self._tracks = [tr for tr in self._tracks if tr.status != TrackStatus.DELETED]
        assert self.epoch is not None
        shown = {t.track_id for t in out_tracks}
        return FusionStep(utc=scan_utc, t=scan_utc.seconds_since(self.epoch), tracks=out_tracks,
                          n_measurements=len(ms), n_used=n_used,
                          updated=tuple(sorted(k for k, v in took.items() if v and k in shown)))

    def present(self, m: Measurement) -> bool:
        """The presence test of one measurement: a multi-source detection (finite
        detection_score) passed the front-end's own test; any other the Tracker's presence
        gate on its step's cues."""
        if math.isfinite(m.detection_score):
            return True
        return self.lc.presence(m.cues)  # type: ignore[arg-type]

    def _associate(self, group: list[Measurement], tracks: list[_FusedTrack],
                   took: dict[int, list[float]], nearest: dict[int, float],
                   used_arrays: dict[int, set[str]]) -> list[Measurement]:
        """GNN of one array's measurements of one step (same UTC) to `tracks`: update the
        tracks they are assigned to; returns the free ones (presence passed, none)."""
        if not group:
            return []
        present = [self.present(m) for m in group]
        d2 = np.zeros((len(group), len(tracks)))
        allowed = np.zeros(d2.shape, dtype=bool)
        pred = []
        models: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}  # reused by the update
        for c, tr in enumerate(tracks):
            x, P = self._predicted(tr, group[0].utc)
            pred.append((x, P))
            for r, m in enumerate(group):
                nu, H, R = measurement_model(x, m)
                S = H @ P @ H.T + R
                models[r, c] = (nu, H, R, S)
                d2[r, c] = float(nu @ np.linalg.solve(S, nu))
                if d2[r, c] < nearest.get(tr.track_id, math.inf):
                    nearest[tr.track_id] = d2[r, c]
                allowed[r, c] = (present[r] and d2[r, c] <= self.gate(len(nu))
                                 and m.array_id not in used_arrays[tr.track_id])
        assigned = set()
        for r, c in gnn_assign(d2, allowed):
            m, tr = group[r], tracks[c]
            x, P = pred[c]
            nu, H, R, S = models[r, c]
            K = np.linalg.solve(S, H @ P).T
            tr.x = x + K @ nu
            IKH = np.eye(6) - K @ H
            tr.P = IKH @ P @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric PSD
            tr.utc = m.utc
            took[tr.track_id].append(math.exp(-0.5 * d2[r, c]))
            used_arrays[tr.track_id].add(m.array_id)
            tr.arrays_seen.add(m.array_id)
            assigned.add(r)
        return [m for r, m in enumerate(group) if present[r] and r not in assigned]

    def _predicted(self, tr: _FusedTrack, utc: Utc) -> tuple[np.ndarray, np.ndarray]:
        return self._predict(tr.x, tr.P, utc.seconds_since(tr.utc))

    def _predict(self, x: np.ndarray, P: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) dt s later under the motion model (never backwards). dt <= 0 gives x and
        P themselves (what F = I, Q = 0 would give exactly): the arrays after the first in a
        scan find the track already at the scan's time."""
        if dt <= 0.0:
            return x, P
        F, Qm = cv_transition(dt, self.lc.q)
        return F @ x, F @ P @ F.T + Qm

    def _lifecycle(self, tr: _FusedTrack, hit: bool) -> None:
        """The Tracker's transitions (Tracker.next_status), one scan = one step."""
        tr.status, tr.hits, tr.misses = self.lc.next_status(tr.status, tr.hits, tr.misses,
                                                            hit, tr.xi_bar, self.xi_min)

    # -- birth ---------------------------------------------------------------------------
    def _births(self, free: list[Measurement], utc: Utc) -> None:
        """New tracks from the scan's free measurements (module docstring, "Birth")."""
        deleting = any(tr.status == TrackStatus.DELETED for tr in self._tracks)
        cands = self._candidates(free)
        used: set[int] = set()
        for c in sorted((c for c in cands if len(c.members) >= 3),
                        key=lambda c: (-len(c.members), c.d2 / c.dof)):
            if used.isdisjoint(c.members) and not self._near_track(c.p, c.Pp):
                self._start(c.p, c.Pp, utc, QUALITY_TRIANGULATED, [free[i] for i in c.members])
                used |= set(c.members)
        for c in sorted((c for c in cands if len(c.members) == 2), key=lambda c: (c.d2, -c.ang)):
            if used.isdisjoint(c.members) and not self._near_track(c.p, c.Pp):
                self._start(c.p, c.Pp, utc, QUALITY_TRIANGULATED, [free[i] for i in c.members],
                            verified=False)
                used |= set(c.members)
        if deleting:  # as the Tracker, which starts again only on the step after a deletion
            return
        ranged = [m for i, m in enumerate(free) if i not in used and m.has_range]
        if self.lone_birth_sigma_log is not None:  # extra bearings at their step's range
            ranged += [replace(m, range_m=self._step_range[(m.array_id, m.utc.ns)],
                               sigma_log_range=self.lone_birth_sigma_log)
                       for i, m in enumerate(free) if i not in used and not m.has_range
                       and (m.array_id, m.utc.ns) in self._step_range]
        for m in sorted(ranged, key=lambda m: m.sigma_u_rad * m.range_m):
            alone = not self._tracks
            if alone or not any(self._bearing_d2(m, *self._predicted(tr, m.utc)) <= self.gate(2)
                                for tr in self._tracks):
                info = measurement_position_info(m, m.range_m)
                self._start(m.position, np.linalg.inv(info), utc, QUALITY_SINGLE_RANGE, [m],
                            verified=alone)

    def _candidates(self, ms: list[Measurement]) -> list[_Candidate]:
        """Every pair of bearings of different arrays that may be one drone (crossing angle,
        in front of both, miss distance in the gate), each with the best supporting bearing
        of every other array whose ray passes within the gate of the pair's point; distinct
        member sets only."""
        out: dict[frozenset[int], _Candidate] = {}
        for i in range(len(ms)):
            for j in range(i + 1, len(ms)):
                a, b = ms[i], ms[j]
                if a.array_id == b.array_id:
                    continue
                ang = math.acos(min(1.0, abs(float(a.u @ b.u))))
                if ang < self.min_crossing_rad:
                    continue
                p, Pp = triangulate([a, b])
                d2 = self._miss_d2([a, b], p)
                if d2 is None or d2 > self.gate(1):  # 4 rows, 3 unknowns: 1 dof of miss
                    continue
                best: dict[str, tuple[float, int]] = {}
                for k, m in enumerate(ms):
                    if m.array_id in (a.array_id, b.array_id):
                        continue
                    dk = self._bearing_d2(m, p, Pp)
                    if dk <= self.gate(2) and dk < best.get(m.array_id, (math.inf, -1))[0]:
                        best[m.array_id] = (dk, k)
                cand = _Candidate((i, j), p, Pp, d2, 1, ang)
                if best:
                    members = (i, j, *sorted(k for _, k in best.values()))
                    group = [ms[k] for k in members]
                    dq = self._miss_d2(group, triangulate(group)[0])
                    dof = sum(3 if m.has_range else 2 for m in group) - 3
                    if dq is not None and dq <= self.gate(dof):
                        cand = _Candidate(members, p, Pp, dq, dof, ang)
                key = frozenset(cand.members)
                if key not in out or cand.ang > out[key].ang:
                    out[key] = cand
        return list(out.values())

    def _miss_d2(self, ms: list[Measurement], p: np.ndarray) -> float | None:
        """Sum over `ms` of nu^T R^-1 nu at point p (None: p behind one of the arrays)."""
        if any(float((p - m.origin) @ m.u) <= 0 for m in ms):
            return None
        x = np.concatenate([p, np.zeros(3)])
        total = 0.0
        for m in ms:
            nu, _, R = measurement_model(x, m)
            total += float(nu @ np.linalg.solve(R, nu))
        return total

    def _bearing_d2(self, m: Measurement, p: np.ndarray, P: np.ndarray) -> float:
        """Mahalanobis d2 of m's bearing (2 rows, its range left out) at a point p with
        covariance P ((3, 3) or a (6, 6) state's)."""
        x = np.concatenate([p[:3], np.zeros(3)])
        nu, H, R = measurement_model(x, m)
        Hb = H[:2, :3]
        S = Hb @ P[:3, :3] @ Hb.T + R[:2, :2]
        return float(nu[:2] @ np.linalg.solve(S, nu[:2]))

    def _near_track(self, p: np.ndarray, Pp: np.ndarray) -> bool:
        """Whether point p lies inside the 3-dof position gate of a live track (no birth
        there: that drone has a track)."""
        for tr in self._tracks:
            if tr.status == TrackStatus.DELETED:
                continue
            e = p - tr.x[:3]
            if float(e @ np.linalg.solve(tr.P[:3, :3] + Pp, e)) <= self.gate(3):
                return True
        return False

    def _start(self, p: np.ndarray, Pp: np.ndarray, utc: Utc, quality: str,
               used: list[Measurement], verified: bool = True) -> None:
        x = np.concatenate([p, np.zeros(3)])
        P = np.zeros((6, 6))
        P[:3, :3] = Pp
        P[3:, 3:] = self.lc.init_vel_std ** 2 * np.eye(3)
        arrays = {m.array_id for m in used}
        tr = _FusedTrack(track_id=self._next_id, x=x, P=P, utc=utc, quality=quality,
                         xi_bar=self.lc.xi_bar_init, arrays_seen=set(arrays),
                         birth_arrays=frozenset(arrays), verified=verified)
        self._next_id += 1
        self._tracks.append(tr)

    def _snapshot(self, tr: _FusedTrack, x: np.ndarray, P: np.ndarray, utc: Utc) -> Track:
        assert self.epoch is not None
        return Track(track_id=tr.track_id, t=utc.seconds_since(self.epoch), x=x.copy(),
                     P=P.copy(), xi=tr.xi, xi_bar=tr.xi_bar, status=tr.status, utc=utc)

    def quality(self, track_id: int) -> str | None:
        """How a live track was born (QUALITY_TRIANGULATED or QUALITY_SINGLE_RANGE)."""
        for tr in self._tracks:
            if tr.track_id == track_id:
                return tr.quality
        return None
