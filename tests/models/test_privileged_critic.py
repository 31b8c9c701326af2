"""The privileged (asymmetric) critic: its features, the training observation, and a PPO run
whose exported actor still reads the four cues only."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from gcs_plugin.loop.tracker import Tracker
from models.cli_train import add_policy_arguments, policy_args_from_namespace
from models.env import WindowEnv
from models.finalize_policy import training_cache_rollouts
from models.policy_cache import make_toy_cache
from models.policy_net import DeterministicActor, export_actor
from models.privileged_critic import (
    ERR_SCALE_M,
    N_ACTOR_OBS,
    PrivilegedObs,
    critic_features,
    flight_critic_features,
)
from models.train_policy import PolicyTrainArgs, train


def _tracker() -> Tracker:
    return Tracker(dt=0.1)


def test_features_are_the_errors_now_and_their_discounted_future_within_a_stretch() -> None:
    # one grid point (G = 1); errors 10, 20, 30 m over a stretch of 3 steps, then absent,
    # then a stretch of one step with error 40 m
    K, g = 6, 0.5
    truth = np.zeros((K, 3))
    p = np.zeros((K, 1, 1, 3), np.float32)
    p[:, 0, 0, 0] = [10.0, 20.0, 30.0, 99.0, 99.0, 40.0]
    present = np.array([True, True, True, False, False, True])
    f = flight_critic_features(p, truth, present, g)
    assert f.shape == (K, 3)
    x = np.array([10.0, 20.0, 30.0, 0.0, 0.0, 40.0]) / ERR_SCALE_M
    np.testing.assert_allclose(f[:, 0], [x[0], x[1], x[2], 0, 0, x[5]], rtol=1e-6)
    # next_k = (1 - g) sum_{j > k, same stretch} g^(j-k-1) x_j: nothing leaks across the gap
    np.testing.assert_allclose(f[:, 1], [(1 - g) * (x[1] + g * x[2]), (1 - g) * x[2], 0, 0, 0,
                                         0], rtol=1e-6)
    np.testing.assert_allclose(f[:, 2], [g ** 2, g, 1, 0, 0, 1], rtol=1e-6)
    with pytest.raises(ValueError, match="gamma"):
        flight_critic_features(p, truth, present, 1.0)


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")
def test_training_observation_is_the_state_then_the_features_of_the_observed_step() -> None:
    cache = make_toy_cache(0, n_flights=2, n_steps=120)
    feats = critic_features(cache, 0.99)
    G = cache.grid_W.size * cache.grid_alpha.size
    assert [a.shape for a in feats] == [(120, 2 * G + 1)] * 2
    env = PrivilegedObs(WindowEnv(cache, _tracker, episode_steps=20), feats)
    check_env(env, skip_render_check=True)
    plain = WindowEnv(cache, _tracker, episode_steps=20)
    obs, _ = env.reset(options={"flight": 1, "start": 30})
    ref, _ = plain.reset(options={"flight": 1, "start": 30})
    assert obs.shape == (N_ACTOR_OBS + 2 * G + 1,)
    a = np.array([0.3, 0.7], np.float32)
    for k in range(30, 50):
        np.testing.assert_array_equal(obs[:N_ACTOR_OBS], ref)
        # at truncation the observation describes the last step played
        np.testing.assert_array_equal(obs[N_ACTOR_OBS:], feats[1][min(k, 49)])
        obs, r, _, trunc, _ = env.step(a)
        ref, r_ref, _, _, _ = plain.step(a)
        assert r == r_ref
    assert trunc
    with pytest.raises(ValueError, match="feature arrays"):
        PrivilegedObs(WindowEnv(cache, _tracker), feats[:1])


def test_ppo_with_the_privileged_critic_learns_and_exports_a_four_cue_actor() -> None:
    cache = make_toy_cache(0)
    args = PolicyTrainArgs(seed=0, timesteps=6144, n_steps=512, n_envs=4, learning_rate=1e-3,
                           critic="privileged")
    res = train(args, cache, _tracker, progress=False)
    policy = res.model.policy
    assert policy.observation_space.shape == (N_ACTOR_OBS + 2 * 36 + 1,)
    # the actor ignores the critic's features: only the four cues move the action
    rng = np.random.default_rng(0)
    obs = rng.random((32, policy.observation_space.shape[0])).astype(np.float32)
    obs2 = obs.copy()
    obs2[:, N_ACTOR_OBS:] = rng.random((32, obs.shape[1] - N_ACTOR_OBS)) * 5
    with torch.no_grad():
        d1 = policy.get_distribution(torch.from_numpy(obs)).distribution.mean
        d2 = policy.get_distribution(torch.from_numpy(obs2)).distribution.mean
        v1, v2 = policy.predict_values(torch.from_numpy(obs)), \
            policy.predict_values(torch.from_numpy(obs2))
    torch.testing.assert_close(d1, d2)
    assert not torch.allclose(v1, v2)  # ... while the critic reads them
    with tempfile.TemporaryDirectory() as tmp:
        ex = export_actor(policy, Path(tmp) / "actor.onnx")
        import onnxruntime as ort

        sess = ort.InferenceSession(str(ex.path), providers=["CPUExecutionProvider"])
        assert sess.get_inputs()[0].shape[1] == N_ACTOR_OBS
        s = obs[:, :N_ACTOR_OBS]
        with torch.no_grad():
            ref = DeterministicActor(policy)(torch.from_numpy(s)).numpy()
        np.testing.assert_allclose(sess.run(["action"], {"state": s})[0], ref, atol=1e-5)
        # and it learned: on its training cache it beats the untrained constant action
        roll = training_cache_rollouts(cache, ex.path, args)
    const = roll["constant (0.5, 0.5) (untrained actor)"]
    assert roll["actor"]["reward"] > const["reward"] + 0.1, (roll["actor"], const)


def test_cli_critic_flag_reaches_the_run_args() -> None:
    p = argparse.ArgumentParser()
    add_policy_arguments(p)
    assert policy_args_from_namespace(p.parse_args([])).critic == "state"  # the paper's
    got = policy_args_from_namespace(p.parse_args(["--critic", "privileged"]))
    assert got.critic == "privileged"
    with pytest.raises(ValueError, match="critic"):
        train(PolicyTrainArgs(timesteps=64, n_steps=64, n_envs=1, critic="oracle"),
              make_toy_cache(0, n_flights=1, n_steps=50), _tracker, progress=False)
