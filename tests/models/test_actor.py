"""Actor ONNX export: output in [0, 1]^2, parity with torch, the sigmoid-Gaussian density."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import pytest
import torch
from stable_baselines3.common.utils import ConstantSchedule

from models.policy_net import (
    DeterministicActor,
    SigmoidDiagGaussianDistribution,
    SigmoidGaussianActorCriticPolicy,
    export_actor,
)

ARTIFACT = Path(__file__).resolve().parents[2] / "models" / "artifacts" / "actor.onnx"


def _policy(seed: int = 0, log_std_init: float = 0.0) -> SigmoidGaussianActorCriticPolicy:
    torch.manual_seed(seed)
    obs = gym.spaces.Box(0.0, 1.0, (4,), np.float32)
    act = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
    pol = SigmoidGaussianActorCriticPolicy(obs, act, ConstantSchedule(3e-4),
                                           log_std_init=log_std_init)
    # move the mean head away from its tiny orthogonal init so outputs span (0, 1)
    head = pol.action_net
    assert isinstance(head, torch.nn.Linear)
    with torch.no_grad():
        head.weight.normal_(0.0, 2.0)
        head.bias.normal_(0.0, 1.0)
    return pol


def test_architecture_is_two_separate_64_relu_mlps() -> None:
    pol = _policy()
    pi = [m for m in pol.mlp_extractor.policy_net]
    vf = [m for m in pol.mlp_extractor.value_net]
    for net in (pi, vf):
        lin = [m for m in net if isinstance(m, torch.nn.Linear)]
        assert [(m.in_features, m.out_features) for m in lin] == [(4, 64), (64, 64)]
        assert sum(isinstance(m, torch.nn.ReLU) for m in net) == 2
    assert not set(map(id, pol.mlp_extractor.policy_net.parameters())) & \
        set(map(id, pol.mlp_extractor.value_net.parameters()))


def test_export_parity_and_bounds(tmp_path: Path) -> None:
    pol = _policy(seed=3)
    res = export_actor(pol, tmp_path / "actor.onnx", n_parity=2048)
    assert res.max_abs_diff < 1e-5
    sess = ort.InferenceSession(str(tmp_path / "actor.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["state"]
    assert [o.name for o in sess.get_outputs()] == ["action"]
    rng = np.random.default_rng(1)
    for B in (1, 7, 300):  # the batch axis is dynamic
        s = rng.random((B, 4)).astype(np.float32)
        got = sess.run(["action"], {"state": s})[0]
        with torch.no_grad():
            ref = DeterministicActor(pol)(torch.from_numpy(s)).numpy()
        assert got.shape == (B, 2) and got.dtype == np.float32
        np.testing.assert_allclose(got, ref, atol=1e-6)
        assert np.all((got >= 0) & (got <= 1))
    # the deterministic action is sigmoid(mu) of the SB3 policy
    s5 = torch.from_numpy(rng.random((5, 4)).astype(np.float32))
    with torch.no_grad():
        det = pol._predict(s5, deterministic=True).numpy()
    np.testing.assert_allclose(sess.run(["action"], {"state": s5.numpy()})[0], det, atol=1e-6)
    # the actor does spread over the action range (not a constant)
    big = rng.random((2000, 4)).astype(np.float32)
    out = sess.run(["action"], {"state": big})[0]
    assert out.std(axis=0).min() > 0.02


def test_sigmoid_gaussian_density_integrates_to_one_and_matches_change_of_variables() -> None:
    d = SigmoidDiagGaussianDistribution(1)
    mu, log_std = torch.tensor([[0.7]]), torch.tensor([0.3])
    d.proba_distribution(mu, log_std)
    a = torch.linspace(1e-5, 1 - 1e-5, 200001).reshape(-1, 1)
    dens = d.log_prob(a).exp()
    integral = torch.trapezoid(dens, a[:, 0]).item()
    assert abs(integral - 1.0) < 1e-3
    # change of variables against torch's TransformedDistribution
    ref = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(0.7, float(np.exp(0.3))),
        [torch.distributions.transforms.SigmoidTransform()])
    x = torch.tensor([[0.01], [0.3], [0.5], [0.9], [0.999]])
    np.testing.assert_allclose(d.log_prob(x).numpy(), ref.log_prob(x)[:, 0].numpy(), rtol=1e-4)


def test_entropy_modes() -> None:
    """"sample": no closed form (PPO estimates -log pi, which pulls actions to 1/2);
    "gaussian": the pre-squash entropy, the same for every mean."""
    mc = SigmoidDiagGaussianDistribution(2, entropy_mode="sample")
    mc.proba_distribution(torch.zeros(3, 2), torch.tensor([0.2, -0.5]))
    assert mc.entropy() is None
    g = SigmoidDiagGaussianDistribution(2, entropy_mode="gaussian")
    mu = torch.tensor([[0.0, 0.0], [4.0, -3.0], [-2.0, 1.0]])
    g.proba_distribution(mu, torch.tensor([0.2, -0.5]))
    want = (0.2 - 0.5) + 2 * 0.5 * np.log(2 * np.pi * np.e)
    np.testing.assert_allclose(g.entropy().numpy(), [want] * 3, rtol=1e-6)
    # the one-sample estimate of the bounded action's entropy is largest near a = 1/2
    def sample_estimate(m: float) -> float:
        d = SigmoidDiagGaussianDistribution(1)
        d.proba_distribution(torch.full((20000, 1), m), torch.tensor([0.0]))
        return float(-d.log_prob(d.sample(), d.gaussian_actions).mean().item())

    torch.manual_seed(0)
    assert sample_estimate(3.0) < sample_estimate(0.0) - 0.5
    with pytest.raises(ValueError, match="entropy_mode"):
        SigmoidDiagGaussianDistribution(2, entropy_mode="closed")


def test_samples_stay_inside_bounds_and_mode_is_sigmoid_mu() -> None:
    d = SigmoidDiagGaussianDistribution(2)
    mu = torch.tensor([[3.0, -4.0]]).repeat(5000, 1)
    d.proba_distribution(mu, torch.tensor([1.0, 1.0]))
    a = d.sample()
    assert torch.all((a > 0) & (a < 1))
    # log-prob from the cached pre-squash sample equals the one through the logit
    lp_cached = d.log_prob(a, d.gaussian_actions)
    lp_logit = d.log_prob(a)
    ok = (a > 1e-4).all(dim=1) & (a < 1 - 1e-4).all(dim=1)
    np.testing.assert_allclose(lp_cached[ok].numpy(), lp_logit[ok].numpy(), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(d.mode()[0].numpy(), torch.sigmoid(mu[0]).numpy(), atol=1e-7)


def test_policy_rejects_non_unit_action_space() -> None:
    obs = gym.spaces.Box(0.0, 1.0, (4,), np.float32)
    with pytest.raises(ValueError, match=r"Box\[0, 1\]"):
        SigmoidGaussianActorCriticPolicy(obs, gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
                                         ConstantSchedule(3e-4))


def test_shipped_actor_contract() -> None:
    """The committed models/artifacts/actor.onnx: contract, bounds, and its card."""
    assert ARTIFACT.is_file(), f"{ARTIFACT} missing: cuas train policy ... --finalize"
    sess = ort.InferenceSession(str(ARTIFACT), providers=["CPUExecutionProvider"])
    grid = np.array(np.meshgrid(*[np.linspace(0, 1, 6)] * 4)).reshape(4, -1).T.astype(np.float32)
    out = sess.run(["action"], {"state": grid})[0]
    assert out.shape == (grid.shape[0], 2)
    assert np.all(np.isfinite(out)) and np.all((out >= 0) & (out <= 1))
    card = json.loads(ARTIFACT.with_suffix(".json").read_text())
    for key in ("inputs", "outputs", "hyperparameters", "seeds", "train_wall_s"):
        assert key in card
