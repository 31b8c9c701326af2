"""The stage III actor-critic (paper Sec. III-C) and the ONNX export of its actor.

Actor and critic are separate two-layer MLPs with 64 ReLU units each. The
actor is a sigmoid-bounded diagonal Gaussian: a pre-squash sample
u ~ N(mu(s), diag(sigma^2)) becomes the action a = sigmoid(u) in (0, 1)^A,
so no unbounded Gaussian is ever clipped. Its density carries the Jacobian of
the sigmoid, da/du = a (1 - a):

    log pi(a | s) = sum_i [ log N(u_i; mu_i, sigma_i) - log a_i - log(1 - a_i) ],
    u = logit(a),

written with softplus so that it is stable near the bounds
(log a = -softplus(-u), log(1 - a) = -softplus(u)). The deterministic action
is sigmoid(mu): the median of the bounded distribution, and what the ONNX
actor computes.

Entropy bonus (`entropy_mode`). The entropy of the bounded action has no closed
form. "sample" returns None, and stable-baselines3 PPO then regularises with the
one-sample estimate -log pi(a | s) (as it does for its tanh-squashed policies);
but that estimate equals H(u) + E[log a + log(1 - a)], whose second term is
largest at a = 1/2, so the bonus pulls every action towards the middle of its
range whatever the reward says. "gaussian" (the default of `cuas train
policy`) returns the closed-form entropy of the pre-squash
Gaussian, sum_i log sigma_i + const: it rewards exploration (sigma) and does not
depend on mu.

Glossary: B batch, S state dimension (4: [Q, D, C_clo, xi_bar]), A action
dimension (2: [a_W, a_feat]), H hidden units (64).
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn
from torch.nn.functional import softplus

from gcs_plugin.artifacts import onnx_session

HIDDEN = 64
"""H: hidden units of each of the two layers of actor and critic."""

ENTROPY_MODES = ("sample", "gaussian")
"""How the entropy bonus is computed (module docstring)."""

LOGIT_EPS = 1e-6
"""Actions are clamped to [eps, 1 - eps] before logit() when their density is evaluated."""


class SigmoidDiagGaussianDistribution(DiagGaussianDistribution):
    """Diagonal Gaussian in the pre-squash space, pushed through a sigmoid.

    Args:
        action_dim: A.
        eps: clamp of actions away from {0, 1} before the logit (float32 rounds
            sigmoid(u) to exactly 1 for u > ~17).
    """

    def __init__(self, action_dim: int, eps: float = LOGIT_EPS,
                 entropy_mode: str = "sample") -> None:
        super().__init__(action_dim)
        if not 0.0 < eps < 0.5:
            raise ValueError(f"eps must be in (0, 0.5), got {eps}")
        if entropy_mode not in ENTROPY_MODES:
            raise ValueError(f"entropy_mode must be one of {ENTROPY_MODES}, got {entropy_mode!r}")
        self.eps = eps
        self.entropy_mode = entropy_mode
        self.gaussian_actions: torch.Tensor | None = None

    def log_prob(self, actions: torch.Tensor,
                 gaussian_actions: torch.Tensor | None = None) -> torch.Tensor:
        """(B,) log-density of bounded actions (B, A) in (0, 1), sigmoid Jacobian included."""
        if gaussian_actions is None:
            a = actions.clamp(self.eps, 1.0 - self.eps)
            gaussian_actions = torch.log(a) - torch.log1p(-a)
        u = gaussian_actions
        log_prob_u = self.distribution.log_prob(u).sum(dim=-1)
        # log |da/du| = log a + log(1 - a) = -softplus(-u) - softplus(u)
        log_jac = (-softplus(-u) - softplus(u)).sum(dim=-1)
        return log_prob_u - log_jac

    def entropy(self) -> torch.Tensor | None:
        """"sample": None (PPO uses -log pi(a|s) of the batch); "gaussian": (B,) the entropy
        of the pre-squash Gaussian (module docstring)."""
        if self.entropy_mode == "gaussian":
            return self.distribution.entropy().sum(dim=-1)
        return None

    def sample(self) -> torch.Tensor:
        """(B, A) a = sigmoid(u), u ~ N(mu, sigma) (reparametrised)."""
        self.gaussian_actions = self.distribution.rsample()
        return torch.sigmoid(self.gaussian_actions)

    def mode(self) -> torch.Tensor:
        """(B, A) the deterministic action sigmoid(mu)."""
        self.gaussian_actions = self.distribution.mean
        return torch.sigmoid(self.gaussian_actions)

    def log_prob_from_params(self, mean_actions: torch.Tensor,
                             log_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        actions = self.actions_from_params(mean_actions, log_std)
        return actions, self.log_prob(actions, self.gaussian_actions)


class SigmoidGaussianActorCriticPolicy(ActorCriticPolicy):
    """stable-baselines3 actor-critic: separate 2 x 64 ReLU MLPs, sigmoid-Gaussian actor.

    Takes the same arguments as `ActorCriticPolicy`; `net_arch` and
    `activation_fn` default to the paper's (dict(pi=[64, 64], vf=[64, 64]), ReLU), plus
    `entropy_mode` (one of ENTROPY_MODES, module docstring; "sample" for models saved before
    it existed). The action space must be Box[0, 1]^A.
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space,
                 lr_schedule: Any, entropy_mode: str = "sample", **kwargs: Any) -> None:
        self.entropy_mode = entropy_mode  # checked by the distribution, built in _build
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"action space must be a Box, got {action_space}")
        if not (np.all(action_space.low == 0.0) and np.all(action_space.high == 1.0)):
            raise ValueError(
                f"action space must be Box[0, 1]^A, got low={action_space.low}, "
                f"high={action_space.high}")
        kwargs.setdefault("net_arch", dict(pi=[HIDDEN, HIDDEN], vf=[HIDDEN, HIDDEN]))
        kwargs.setdefault("activation_fn", nn.ReLU)
        if kwargs.get("use_sde"):
            raise ValueError("use_sde is not supported by the sigmoid-Gaussian actor")
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        assert isinstance(self.action_space, spaces.Box)  # checked in __init__
        self.action_dist = SigmoidDiagGaussianDistribution(int(self.action_space.shape[0]),
                                                           entropy_mode=self.entropy_mode)
        super()._build(lr_schedule)


