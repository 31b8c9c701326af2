"""An asymmetric ("privileged") critic for stage III training: a variance fix that keeps
every PPO hyper-parameter of the paper.

Why. In `WindowEnv` the action of step k moves only r_k (and, through the tracker, the
small xi term of later steps), but with gamma 0.99 and GAE 0.95 its advantage sums the
TD errors of the next ~17 steps, each carrying that step's localizer error, which varies
by metres from step to step whatever the action (docs/ppo.md, "Why PPO does not beat a
constant"). A critic that reads only the four cues cannot predict those errors, so they
stay in the advantage as noise. Here the critic also reads, from the training cache,
what the errors of the current step and of the rest of the stretch are at every grid
(W, alpha): its value can then account for them, and the advantage of step k keeps the
effect of the action (and the sampling noise of later actions), not the error noise.

The actor still reads only the first four entries, [Q, D, C_clo, xi_bar]: what it sees,
what it is exported as (`state` [B, 4] -> `action` [B, 2]) and what runs at run time are
unchanged. The extra entries exist only in training (they use the truth, as the reward
does). Asymmetric actor-critic: Pinto et al., "Asymmetric Actor Critic for Image-Based
Robot Learning", RSS 2018.

Critic features of step k of a flight (G = G_W * G_A grid points, errors e_k(g) =
||p_k(g) - truth_k|| in m (or the reward's error, models.env.step_error), clipped at
ERR_CLIP_M and divided by ERR_SCALE_M):

    now_k(g)  = e_k(g)                                              (G)
    next_k(g) = (1 - gamma) sum_{j = k+1}^{b-1} gamma^(j-k-1) e_j(g)  (G)
    left_k    = gamma^(b-1-k)                                       (1)

where b is the end of the stretch with the drone present that holds k (episodes never
leave one). F = 2 G + 1 (73 for the 12 x 3 grid).

Glossary: K steps of a flight, G grid points, F critic features, B batch.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from models.env import WindowEnv, step_error
from models.policy_cache import PolicyCache, present_stretches
from models.policy_net import HIDDEN, SigmoidGaussianActorCriticPolicy

N_ACTOR_OBS = 4
"""The actor reads the first 4 observation entries, [Q, D, C_clo, xi_bar]."""

ERR_CLIP_M = 50.0
"""Errors above this (m) are clipped before they become critic features."""

ERR_SCALE_M = 10.0
"""Critic features are errors divided by this (m), so they sit around [0, 5]."""

def flight_critic_features(p: np.ndarray, truth: np.ndarray, present: np.ndarray,
                           gamma: float, reward_error: str = "E") -> np.ndarray:
    """Critic features of every step of one flight (module docstring).

    Args:
        p: (K, G_W, G_A, 3) localizer outputs per grid point, ENU m.
        truth: (K, 3) ground truth, ENU m (NaN where the drone is absent is fine).
        present: (K,) bool.
        gamma: the PPO discount, in [0, 1).
        reward_error: the error the reward uses (models.env.REWARD_ERRORS).

    Returns:
        (K, F) float32, F = 2 G_W G_A + 1; rows of absent steps are 0.
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    K = int(p.shape[0])
    if truth.shape != (K, 3) or present.shape != (K,):
        raise ValueError(f"truth {truth.shape} / present {present.shape} do not match "
                         f"p {p.shape}")
    G = int(np.prod(p.shape[1:3]))
    err = step_error(p.reshape(K, G, 3).astype(np.float64), truth[:, None, :], reward_error)
    x = np.minimum(np.nan_to_num(err, nan=ERR_CLIP_M), ERR_CLIP_M) / ERR_SCALE_M
    out = np.zeros((K, 2 * G + 1), dtype=np.float64)
    for a, b in present_stretches(present):
        s = np.zeros(G)  # sum_{j > k} gamma^(j-k-1) x_j, built from the end of the stretch
        for k in range(b - 1, a - 1, -1):
            out[k, :G] = x[k]
            out[k, G:2 * G] = (1.0 - gamma) * s
            out[k, 2 * G] = gamma ** (b - 1 - k)
            s = x[k] + gamma * s
    return out.astype(np.float32)


