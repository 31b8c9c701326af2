"""The one-target truth of a session of one or several drones, for single-target metrics.

The single-target metrics (sim_harness.eval.metrics: E, detect, E_cue, ...) compare one
position per step with one truth per step. A session of several drones has one truth row
per drone per time (`adapters.session.Truth`, `drone` column), so each step needs a choice
of drone. `single_target_truth` makes it: at each time, of the drones present, the one
nearest to the position scored (the estimate, the track or the cue); the lowest-index
present drone where that position is not finite; drone 0 (not present) where no drone is.
Present is "any drone present". So the single-target figures of a multi-drone session say
how well the output follows *some* drone (what a single-target system can be asked); the
multi-target figures (sim_harness.eval.mot_metrics: per-drone E and detect, GOSPA, id
switches) say whether it follows each one. A one-drone truth is answered by its
`position_at` / `present_at`, unchanged.

Glossary: K times, D drones.
"""

from __future__ import annotations

import numpy as np

from adapters.session import Truth

__all__ = ["single_target_truth"]


def single_target_truth(truth: Truth, t: np.ndarray, near: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(position (K, 3) m, present (K,) bool) of one drone per time (module docstring).

    Args:
        truth: one or several drones.
        t: (K,) times, s (the truth's clock).
        near: (K, 3) the positions scored, m (rows with NaN: no preference); None: none.

    Raises:
        ValueError: `near` not (K, 3).
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if near is not None:
        near = np.asarray(near, dtype=np.float64).reshape(-1, 3)
        if near.shape[0] != t.size:
            raise ValueError(f"near has {near.shape[0]} rows for {t.size} times")
    if truth.drone is None:
        return (np.asarray(truth.position_at(t), dtype=np.float64).reshape(-1, 3),
                np.asarray(truth.present_at(t), dtype=bool).reshape(-1))
    drones = truth.drones
    pos = np.stack([truth.for_drone(i).position_at(t).reshape(-1, 3) for i in drones])
    pres = np.stack([np.asarray(truth.for_drone(i).present_at(t), dtype=bool).reshape(-1)
                     for i in drones])  # (D, K)
    if near is None:
        d = np.zeros(pres.shape)
    else:
        d = np.linalg.norm(pos - near[None, :, :], axis=-1)
        d = np.where(np.isfinite(d), d, 0.0)
    # absent drones never win; ties (no preference) go to the lowest index (argmin's first)
    pick = np.argmin(np.where(pres, d, np.inf), axis=0)
    pick = np.where(pres.any(axis=0), pick, 0)
    k = np.arange(t.size)
    return pos[pick, k], np.asarray(pres.any(axis=0), dtype=bool)
