"""Stage III environment (paper Sec. III-C): choose (W_k, alpha_k) from the AACS state.

The localizer is frozen. Each step k of a flight targets the centre time t_k
(decision grid, 10 Hz). The agent sees the label-free state

    s_k = [Q_k, D_k, C_clo_k, xi_bar_{k-1}] in [0, 1]^4,

picks a unit action a_k = [a_W, a_feat] in [0, 1]^2, h(a_k) gives
W_k = W_min + a_W (W_max - W_min) and alpha_k = a_feat; the localizer output
p_hat_k for the window of length W_k centred on t_k updates the Kalman
tracker (which gives xi_k and xi_bar_k), and the reward is

    r_k = -lambda_e E_k - lambda_w W~_k - lambda_xi (1 - xi_k),
    E_k = ||p_hat_k - p_gt(t_k)||,  W~_k = (W_k - W_min) / (W_max - W_min),

with (lambda_e, lambda_w, lambda_xi) = (1.0, 0.2, 0.1). Ground truth enters
only the reward. For an array that feeds a site's fusion, the range comes from the
geometry and the array contributes its bearing, so `reward_error="bearing_m"` replaces
E_k by the bearing error in metres at the true range (`step_error`: the angle between
p_hat_k and p_gt(t_k) seen from the array centre, in rad, times ||p_gt(t_k)||; the cache
of array sessions is in each array's frame); the form and the weights stay the paper's.
Episodes are contiguous stretches of one flight (steps
where the drone is present), a new tracker per episode.

The environment reads the training cache (models.policy_cache): per step the
probe cues, and the localizer outputs on a grid of windows x alphas. A
continuous action is mapped to the grid by nearest neighbour in (log W, alpha)
(`interpolation="nearest"`, the default: every position the agent sees is a
real localizer output and the W in the reward is the grid W that produced it)
or bilinearly (`"linear"`). Evaluation never uses the cache: it runs the exact
window (models.finalize_policy evaluates through gcs_plugin.loop.pipeline).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from gcs_plugin.loop.policy import StateControl, action_to_unit, unit_to_action
from gcs_plugin.types import Action
from models.policy_cache import FlightCache, PolicyCache, present_stretches
from sim_harness.eval.window_tradeoff import bearing_errors

LAMBDA_E = 1.0
"""Weight of the 3D error E_k (per metre)."""
LAMBDA_W = 0.2
"""Weight of the normalised window length W~_k."""
LAMBDA_XI = 0.1
"""Weight of the temporal inconsistency 1 - xi_k."""

REWARD_ERRORS = ("E", "bearing_m")
"""What the reward's error term measures (`step_error`): the 3D error E_k (paper), or the
bearing error in metres at the true range (an array that feeds a site's fusion)."""


def step_error(p_hat: np.ndarray, truth: np.ndarray, reward_error: str = "E") -> np.ndarray:
    """The reward's error of localizer outputs p_hat (..., 3) against truth (..., 3), m
    (array frame, centre at the origin): "E" ||p_hat - truth||, "bearing_m" the angle
    between them (rad) x ||truth|| (sim_harness.eval.window_tradeoff.bearing_errors; an
    output at the origin counts as 90 deg).

    Raises:
        ValueError: reward_error is not one of REWARD_ERRORS.
    """
    if reward_error == "E":
        return np.linalg.norm(np.asarray(p_hat, float) - np.asarray(truth, float), axis=-1)
    if reward_error == "bearing_m":
        return bearing_errors(p_hat, truth)[1]
    raise ValueError(f"reward_error must be one of {REWARD_ERRORS}, got {reward_error!r}")


class WindowEnv(gym.Env[np.ndarray, np.ndarray]):
    """gymnasium env over cached flights (see the module docstring).

    Args:
        cache: the PolicyCache.
        tracker_factory: () -> a fresh gcs_plugin.loop.tracker.Tracker (one per episode).
        episode_steps: maximum steps per episode (a stretch of a flight; truncated at the end).
        state_mask, mask_value, feature_control: what the agent sees and controls, the
            gcs_plugin.loop.policy.StateControl the runtime policy applies (`control`).
        interpolation: "nearest" or "linear" mapping of (W, alpha) onto the cache grid.
        lambdas: (lambda_e, lambda_w, lambda_xi).
        reward_error: what the error term measures, one of REWARD_ERRORS (`step_error`);
            info["E"] of a step is that error.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, cache: PolicyCache, tracker_factory: Callable[[], Any],
                 episode_steps: int = 200,
                 state_mask: tuple[bool, bool, bool, bool] = (True, True, True, True),
                 mask_value: float = 0.0, feature_control: bool = True,
                 interpolation: str = "nearest",
                 lambdas: tuple[float, float, float] = (LAMBDA_E, LAMBDA_W, LAMBDA_XI),
                 reward_error: str = "E") -> None:
        super().__init__()
        if reward_error not in REWARD_ERRORS:
            raise ValueError(f"reward_error must be one of {REWARD_ERRORS}, "
                             f"got {reward_error!r}")
        self.reward_error = reward_error
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        if interpolation not in ("nearest", "linear"):
            raise ValueError(f"interpolation must be 'nearest' or 'linear', got {interpolation!r}")
        self.control = StateControl(mask=state_mask, mask_value=mask_value,
                                    feature_control=feature_control)
        self.cache = cache
        self.tracker_factory = tracker_factory
        self.episode_steps = int(episode_steps)
        self.interpolation = interpolation
        self.lambdas = tuple(float(v) for v in lambdas)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (4,), np.float32)
        self.action_space = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
        self._log_grid_W = np.log(cache.grid_W)
        self._segments = self._present_segments()
        if not self._segments:
            raise ValueError("no step of the cache has the drone present")
        lengths = np.array([b - a for _, a, b in self._segments], dtype=np.float64)
        self._seg_p = lengths / lengths.sum()
        self._fi = 0
        self._k = 0
        self._k_end = 0
        self._obs_k = 0
        self._tracker: Any = None

    @property
    def segments(self) -> list[tuple[int, int, int]]:
        """(flight index, first step, end step) of every stretch with the drone present."""
        return list(self._segments)

    @property
    def step_index(self) -> int:
        """k of the step the next `step` call runs, in the current flight."""
        return self._k

    @property
    def flight(self) -> FlightCache:
        """The flight of the current episode."""
        return self.cache.flights[self._fi]

    @property
    def flight_index(self) -> int:
        """Index in cache.flights of the flight of the current episode."""
        return self._fi

    def _present_segments(self) -> list[tuple[int, int, int]]:
        return [(fi, a, b) for fi, f in enumerate(self.cache.flights)
                for a, b in present_stretches(f.present)]

    # -- gymnasium API -------------------------------------------------------------

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode at a random step of a random present stretch (or `options`:
        {"flight": index, "start": k, "end": k_end} for a given one; episode_steps still caps
        its length)."""
        super().reset(seed=seed)
        if options and "flight" in options:
            fi = int(options["flight"])
            if not 0 <= fi < len(self.cache.flights):
                raise ValueError(f"flight index {fi} outside [0, {len(self.cache.flights)})")
            f = self.cache.flights[fi]
            start = int(options.get("start", 0))
            end = int(options.get("end", f.n_steps))
            if not 0 <= start < end <= f.n_steps:
                raise ValueError(f"need 0 <= start < end <= {f.n_steps}, got {start}, {end}")
        else:
            si = int(self.np_random.choice(len(self._segments), p=self._seg_p))
            fi, a, b = self._segments[si]
            start = int(self.np_random.integers(a, max(a + 1, b - self.episode_steps // 2)))
            end = b
        self._fi = fi
        self._k = start
        self._k_end = min(end, start + self.episode_steps)
        self._tracker = self.tracker_factory()
        return self._obs(), {"flight": self.flight.name, "k": self._k}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 2 finite values in [0, 1], got {action!r}")
        act = unit_to_action(a)  # h(.), which clips to [0, 1]
        W, alpha = act.W, self.control.alpha(act.alpha)
        f, k = self.flight, self._k
        p_hat, W_used = self.lookup(f, k, W, alpha)
        track = self._tracker.step(float(f.t[k]), p_hat, f.cues(k))
        # xi is NaN when the tracker had no prediction to compare with (no track, or the
        # step that starts one): no temporal-consistency evidence counts as xi = 0
        xi = float(track.xi) if np.isfinite(track.xi) else 0.0
        E = float(step_error(p_hat, f.truth[k], self.reward_error))
        W_tilde = float(action_to_unit(Action(W=W_used, alpha=alpha))[0])
        le, lw, lx = self.lambdas
        reward = -le * E - lw * W_tilde - lx * (1.0 - xi)
        self._k += 1
        truncated = self._k >= self._k_end
        obs = self._obs() if not truncated else self._obs(k=self._k_end - 1)
        info = {"E": E, "W": W_used, "alpha": float(alpha), "xi": xi, "t_k": float(f.t[k])}
        return obs, float(reward), False, truncated, info

    # -- helpers -----------------------------------------------------------------

    @property
    def observed_step(self) -> int:
        """k of the step the last observation returned describes (the last step played
        when the episode was truncated)."""
        return self._obs_k

    def _obs(self, k: int | None = None) -> np.ndarray:
        f = self.flight
        kk = self._k if k is None else k
        self._obs_k = int(kk)
        xi_bar = float(self._tracker.xi_bar)
        return self.control.apply(np.array([f.Q[kk], f.D[kk], f.C_clo[kk], xi_bar],
                                           dtype=np.float32))

    def lookup(self, f: FlightCache, k: int, W: float, alpha: float) -> tuple[np.ndarray, float]:
        """Localizer output of step k at (W, alpha) from the grid: ((3,) float64, W used s)."""
        gW, gA = self.cache.grid_W, self.cache.grid_alpha
        lw = np.log(np.clip(W, gW[0], gW[-1]))
        al = float(np.clip(alpha, gA[0], gA[-1]))
        if self.interpolation == "nearest":
            i = int(np.argmin(np.abs(self._log_grid_W - lw)))
            j = int(np.argmin(np.abs(gA - al)))
            return f.p[k, i, j].astype(np.float64), float(gW[i])
        i = int(np.clip(np.searchsorted(self._log_grid_W, lw) - 1, 0, len(gW) - 2))
        wi = (lw - self._log_grid_W[i]) / (self._log_grid_W[i + 1] - self._log_grid_W[i])
        if len(gA) == 1:
            j, wj = 0, 0.0
            pa = f.p[k, :, 0]
            pb = pa
        else:
            j = int(np.clip(np.searchsorted(gA, al) - 1, 0, len(gA) - 2))
            wj = (al - gA[j]) / (gA[j + 1] - gA[j])
            pa, pb = f.p[k, :, j], f.p[k, :, j + 1]
        p_lo = (1 - wj) * pa[i] + wj * pb[i]
        p_hi = (1 - wj) * pa[i + 1] + wj * pb[i + 1]
        return ((1 - wi) * p_lo + wi * p_hi).astype(np.float64), float(W)


@dataclass(frozen=True)
class Rollout:
    """Per-step figures of a pass over every present stretch of a cache (S steps).

    Attributes:
        states: (S, 4) observations. actions: (S, 2) unit actions taken.
        reward, E, W, alpha, xi: (S,) per step.
    """

    states: np.ndarray
    actions: np.ndarray
    reward: np.ndarray
    E: np.ndarray
    W: np.ndarray
    alpha: np.ndarray
    xi: np.ndarray

    def summary(self) -> dict[str, float]:
        """Means (and the std of W) over the steps."""
        return {"reward": float(self.reward.mean()), "E": float(self.E.mean()),
                "W": float(self.W.mean()), "W_std": float(self.W.std()),
                "alpha": float(self.alpha.mean()), "steps": int(self.reward.size)}


def rollout(env: WindowEnv, act: Callable[[np.ndarray, FlightCache, int], np.ndarray]) -> Rollout:
    """Run `act(obs, flight, k) -> unit action (2,)` over every present stretch of env's cache
    (each stretch one episode from its first to its last step, a fresh tracker each)."""
    cols: dict[str, list[Any]] = {k: [] for k in ("s", "a", "r", "E", "W", "alpha", "xi")}
    for fi, a, b in env.segments:
        obs, _ = env.reset(options={"flight": fi, "start": a, "end": b})
        done = False
        while not done:
            action = np.asarray(act(obs, env.flight, env.step_index), dtype=np.float64)
            cols["s"].append(obs)
            cols["a"].append(action)
            obs, r, term, trunc, info = env.step(action)
            cols["r"].append(r)
            for key in ("E", "W", "alpha", "xi"):
                cols[key].append(info[key])
            done = term or trunc
    return Rollout(states=np.array(cols["s"]), actions=np.array(cols["a"]),
                   reward=np.array(cols["r"]), E=np.array(cols["E"]), W=np.array(cols["W"]),
                   alpha=np.array(cols["alpha"]), xi=np.array(cols["xi"]))


