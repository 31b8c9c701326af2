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
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

METRIC_KEYS = ("Dx", "Dy", "Dz", "E", "P95", "SR03", "SR05", "Lw", "Li", "Lt", "steps")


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


def format_table(rows: dict[str, Metrics]) -> str:
    """Rows name -> Metrics as a fixed-width text table (the columns of Table I)."""
    head = (f"{'run':<24} {'Dx':>6} {'Dy':>6} {'Dz':>6} {'E':>6} {'P95':>6} {'SR0.3':>6} "
            f"{'SR0.5':>6} {'Lw':>6} {'Li':>7} {'Lt':>6} {'steps':>6}")
    lines = [head, "-" * len(head)]
    for name, m in rows.items():
        lines.append(f"{name:<24} {m.Dx:6.2f} {m.Dy:6.2f} {m.Dz:6.2f} {m.E:6.2f} {m.P95:6.2f} "
                     f"{m.SR03:6.1f} {m.SR05:6.1f} {m.Lw:6.3f} {m.Li:7.4f} {m.Lt:6.3f} "
                     f"{m.steps:6d}")
    return "\n".join(lines)
