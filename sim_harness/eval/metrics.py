"""The paper's Table I metrics, computed in one place for every table of the project.

Glossary: K steps.

Which steps count: a step counts when `valid` is True (the caller passes truth
present at t_k) AND its estimate is finite. A step with no estimate (a gap, or the
localizer did not run) is excluded rather than filled in; `steps` says how many
counted, and `coverage(...)` gives the fraction of valid steps that had an
estimate, so an excluded step is visible, never hidden. `cuas replay` passes the
raw localizer estimates p_hat (the paper evaluates the estimator, not the track).

Columns (over the counted steps):
    Dx, Dy, Dz  mean absolute error per axis, m
    E           mean 3D Euclidean error, m
    P95         95th percentile of the 3D error, m
    SR03, SR05  % of steps with 3D error <= 0.3 m / <= 0.5 m
    Lw          mean window W, s
    Li          mean measured compute L_i, s
    Lt          mean W/2 + L_i, s (L_i alone for causal windows, `window_anchor="causal"`)

A step with an estimate counts in these columns whether or not the tracker has a
confirmed track at that step (the estimate is scored, not what a user is sent), so
a step the user receives no cue for can still count as localized here. The
cue metrics below measure what is sent.

Cue metrics (`compute_cue_metrics`, `CUE_METRIC_KEYS`): what a ground station, a
camera or an interceptor receives, i.e. the *confirmed* track (status CONFIRMED;
tentative and coasting tracks are not sent by the cue sinks):
    E_track      mean 3D error of the confirmed track's position at t_k against the
                 truth at t_k, m; over steps with a confirmed track and a drone
                 present at t_k
    E_cue        mean 3D error of the cue as emitted: the confirmed track predicted
                 with its velocity to the step's output time t_out (= t_k + W/2 + L_i,
                 or t_k + L_i for causal windows), against the truth at t_out, m;
                 over steps with a confirmed track and a drone present at t_out.
                 This is the error latency included: E_cue - E_track is what the
                 lead prediction gains or loses over the window and compute delay
    detect       fraction of the drone-present steps (truth present at t_k) with a
                 confirmed track, in [0, 1]
    false_cue_s  seconds of confirmed track while no drone is within
                 FALSE_CUE_RADIUS_M (15 m) of it, or none is present: the number
                 of such steps times the step period, s
    cue_steps    steps counted in E_track (confirmed track, drone present at t_k)
A step without a confirmed track does not count in E_track or E_cue (there is
no cue to score) and counts against `detect`; a confirmed track far from the
drone counts in E_track/E_cue (when the drone is present) and in false_cue_s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

METRIC_KEYS = ("Dx", "Dy", "Dz", "E", "P95", "SR03", "SR05", "Lw", "Li", "Lt", "steps")
CUE_METRIC_KEYS = ("E_track", "E_cue", "detect", "false_cue_s", "cue_steps")
FALSE_CUE_RADIUS_M = 15.0
"""A confirmed track farther than this from the drone (or with no drone) is a false cue."""


@dataclass(frozen=True)
class Metrics:
    """One row of Table I (units in the module docstring); NaN where no step counted."""

    Dx: float
    Dy: float
    Dz: float
    E: float
    P95: float
    SR03: float
    SR05: float
    Lw: float
    Li: float
    Lt: float
    steps: int

    def as_dict(self) -> dict[str, float | int]:
        """JSON-ready dict with exactly the keys METRIC_KEYS."""
        return asdict(self)


def _mask(est: np.ndarray, truth: np.ndarray, W: np.ndarray, L_i: np.ndarray,
          valid: np.ndarray | None) -> np.ndarray:
    K = est.shape[0]
    if est.shape != (K, 3) or truth.shape != (K, 3):
        raise ValueError(f"est and truth must both be (K, 3), got {est.shape}, {truth.shape}")
    if W.shape != (K,) or L_i.shape != (K,):
        raise ValueError(f"W and L_i must be (K={K},), got {W.shape}, {L_i.shape}")
    v = np.ones(K, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if v.shape != (K,):
        raise ValueError(f"valid must be (K={K},), got {v.shape}")
    return v & np.all(np.isfinite(truth), axis=1)


def compute_metrics(est: np.ndarray, truth: np.ndarray, W: np.ndarray, L_i: np.ndarray,
                    valid: np.ndarray | None = None, window_anchor: str = "centre") -> Metrics:
    """Table I over the counted steps.

    Args:
        est: (K, 3) estimates, m (NaN rows = no estimate, excluded).
        truth: (K, 3) truth at t_k, m.
        W: (K,) window used, s. L_i: (K,) compute, s.
        valid: (K,) bool, truth present (default all).
        window_anchor: "centre" (L_t = W/2 + L_i) or "causal" (window ends at t_k: L_t = L_i).
    """
    if window_anchor not in ("centre", "causal"):
        raise ValueError(f"window_anchor must be 'centre' or 'causal', got {window_anchor!r}")
    est = np.asarray(est, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    W = np.asarray(W, dtype=np.float64)
    L_i = np.asarray(L_i, dtype=np.float64)
    m = _mask(est, truth, W, L_i, valid) & np.all(np.isfinite(est), axis=1)
    n = int(m.sum())
    if n == 0:
        nan = float("nan")
        return Metrics(nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, 0)
    d = est[m] - truth[m]
    e = np.linalg.norm(d, axis=1)
    mae = np.abs(d).mean(axis=0)
    return Metrics(Dx=float(mae[0]), Dy=float(mae[1]), Dz=float(mae[2]), E=float(e.mean()),
                   P95=float(np.percentile(e, 95)), SR03=float(100.0 * np.mean(e <= 0.3)),
                   SR05=float(100.0 * np.mean(e <= 0.5)), Lw=float(W[m].mean()),
                   Li=float(L_i[m].mean()),
                   Lt=float(((0.0 if window_anchor == "causal" else W[m] / 2) + L_i[m]).mean()),
                   steps=n)


@dataclass(frozen=True)
class CueMetrics:
    """What the user receives (units and step counting in the module docstring); E_track and
    E_cue NaN where no step counted, detect NaN with no drone-present step."""

    E_track: float
    E_cue: float
    detect: float
    false_cue_s: float
    cue_steps: int

    def as_dict(self) -> dict[str, float | int]:
        """JSON-ready dict with exactly the keys CUE_METRIC_KEYS."""
        return asdict(self)


def compute_cue_metrics(track: np.ndarray, cue: np.ndarray, confirmed: np.ndarray,
                        truth: np.ndarray, present: np.ndarray, truth_out: np.ndarray,
                        present_out: np.ndarray, step_s: float) -> CueMetrics:
    """E_track, E_cue, detect, false_cue_s of K steps (module docstring).

    Args:
        track: (K, 3) confirmed track position at t_k, m (rows where not confirmed ignored).
        cue: (K, 3) emitted position (track predicted to t_out), m.
        confirmed: (K,) bool, a confirmed track at the step.
        truth: (K, 3) truth at t_k, m. present: (K,) bool, drone present at t_k.
        truth_out: (K, 3) truth at t_out, m. present_out: (K,) bool, drone present at t_out.
        step_s: the step period, s (each false-cue step counts this long).
    """
    track = np.asarray(track, dtype=np.float64)
    cue = np.asarray(cue, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    truth_out = np.asarray(truth_out, dtype=np.float64)
    K = track.shape[0]
    for name, a in (("track", track), ("cue", cue), ("truth", truth), ("truth_out", truth_out)):
        if a.shape != (K, 3):
            raise ValueError(f"{name} must be (K={K}, 3), got {a.shape}")
    flags = [np.asarray(f, dtype=bool) for f in (confirmed, present, present_out)]
    for name, f in zip(("confirmed", "present", "present_out"), flags, strict=True):
        if f.shape != (K,):
            raise ValueError(f"{name} must be (K={K},), got {f.shape}")
    if not (np.isfinite(step_s) and step_s > 0):
        raise ValueError(f"step_s must be a positive period in s, got {step_s}")
    conf, pres, pres_out = flags
    conf = conf & np.all(np.isfinite(track), axis=1)
    pres = pres & np.all(np.isfinite(truth), axis=1)
    pres_out = pres_out & np.all(np.isfinite(truth_out), axis=1)
    e_track = np.linalg.norm(track - truth, axis=1)
    m_track = conf & pres
    m_cue = conf & pres_out & np.all(np.isfinite(cue), axis=1)
    e_cue = np.linalg.norm(cue - truth_out, axis=1)
    false = conf & (~pres | ~(e_track <= FALSE_CUE_RADIUS_M))
    nan = float("nan")
    return CueMetrics(E_track=float(e_track[m_track].mean()) if m_track.any() else nan,
                      E_cue=float(e_cue[m_cue].mean()) if m_cue.any() else nan,
                      detect=float(conf[pres].mean()) if pres.any() else nan,
                      false_cue_s=float(false.sum() * step_s), cue_steps=int(m_track.sum()))


def coverage(est: np.ndarray, valid: np.ndarray) -> float:
    """Fraction of valid steps (K,) whose estimate (K, 3) is finite; NaN if none valid."""
    v = np.asarray(valid, dtype=bool)
    if not v.any():
        return float("nan")
    return float(np.all(np.isfinite(np.asarray(est)[v]), axis=1).mean())


def direction_error_deg(est: np.ndarray, truth: np.ndarray,
                        origin: np.ndarray | None = None) -> np.ndarray:
    """(K,) angle between estimated and true direction from `origin` (3,), degrees."""
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    a = np.asarray(est, dtype=np.float64) - o
    b = np.asarray(truth, dtype=np.float64) - o
    cosv = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cosv, -1.0, 1.0)))


def format_table(rows: dict[str, Metrics], cues: dict[str, CueMetrics] | None = None) -> str:
    """Rows name -> Metrics as a fixed-width text table (the columns of Table I), then the
    cue metrics of the same row from `cues` (blank for a row without)."""
    head = (f"{'run':<24} {'Dx':>6} {'Dy':>6} {'Dz':>6} {'E':>6} {'P95':>6} {'SR0.3':>6} "
            f"{'SR0.5':>6} {'Lw':>6} {'Li':>7} {'Lt':>6} {'steps':>6} {'E_trk':>6} "
            f"{'E_cue':>6} {'detect':>6} {'false_s':>7}")
    lines = [head, "-" * len(head)]
    for name, m in rows.items():
        c = (cues or {}).get(name)
        tail = "" if c is None else (f" {c.E_track:6.2f} {c.E_cue:6.2f} {c.detect:6.3f} "
                                     f"{c.false_cue_s:7.1f}")
        lines.append(f"{name:<24} {m.Dx:6.2f} {m.Dy:6.2f} {m.Dz:6.2f} {m.E:6.2f} {m.P95:6.2f} "
                     f"{m.SR03:6.1f} {m.SR05:6.1f} {m.Lw:6.3f} {m.Li:7.4f} {m.Lt:6.3f} "
                     f"{m.steps:6d}" + tail)
    return "\n".join(lines)
