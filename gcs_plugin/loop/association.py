"""Global-nearest-neighbour (GNN) assignment: the fusion tracker's association step.

One array's measurements of one step against the live tracks (or one array's free bearings
against another's, for births): a cost matrix d2 (n rows x m columns, the Mahalanobis
distance of each pair) and a mask of the pairs that may be joined (inside the gate, not
ruled out by another constraint). The assignment joins each row to at most one column and
each column to at most one row, maximising first the number of pairs joined and then
minimising the sum of their d2 (scipy.optimize.linear_sum_assignment, Hungarian method, on
d2 with the forbidden pairs at a cost above any sum of allowed ones). A row left out is a
free measurement; with one row this is plain nearest neighbour (the allowed column of least
d2).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

FORBIDDEN_COST = 1e12
"""The cost of a forbidden pair: above any sum of allowed d2 (each at most a gate, < 100)."""


def gnn_assign(d2: np.ndarray, allowed: np.ndarray) -> list[tuple[int, int]]:
    """The GNN pairs (row, column) of a cost matrix.

    Args:
        d2: (n, m) float, the cost of joining row i to column j (finite where allowed).
        allowed: (n, m) bool, which pairs may be joined.

    Returns:
        (i, j) pairs, sorted by i; every i and every j at most once; only allowed pairs.
    """
    d2 = np.asarray(d2, dtype=np.float64)
    allowed = np.asarray(allowed, dtype=bool)
    if d2.ndim != 2 or d2.shape != allowed.shape:
        raise ValueError(f"d2 {d2.shape} and allowed {allowed.shape} must be the same (n, m)")
    if d2.size == 0 or not allowed.any():
        return []
    if not np.all(np.isfinite(d2[allowed])):
        raise ValueError("d2 must be finite on every allowed pair")
    if d2.shape == (1, 1):  # one bearing, one track: the usual case (no solver call)
        return [(0, 0)]
    cost = np.where(allowed, d2, FORBIDDEN_COST)
    rows, cols = linear_sum_assignment(cost)
    return sorted((int(i), int(j)) for i, j in zip(rows, cols, strict=True) if allowed[i, j])
