"""Stage III PPO: a tiny run on the toy env improves its reward; deterministic for a seed."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_plugin.loop.tracker import Tracker
from models.env import WindowEnv
from models.policy_cache import make_toy_cache
from models.train_policy import PolicyTrainArgs, train


def _tracker() -> Tracker:
    return Tracker(dt=0.1)


def _evaluate(cache, policy) -> float:  # type: ignore[no-untyped-def]
    """Mean reward per step of the deterministic policy over every toy flight, start to end."""
    env = WindowEnv(cache, _tracker, episode_steps=10_000)
    rewards = []
    for fi in range(len(cache.flights)):
        obs, _ = env.reset(options={"flight": fi, "start": 0})
        done = False
        while not done:
            action, _ = policy.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            rewards.append(r)
            done = term or trunc
    return float(np.mean(rewards))


def test_tiny_ppo_run_improves_the_toy_reward() -> None:
    cache = make_toy_cache(0)
    # small rollouts and a larger step size so that a few updates show learning; the
    # rest are the paper's hyper-parameters
    args = PolicyTrainArgs(seed=0, timesteps=6144, n_steps=512, n_envs=4, learning_rate=1e-3)
    res = train(args, cache, _tracker, progress=False)
    before = train(PolicyTrainArgs(seed=0, timesteps=1, n_steps=512, n_envs=4), cache, _tracker,
                   progress=False)  # one rollout, one update from the same init
    r_after = _evaluate(cache, res.model.policy)
    r_init = _evaluate(cache, before.model.policy)
    assert r_after > r_init + 0.1, (r_init, r_after)
    # the learned policy uses the state: a clean probe gets a shorter window than a poor one
    clean = res.model.policy.predict(np.array([0.95, 0.1, 0.9, 0.5], np.float32), True)[0]
    poor = res.model.policy.predict(np.array([0.45, 0.1, 0.9, 0.5], np.float32), True)[0]
    assert clean[0] < poor[0]
    assert len(res.curve.timesteps) == 12 and res.wall_s > 0
    # finalize's self-check: on its training cache the actor beats the untrained constant
    import tempfile
    from pathlib import Path

    from models.finalize_policy import training_cache_rollouts
    from models.policy_net import export_actor

    with tempfile.TemporaryDirectory() as tmp:
        actor = export_actor(res.model.policy, Path(tmp) / "actor.onnx").path
        roll = training_cache_rollouts(cache, actor, args)
    assert roll["actor_beats_constants"] is True
    const = roll["constant (0.5, 0.5) (untrained actor)"]
    assert const["W_std"] == 0.0 and roll["actor"]["reward"] > const["reward"] + 0.1


@pytest.mark.parametrize("critic", ["state", "privileged"])
def test_training_is_deterministic_for_a_seed(critic: str) -> None:
    cache = make_toy_cache(1, n_flights=1, n_steps=200)
    args = PolicyTrainArgs(seed=5, timesteps=512, n_steps=256, n_envs=2, batch_size=64,
                           n_epochs=2, critic=critic)
    a = train(args, cache, _tracker, progress=False)
    b = train(args, cache, _tracker, progress=False)
    assert a.curve.reward == b.curve.reward
    pa = [p.detach().numpy() for p in a.model.policy.parameters()]
    pb = [p.detach().numpy() for p in b.model.policy.parameters()]
    assert all(np.array_equal(x, y) for x, y in zip(pa, pb, strict=True))
    c = train(PolicyTrainArgs(seed=6, timesteps=512, n_steps=256, n_envs=2, n_epochs=2,
                              critic=critic), cache, _tracker, progress=False)
    assert c.curve.reward != a.curve.reward


def test_cli_trains_one_seed_from_a_cache(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from models.cli_train import policy_main as main
    from models.policy_cache import save_cache
    from models.train_policy import Curve

    cache = save_cache(make_toy_cache(2, n_flights=1, n_steps=150), tmp_path / "toy.npz")
    out = tmp_path / "run"
    rc = main(["--seed", "3", "--cache", str(cache), "--timesteps", "512", "--n-envs", "2",
               "--out", str(out), "--no-progress", "--state-mask", "Q,X"])
    assert rc == 0
    info = json.loads((out / "run.json").read_text())
    assert info["args"]["seed"] == 3 and info["args"]["state_mask"] == "Q,X"
    assert info["train_wall_s"] > 0
    curve = Curve.read_csv(out / "curve.csv")
    assert curve.timesteps == [2048]
    assert (out / "model.zip").stat().st_size > 1000 and (out / "curve.png").stat().st_size > 1000
    import pytest

    with pytest.raises(ValueError, match="'Y'"):
        main(["--cache", str(cache), "--state-mask", "Q,Y", "--out", str(out)])
    with pytest.raises(ValueError, match="multiple of n_envs"):
        main(["--cache", str(cache), "--n-envs", "3", "--out", str(out)])


def test_ablation_runs_export_as_table_iv_actors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    import pytest

    from models.cli_train import policy_main as main
    from models.finalize_policy import ablation_tag
    from models.policy_cache import save_cache
    from sim_harness.eval.evaluate import ablation_actors

    assert ablation_tag([True, False, False, True], True) == "noDC"
    assert ablation_tag([True] * 4, False) == "nofc"
    assert ablation_tag([True, True, True, False], False) == "noX_nofc"
    with pytest.raises(ValueError, match="not an ablation"):
        ablation_tag([True] * 4, True)
    cache = save_cache(make_toy_cache(2, n_flights=1, n_steps=150), tmp_path / "toy.npz")
    run = tmp_path / "run"
    assert main(["--seed", "1", "--cache", str(cache), "--timesteps", "512", "--n-envs", "2",
                 "--out", str(run), "--no-progress", "--state-mask", "Q,X"]) == 0
    arts = tmp_path / "artifacts"
    arts.mkdir()
    assert main(["--export-ablation", str(run), "--artifacts", str(arts)]) == 0
    card = json.loads((arts / "actor_noDC.json").read_text())
    assert card["state_mask"] == [True, False, False, True] and card["feature_control"] is True
    found = ablation_actors(arts)
    assert [p.name for p, _ in found] == ["actor_noDC.onnx"]
    from gcs_plugin.loop.policies import OnnxActorPolicy

    # the runtime policy reads the card: the hidden cues D and C_clo cannot move the action
    pol = OnnxActorPolicy(arts / "actor_noDC.onnx")
    rng = np.random.default_rng(0)
    s = rng.random((64, 4)).astype(np.float32)
    s2 = s.copy()
    s2[:, 1:3] = rng.random((64, 2))
    np.testing.assert_array_equal(pol.unit_action(s), pol.unit_action(s2))
    s3 = s.copy()
    s3[:, 0] = 1.0 - s3[:, 0]
    assert not np.array_equal(pol.unit_action(s), pol.unit_action(s3))


def test_cli_ablation_flags_reach_the_run_args() -> None:
    import argparse

    from models.cli_train import add_policy_arguments, policy_args_from_namespace

    p = argparse.ArgumentParser()
    add_policy_arguments(p)
    a = policy_args_from_namespace(p.parse_args(["--gamma", "0", "--ent-coef", "0",
                                          "--select-benchmark", "rooftop-val-types"]))
    assert (a.gamma, a.ent_coef, a.select_benchmark) == (0.0, 0.0, "rooftop-val-types")
    d = policy_args_from_namespace(p.parse_args([]))
    assert (d.gamma, d.ent_coef, d.select_benchmark) == (0.99, 0.01, "rooftop-val")  # the paper's


def test_finalize_never_selects_on_a_test_benchmark(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import dataclasses

    import pytest

    from models.finalize_policy import finalize

    args = dataclasses.replace(PolicyTrainArgs(), select_benchmark="rooftop-test")
    with pytest.raises(ValueError, match="not a validation benchmark"):
        finalize([tmp_path / "run"], tmp_path / "art", args)


def test_cli_keeps_every_option_and_has_one_flag_per_field() -> None:
    import argparse
    import dataclasses

    from models.cli_train import add_policy_arguments, policy_args_from_namespace

    p = argparse.ArgumentParser()
    add_policy_arguments(p)
    flags = {s for a in p._actions for s in a.option_strings}
    # the options of `cuas train policy` before its flags were generated from the dataclass
    before = {"--artifacts", "--baselines", "--benchmark", "--cache", "--cache-only",
              "--cache-workers", "--critic", "--cross-fit", "--cross-fit-no-calibration",
              "--data-dir", "--ent-coef", "--entropy", "--export-ablation", "--finalize",
              "--gamma", "--grid-alpha", "--lambda-w", "--localizer",
              "--localizer-checkpoint", "--model", "--n-envs", "--no-feature-control",
              "--no-progress", "--oracle-into-card", "--out", "--quick", "--seed",
              "--select-benchmark", "--state-mask", "--timesteps"}
    assert before <= flags, sorted(before - flags)
    named = {"model_path": "--model", "out_dir": "--out"}
    for f in dataclasses.fields(PolicyTrainArgs):
        assert named.get(f.name, "--" + f.name.replace("_", "-")) in flags, f.name
    a = policy_args_from_namespace(p.parse_args(
        ["--no-feature-control", "--cross-fit-no-calibration", "--model", "m.onnx",
         "--out", "o", "--quick", "--learning-rate", "1e-3"]))
    assert (a.feature_control, a.cross_fit_calibration, a.model_path, a.out_dir, a.quick,
            a.learning_rate) == (False, False, "m.onnx", "o", True, 1e-3)
    d = policy_args_from_namespace(p.parse_args([]))
    assert d == PolicyTrainArgs()  # no flag: every field keeps its default