class DeterministicActor(nn.Module):
    """The deterministic actor of a trained policy: state (B, S) -> action (B, A) = sigmoid(mu).

    Holds copies of the actor MLP and its mean head (the critic is not needed
    at run time).
    """

    def __init__(self, policy: SigmoidGaussianActorCriticPolicy) -> None:
        super().__init__()
        self.policy_net = _copy_module(policy.mlp_extractor.policy_net)
        self.action_net = _copy_module(policy.action_net)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """state (B, S) float32 -> action (B, A) float32 in (0, 1)."""
        return torch.sigmoid(self.action_net(self.policy_net(state)))


def _copy_module(m: nn.Module) -> nn.Module:
    out = copy.deepcopy(m).to("cpu").eval()
    for p in out.parameters():
        p.requires_grad_(False)
    return out


@dataclass(frozen=True)
class ActorExport:
    """What `export_actor` wrote and measured.

    Attributes:
        path: the .onnx file.
        max_abs_diff: largest |onnxruntime - torch| over the parity batch.
        n_parity: B of the parity batch.
    """

    path: Path
    max_abs_diff: float
    n_parity: int


def export_actor(policy: SigmoidGaussianActorCriticPolicy, out_path: str | Path,
                 n_parity: int = 4096, seed: int = 0, tol: float = 1e-5) -> ActorExport:
    """Export the deterministic actor of a trained policy (see `export_state_action`)."""
    # an actor that reads only the leading entries of a wider training observation
    # (models.privileged_critic) is exported over those
    n_state = int(getattr(policy, "n_actor_obs",
                          policy.observation_space.shape[0]))  # type: ignore[index]
    return export_state_action(DeterministicActor(policy).eval(), n_state, out_path, n_parity,
                               seed, tol)


def export_state_action(module: nn.Module, n_state: int, out_path: str | Path,
                        n_parity: int = 4096, seed: int = 0, tol: float = 1e-5) -> ActorExport:
    """Export a state -> action module to ONNX and check parity.

    The graph has input `state` float32 [B, S] (B dynamic) and output
    `action` float32 [B, A] in [0, 1]. Parity: onnxruntime vs torch on B =
    n_parity random states in [0, 1]^S plus the 2^S corners of the cube.

    Raises:
        RuntimeError: parity worse than `tol` or an output outside [0, 1].
    """
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    module = module.eval()
    dummy = torch.zeros(2, n_state, dtype=torch.float32)
    # the TorchScript exporter: for a 3-layer MLP it gives the same graph as the dynamo
    # exporter in ~1 s instead of ~15 s on this machine (torch is pinned to 2.13)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module, (dummy,), str(out), input_names=["state"], output_names=["action"],
            dynamic_axes={"state": {0: "B"}, "action": {0: "B"}}, opset_version=17,
            dynamo=False,
        )
    rng = np.random.default_rng(seed)
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * n_state)).reshape(n_state, -1).T
    states = np.concatenate([rng.random((n_parity, n_state)), corners]).astype(np.float32)
    with torch.no_grad():
        ref = module(torch.from_numpy(states)).numpy()
    sess = onnx_session(out)
    got = sess.run(["action"], {"state": states})[0]
    diff = float(np.max(np.abs(got - ref)))
    if not diff <= tol:
        raise RuntimeError(f"ONNX parity {diff:.3g} worse than tol {tol:g}")
    if not (np.all(got >= 0.0) and np.all(got <= 1.0)):
        raise RuntimeError("ONNX output left [0, 1]")
    return ActorExport(path=out, max_abs_diff=diff, n_parity=int(states.shape[0]))