def critic_features(cache: PolicyCache, gamma: float, reward_error: str = "E"
                    ) -> list[np.ndarray]:
    """`flight_critic_features` of every flight of the cache, in its order."""
    return [flight_critic_features(f.p, f.truth, f.present, gamma, reward_error)
            for f in cache.flights]


class PrivilegedObs(gym.ObservationWrapper[np.ndarray, np.ndarray, np.ndarray]):
    """A WindowEnv whose observation is [state (4), critic features (F)] (training only).

    Args:
        env: the WindowEnv (not wrapped: its flight_index and observed_step are read).
        features: critic_features of env.cache, one (K, F) array per flight.
    """

    def __init__(self, env: WindowEnv, features: list[np.ndarray]) -> None:
        super().__init__(env)
        if len(features) != len(env.cache.flights):
            raise ValueError(f"{len(features)} feature arrays for "
                             f"{len(env.cache.flights)} flights")
        n_f = {int(a.shape[1]) for a in features}
        if len(n_f) != 1:
            raise ValueError(f"feature arrays differ in width: {sorted(n_f)}")
        for f, a in zip(env.cache.flights, features, strict=True):
            if a.shape[0] != f.n_steps:
                raise ValueError(f"flight {f.name}: {a.shape[0]} feature rows for "
                                 f"{f.n_steps} steps")
        self._window_env = env
        self._features = features
        n = N_ACTOR_OBS + n_f.pop()
        low = np.zeros(n, dtype=np.float32)
        high = np.full(n, ERR_CLIP_M / ERR_SCALE_M, dtype=np.float32)  # errors clipped
        high[:N_ACTOR_OBS] = 1.0
        self.observation_space = gym.spaces.Box(low, high, (n,), np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        env = self._window_env
        row = self._features[env.flight_index][env.observed_step]
        return np.concatenate([np.asarray(observation, dtype=np.float32), row])


class SplitMlpExtractor(nn.Module):
    """Separate actor and critic MLPs where the actor reads only the first n_actor inputs.

    The interface of stable-baselines3's MlpExtractor (latent_dim_pi, latent_dim_vf,
    forward, forward_actor, forward_critic, policy_net, value_net).

    Args:
        n_obs: observation entries the critic reads (all of them).
        n_actor: leading entries the actor reads.
        hidden: units of each of the two layers of each MLP.
        activation_fn: the activation class (nn.ReLU, the paper's).
    """

    def __init__(self, n_obs: int, n_actor: int, hidden: int = HIDDEN,
                 activation_fn: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        if not 0 < n_actor <= n_obs:
            raise ValueError(f"need 0 < n_actor <= n_obs, got {n_actor}, {n_obs}")
        self.n_actor = int(n_actor)
        self.policy_net = nn.Sequential(nn.Linear(n_actor, hidden), activation_fn(),
                                        nn.Linear(hidden, hidden), activation_fn())
        self.value_net = nn.Sequential(nn.Linear(n_obs, hidden), activation_fn(),
                                       nn.Linear(hidden, hidden), activation_fn())
        self.latent_dim_pi = hidden
        self.latent_dim_vf = hidden

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        """(B, n_obs) -> (B, hidden), from features[:, :n_actor] only."""
        return self.policy_net(features[:, :self.n_actor])

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        """(B, n_obs) -> (B, hidden)."""
        return self.value_net(features)


class PrivilegedCriticPolicy(SigmoidGaussianActorCriticPolicy):
    """The sigmoid-Gaussian actor-critic with a critic that also reads the critic features.

    Same arguments as SigmoidGaussianActorCriticPolicy plus `n_actor_obs` (default 4); the
    observation space is PrivilegedObs's. `DeterministicActor` / `export_actor` export the
    actor over its n_actor_obs inputs, like any other actor.
    """

    def __init__(self, observation_space: gym.spaces.Space, action_space: gym.spaces.Space,
                 lr_schedule: Any, n_actor_obs: int = N_ACTOR_OBS, **kwargs: Any) -> None:
        self.n_actor_obs = int(n_actor_obs)
        if kwargs.get("share_features_extractor") is False:
            raise ValueError("the privileged critic needs the shared (flatten) extractor")
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = SplitMlpExtractor(  # type: ignore[assignment]
            int(self.features_dim), self.n_actor_obs, HIDDEN, self.activation_fn)
