"""The window policy interface: an AACS state in, an action (W, alpha) out.

`unit_to_action` is the paper's h(.) (Sec. III-A), the one place where a unit
action a = [a_W, a_feat] in [0, 1]^2 becomes W = W_min + a_W (W_max - W_min)
seconds and alpha = a_feat. Every policy (fixed, learned ONNX actor,
baselines) goes through it or its inverse.

The registry of `--policy` names (`make_policy`, `register_policy`) and the runtime
policies are in gcs_plugin.loop.policies.
"""

from __future__ import annotations

import abc

import numpy as np

from gcs_plugin.types import AcousticState, Action

W_MIN = 0.1
"""Shortest window (the probe length), seconds."""
W_MAX = 2.0
"""Longest window, seconds."""


class Policy(abc.ABC):
    """Maps the AACS state s_k to the action (W_k, alpha_k)."""

    name: str = "policy"

    @abc.abstractmethod
    def act(self, state: AcousticState) -> Action:
        """Decide the window of this step from its state."""

    def reset(self) -> None:  # noqa: B027 - stateless policies need nothing
        """Forget any per-stream state (start of a new session/stream)."""

    def begin_step(self, t_k: float) -> None:  # noqa: B027 - only evaluation policies use it
        """Called by the pipeline before `act` with the step's centre time t_k (s).

        Label-free policies ignore it; sim_harness.eval.oracle.OraclePolicy (evaluation
        only) uses it to look up the truth and the audio of the step.
        """


def unit_to_action(a: np.ndarray, w_min: float = W_MIN, w_max: float = W_MAX) -> Action:
    """h(.): unit action (2,) [a_W, a_feat] in [0, 1] -> Action(W seconds, alpha).

    Values outside [0, 1] are clipped (a Gaussian policy may sample past the bounds).
    """
    arr = np.asarray(a, dtype=np.float64).reshape(-1)
    if arr.shape != (2,):
        raise ValueError(f"unit action must have shape (2,), got {np.asarray(a).shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"unit action must be finite, got {arr.tolist()}")
    if not 0.0 < w_min < w_max:
        raise ValueError(f"need 0 < w_min < w_max, got w_min={w_min}, w_max={w_max}")
    u = np.clip(arr, 0.0, 1.0)
    return Action(W=float(w_min + u[0] * (w_max - w_min)), alpha=float(u[1]))


def action_to_unit(action: Action, w_min: float = W_MIN, w_max: float = W_MAX) -> np.ndarray:
    """Inverse of h(.): Action -> (2,) float64 [a_W, a_feat] in [0, 1]."""
    if not w_min <= action.W <= w_max:
        raise ValueError(f"W={action.W} s outside [{w_min}, {w_max}] s")
    if not 0.0 <= action.alpha <= 1.0:
        raise ValueError(f"alpha={action.alpha} outside [0, 1]")
    return np.array([(action.W - w_min) / (w_max - w_min), action.alpha], dtype=np.float64)


class FixedPolicy(Policy):
    """Always the same window W (s) and alpha: the fixed-window baselines."""

    def __init__(self, W: float, alpha: float = 1.0, w_min: float = W_MIN,
                 w_max: float = W_MAX) -> None:
        if not w_min <= W <= w_max:
            raise ValueError(f"fixed window W={W} s outside [{w_min}, {w_max}] s")
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha={alpha} outside [0, 1]")
        self._action = Action(W=float(W), alpha=float(alpha))
        self.name = f"fixed:{W:g}"

    def act(self, state: AcousticState) -> Action:
        return self._action
