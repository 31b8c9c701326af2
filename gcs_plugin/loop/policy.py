"""The window policy interface: an AACS state in, an action (W, alpha) out.

`unit_to_action` is the paper's h(.) (Sec. III-A), the one place where a unit
action a = [a_W, a_feat] in [0, 1]^2 becomes W = W_min + a_W (W_max - W_min)
seconds and alpha = a_feat. Every policy (fixed, learned ONNX actor,
baselines) goes through it or its inverse.

This module is also the one home of the decision rate (`STEP_RATE_HZ`) and of what a
learned policy sees and controls (`StateControl`: the state mask and feature control, read
from a model card); training (models/env.py) and the runtime actor use the same one.

The registry of `--policy` names (`make_policy`, `register_policy`) and the runtime
policies are in gcs_plugin.loop.policies.

Glossary: B batch, S = 4 state entries [Q, D, C_clo, xi_bar], A = 2 action entries.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs_plugin.types import AcousticState, Action

W_MIN = 0.1
"""Shortest window (the probe length), seconds."""
W_MAX = 2.0
"""Longest window, seconds."""
STEP_RATE_HZ = 10.0
"""The decision rate: one policy step (and one track update) every 1 / STEP_RATE_HZ s."""
WINDOW_GRID: tuple[float, ...] = (0.1, 0.14, 0.18, 0.22, 0.3, 0.4, 0.52, 0.68, 0.88, 1.16, 1.52,
                                  2.0)
"""The window grid, s: 12 values about log-spaced over [W_MIN, W_MAX] (np.geomspace(0.1, 2.0,
12) rounded to 0.02 s, so every grid window starts on the 10 ms frame grid of the Mel
front-end). The PPO training cache is computed on it (models.policy_cache) and the
evaluation-only oracle picks from it (sim_harness.eval.oracle)."""
ALPHA_GRID: tuple[float, ...] = (0.0, 0.5, 1.0)
"""The alpha grid of the training cache and the oracle."""
STATE_CUES = ("Q", "D", "C", "X")
"""The state entries by letter, in AcousticState.as_vector() order: Q, D, C = C_clo,
X = xi_bar (the letters of `--state-mask`)."""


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


def window_fraction(W: np.ndarray | float, w_min: float = W_MIN,
                    w_max: float = W_MAX) -> np.ndarray:
    """W~ = (W - w_min) / (w_max - w_min), elementwise float64, unclipped: the W part of h's
    inverse, also the window term of the reward (a window the replay shrank at a stream edge
    may lie below w_min and gives W~ < 0)."""
    return (np.asarray(W, dtype=np.float64) - w_min) / (w_max - w_min)


def action_to_unit(action: Action, w_min: float = W_MIN, w_max: float = W_MAX) -> np.ndarray:
    """Inverse of h(.): Action -> (2,) float64 [a_W, a_feat] in [0, 1]."""
    if not w_min <= action.W <= w_max:
        raise ValueError(f"W={action.W} s outside [{w_min}, {w_max}] s")
    if not 0.0 <= action.alpha <= 1.0:
        raise ValueError(f"alpha={action.alpha} outside [0, 1]")
    return np.array([float(window_fraction(action.W, w_min, w_max)), action.alpha],
                    dtype=np.float64)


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


def parse_state_mask(spec: str | None) -> tuple[bool, bool, bool, bool]:
    """`Q,D,C,X` letters (the cues a policy SEES, STATE_CUES) -> 4 flags.

    None or "" keeps all four. Raises ValueError naming an unknown letter.
    """
    if not spec:
        return (True, True, True, True)
    keep = [False] * len(STATE_CUES)
    for tok in spec.split(","):
        tok = tok.strip().upper()
        if tok not in STATE_CUES:
            raise ValueError(f"state mask entry {tok!r} is not one of {', '.join(STATE_CUES)}")
        keep[STATE_CUES.index(tok)] = True
    return (keep[0], keep[1], keep[2], keep[3])


@dataclass(frozen=True)
class StateControl:
    """What a learned policy sees and controls, the same in training and at run time.

    Args:
        mask: which of the 4 state entries [Q, D, C_clo, xi_bar] the policy sees; the
            others are fed `mask_value`.
        mask_value: the constant fed for a masked entry, in [0, 1].
        feature_control: False: the policy's a_feat is ignored and alpha = 1 (the
            ablation without feature control).
    """

    mask: tuple[bool, bool, bool, bool] = (True, True, True, True)
    mask_value: float = 0.0
    feature_control: bool = True

    def __post_init__(self) -> None:
        if len(self.mask) != len(STATE_CUES):
            raise ValueError(f"state_mask needs {len(STATE_CUES)} flags, got {list(self.mask)}")
        if not 0.0 <= float(self.mask_value) <= 1.0:
            raise ValueError(f"mask_value must be in [0, 1], got {self.mask_value}")
        object.__setattr__(self, "mask", tuple(bool(m) for m in self.mask))
        object.__setattr__(self, "mask_value", float(self.mask_value))
        object.__setattr__(self, "feature_control", bool(self.feature_control))

    @classmethod
    def from_card(cls, card: Mapping[str, Any], where: str = "model card") -> StateControl:
        """From a model card's `state_mask`, `mask_value`, `feature_control` (each optional:
        all seen, 0.0, True). ValueError naming `where` and the bad value."""
        try:
            return cls(mask=tuple(card.get("state_mask", (True, True, True, True))),
                       mask_value=float(card.get("mask_value", 0.0)),
                       feature_control=bool(card.get("feature_control", True)))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None

    def to_card(self) -> dict[str, Any]:
        """The card entries from_card reads back."""
        return {"state_mask": list(self.mask), "mask_value": self.mask_value,
                "feature_control": self.feature_control}

    def apply(self, states: np.ndarray) -> np.ndarray:
        """states (S,) or (B, S) -> float32 copy clipped to [0, 1], masked entries =
        mask_value."""
        s = np.clip(np.asarray(states, dtype=np.float32), 0.0, 1.0)
        if s.shape[-1:] != (len(STATE_CUES),):
            raise ValueError(f"states must have shape (S,) or (B, S) with S = "
                             f"{len(STATE_CUES)}, got {s.shape}")
        s[..., ~np.array(self.mask)] = np.float32(self.mask_value)
        return s

    def alpha(self, a_feat: float) -> float:
        """The alpha a unit a_feat in [0, 1] gives: itself, or 1 without feature control."""
        return float(a_feat) if self.feature_control else 1.0
