"""The oracle window policy: evaluation only, it needs the session's truth.

Per step it runs the localizer on every candidate window and keeps the one nearest the
truth; without truth it refuses with ValueError. Importing this module registers the name
`oracle` for `--policy` (gcs_plugin.loop.policies.make_policy); `cuas replay` and `cuas eval`
import it, the live runner does not (it has no truth).

Glossary: M mics, N samples, C candidates.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from gcs_plugin.loop.policies import PolicyContext, register_policy
from gcs_plugin.loop.policy import ALPHA_GRID, WINDOW_GRID, Policy
from gcs_plugin.types import AcousticState, Action

ORACLE_W: tuple[float, ...] = WINDOW_GRID
"""Oracle candidate windows, s (gcs_plugin.loop.policy.WINDOW_GRID, the training cache's)."""
ORACLE_ALPHA: tuple[float, ...] = ALPHA_GRID
"""Oracle candidate alphas (gcs_plugin.loop.policy.ALPHA_GRID)."""


class OraclePolicy(Policy):
    """Evaluation only: per step, the candidate (W, alpha) whose estimate is nearest the truth.

    The oracle cannot decide from the state alone: before each `act`, the loop
    calls `begin_step(t_k)` (gcs_plugin.loop.pipeline calls it for every policy; the
    label-free ones ignore it); the oracle then runs the localizer on every candidate window
    centred on t_k in the session audio and keeps the minimum-error one.
    `act` without a preceding `begin_step` raises RuntimeError (never a
    silently stale choice).

    Args:
        truth: adapters.session.Truth of the session (required).
        localizer: a gcs_plugin.acoustic.localizer.Localizer.
        audio: (M, N) float32 session audio (sample 0 = stream start).
        fs: sample rate, Hz.
        candidates_W, candidates_alpha: the candidate grid (C = product of both).

    Raises:
        ValueError: truth is None (a session without truth.csv), or no localizer / audio.
    """

    def __init__(self, truth: Any, localizer: Any, audio: np.ndarray | None, fs: int,
                 candidates_W: Sequence[float] = ORACLE_W,
                 candidates_alpha: Sequence[float] = ORACLE_ALPHA) -> None:
        if truth is None:
            raise ValueError("policy 'oracle' needs ground truth: this session has no "
                             "truth.csv (the oracle is for evaluation only)")
        if localizer is None:
            raise ValueError("policy 'oracle' needs the localizer (context 'localizer')")
        if audio is None:
            raise ValueError("policy 'oracle' needs the session audio (context 'session')")
        self.truth = truth
        self.localizer = localizer
        self.audio = np.asarray(audio, dtype=np.float32)
        self.fs = int(fs)
        self.candidates = [Action(W=float(w), alpha=float(a))
                           for w in candidates_W for a in candidates_alpha]
        if not self.candidates:
            raise ValueError("the oracle needs at least one candidate")
        self._next: Action | None = None
        self.name = "oracle"

    def begin_step(self, t_k: float) -> None:
        """Choose the min-error candidate whose window centred on t_k (s) lies in the audio."""
        self._next = self.choose(t_k)

    def choose(self, t_k: float) -> Action:
        """The min-error candidate of step t_k (s). Raises ValueError if none fits the audio."""
        p_gt = np.asarray(self.truth.position_at(float(t_k)), dtype=np.float64)
        best, best_e = None, np.inf
        centre = int(round(t_k * self.fs))
        for cand in self.candidates:
            n = int(np.floor(self.fs * cand.W + 1e-9))
            start = centre - n // 2
            if start < 0 or start + n > self.audio.shape[1]:
                continue
            p = self.localizer.localize(np.ascontiguousarray(self.audio[:, start:start + n]),
                                        cand.alpha)
            e = float(np.linalg.norm(np.asarray(p, dtype=np.float64) - p_gt))
            if e < best_e:
                best, best_e = cand, e
        if best is None:
            raise ValueError(f"no oracle candidate window fits the audio around t_k={t_k} s")
        return best

    def act(self, state: AcousticState) -> Action:
        if self._next is None:
            raise RuntimeError("OraclePolicy.act needs begin_step(t_k) first (evaluation only)")
        out, self._next = self._next, None
        return out

    def reset(self) -> None:
        self._next = None


def _oracle(arg: str | None, context: PolicyContext) -> Policy:
    if arg:
        raise ValueError(f"policy 'oracle' takes no argument, got {arg!r}")
    session = context.session
    truth = context.truth if context.truth is not None else getattr(session, "truth", None)
    audio = getattr(session, "audio", None)
    return OraclePolicy(truth, context.localizer, audio, context.fs or 0)


register_policy("oracle", _oracle)
