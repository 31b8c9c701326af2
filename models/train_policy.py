"""Stage III: train the PPO window controller (paper Sec. III-C, III-E), cleanrl style.

`cuas train policy --seed N [--state-mask Q,D,C,X] [--no-feature-control] [--timesteps T]`

Reads top to bottom: the arguments (`PolicyTrainArgs`, the paper's
hyper-parameters in one place), the vectorised cached environment
(models.env.WindowEnv, rooftop-train, frozen localizer), stable-baselines3
PPO with the sigmoid-Gaussian actor-critic (models.policy_net), a callback
that records the learning curve, and the outputs of one run:

    OUT/model.zip        the SB3 model (actor + critic)
    OUT/curve.csv        timesteps, mean raw reward per step, mean E, mean W per rollout
    OUT/curve.png        the same, drawn
    OUT/run.json         arguments, wall times, final figures

Rollouts: `n_steps` = 2048 environment steps per update in total, collected
by `n_envs` environments in lock-step (2048 / n_envs each). Rewards are
normalised by VecNormalize(norm_obs=False, norm_reward=True) (the
observation is already in [0, 1]^4). Deterministic for a seed: PPO and torch
are seeded with 1000 seed, environment i with 1000 seed + i (so runs of
different seeds never share an episode stream), one torch thread.

The training cache is models.policy_cache (`PolicyTrainArgs.cache_spec()`);
choosing the seed, exporting the actor and writing its model card is
models.finalize_policy; the `cuas train policy` command is models.cli_train.

Cross-fitting (`--cross-fit CK,CK,CK`): a localizer scores much better on the
windows it was trained on than on new audio (the shipped one: 0.54 m at
W = 2 s on its rooftop-train cache, 2.7 m on rooftop-val), so a policy trained
on its in-sample outputs learns the in-sample trade-off (long windows look
cheap). With cross-fitting each training drone's flights are cached with a
localizer trained on the other drones only (rooftop-train-no-D), so the
environment shows the errors the frozen localizer makes on a drone type it
never heard, as on rooftop-test; the trained policy then runs with the shipped
localizer. Ground truth still enters only through the reward.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from tqdm import tqdm

from gcs_plugin.artifacts import LOCALIZER_ONNX
from gcs_plugin.loop.policy import parse_state_mask
from gcs_plugin.loop.tracker import Tracker
from models.env import WindowEnv
from models.policy_cache import (
    DEFAULT_DATA,
    DEFAULT_RUNS,
    CacheSpec,
    PolicyCache,
    get_or_build_cache,
)
from models.policy_net import SigmoidGaussianActorCriticPolicy
from models.privileged_critic import PrivilegedCriticPolicy, PrivilegedObs, critic_features

CRITICS = ("state", "privileged")
"""What the critic reads (PolicyTrainArgs.critic): the state (paper) or models.privileged_critic."""


@dataclass
class PolicyTrainArgs:
    """Every setting of one stage III run (written into run.json and the model card)."""

    seed: int = 0
    """run seed: PPO and torch get 1000 seed, environment i gets 1000 seed + i"""
    timesteps: int = 300_000
    """total environment steps"""
    learning_rate: float = 3e-4
    """Adam learning rate (paper)"""
    clip_range: float = 0.2
    """PPO clipping epsilon (paper)"""
    gamma: float = 0.99
    """discount (paper)"""
    gae_lambda: float = 0.95
    """GAE lambda (paper)"""
    ent_coef: float = 0.01
    """entropy coefficient (paper)"""
    vf_coef: float = 0.5
    """value-loss coefficient (paper)"""
    n_steps: int = 2048
    """environment steps per PPO update, summed over the n_envs environments (paper: 2048)"""
    n_envs: int = 8
    """environments stepped in lock-step (DummyVecEnv); each collects n_steps / n_envs"""
    batch_size: int = 64
    """minibatch size (paper)"""
    n_epochs: int = 10
    """epochs per update (paper)"""
    max_grad_norm: float = 0.5
    """gradient-norm clip (paper)"""
    norm_reward: bool = True
    """reward normalisation by a running return std (VecNormalize)"""
    log_std_init: float = 0.0
    """initial log sigma of the pre-sigmoid Gaussian"""
    entropy: str = "gaussian"
    """entropy in the bonus: gaussian (of the pre-sigmoid Gaussian; no pull towards a = 1/2)
    or sample (-log pi(a|s), the one-sample estimate, which pulls actions towards 1/2);
    models.policy_net docstring"""
    lambda_e: float = 1.0
    """reward weight of the error E_k, per m (paper)"""
    lambda_w: float = 0.2
    """reward weight of the normalised window W~_k (paper)"""
    lambda_xi: float = 0.1
    """reward weight of 1 - xi_k (paper)"""
    reward_error: str = "E"
    """the reward's error term: E (3D error, paper) or bearing_m (bearing error x true range,
    m: an array that feeds a site's fusion; models.env.step_error)"""
    critic: str = "state"
    """what the critic reads: state (the four cues, the paper's) or privileged (the cues plus
    the cached localizer errors of this and the following steps at every grid point, training
    only; models.privileged_critic)"""
    episode_steps: int = 200
    """steps per episode (20 s at 10 Hz), a contiguous stretch of one flight"""
    state_mask: str = "Q,D,C,X"
    """cues the agent sees (Q, D, C = C_clo, X = xi_bar); the others read mask_value"""
    mask_value: float = 0.0
    """constant fed for masked cues"""
    feature_control: bool = True
    """False: alpha is fixed to 1 (the 'w/o feature control' ablation)"""
    interpolation: str = "nearest"
    """how a continuous (W, alpha) reads the cache grid: nearest or linear"""
    torch_threads: int = 1
    """torch intra-op threads (the MLPs are tiny; more threads only add overhead)"""
    benchmark: str = "rooftop-train"
    """benchmark the environment runs over"""
    quick: bool = False
    """quick benchmark sessions (CI smoke runs)"""
    localizer: str = "onnx"
    """frozen localizer: onnx (models/artifacts/localizer.onnx), classical, or classical+refl
    (classical with range from the ground reflection of each session's meta.toml)"""
    cache_workers: int = 1
    """processes for a window-by-window cache build (sessions spread over them)"""
    site_arrays: str = ""
    """of a site benchmark, cache only these comma-separated array ids' sessions (empty: all)"""
    model_path: str = str(LOCALIZER_ONNX)
    """the localizer ONNX file (for localizer = onnx)"""
    grid_alpha: str = "0,0.5,1"
    """alphas of the cache grid (comma-separated); "1" for a localizer that ignores alpha"""
    localizer_checkpoint: str = ""
    """torch checkpoint of the ONNX localizer: the cache is then built batched in torch
    (models.policy_cache.build_cache_torch, checked against the ONNX file); empty: window by
    window"""
    cross_fit: str = ""
    """comma-separated localizer checkpoints, each trained on rooftop-train-no-D for one
    training drone D: the cache of drone D's flights is then built with the localizer that
    never heard D (cross-fitting; module docstring); empty: one localizer for all flights"""
    cross_fit_calibration: bool = True
    """apply the shipped localizer's range calibration to the cross-fit localizers' outputs
    (as its ONNX graph does); False reproduces caches built before that was done"""
    cache: str = ""
    """training cache .npz
    (default: runs/policy/cache_<benchmark>[_quick]_<localizer>[_crossfit[_nocal]].npz)"""
    out_dir: str = ""
    """run directory (default: runs/policy/seed<seed>)"""
    data_dir: str = str(DEFAULT_DATA)
    """where benchmark sessions are simulated / cached"""
    select_benchmark: str = "rooftop-val"
    """validation benchmark --finalize picks the seed on (rooftop-val, rooftop-val-levels,
    rooftop-val-types, ...; never a test benchmark)"""

    def per_env_steps(self) -> int:
        if self.n_envs < 1 or self.n_steps % self.n_envs:
            raise ValueError(f"n_steps={self.n_steps} must be a multiple of n_envs={self.n_envs}")
        return self.n_steps // self.n_envs

    def alphas(self) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in self.grid_alpha.split(","))
        except ValueError:
            raise ValueError(f"grid_alpha {self.grid_alpha!r} is not a comma-separated list "
                             f"of numbers") from None
        if not vals or any(not 0.0 <= v <= 1.0 for v in vals) or list(vals) != sorted(set(vals)):
            raise ValueError(f"grid_alpha {self.grid_alpha!r} must be increasing values in [0, 1]")
        return vals

    def cache_spec(self) -> CacheSpec:
        """The training cache these arguments name (models.policy_cache)."""
        return CacheSpec(benchmark=self.benchmark, quick=self.quick, localizer=self.localizer,
                         model_path=self.model_path, grid_alpha=self.alphas(),
                         localizer_checkpoint=self.localizer_checkpoint,
                         cross_fit=self.cross_fit,
                         cross_fit_calibration=self.cross_fit_calibration,
                         cache_workers=self.cache_workers, site_arrays=self.site_arrays,
                         data_dir=self.data_dir,
                         path=self.cache)

    def cache_path(self) -> Path:
        """The training cache file: `cache`, or
        runs/policy/cache_<benchmark>[_quick]_<localizer>[_crossfit[_nocal]].npz."""
        return self.cache_spec().cache_path()

    def run_dir(self) -> Path:
        return Path(self.out_dir) if self.out_dir else DEFAULT_RUNS / f"seed{self.seed}"



@dataclass
class Curve:
    """The learning curve: one row per PPO rollout (raw, unnormalised rewards)."""

    timesteps: list[int] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    E: list[float] = field(default_factory=list)
    W: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)

    def write_csv(self, path: Path) -> None:
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["timesteps", "reward_per_step", "E_m", "W_s", "wall_s"])
            for row in zip(self.timesteps, self.reward, self.E, self.W, self.wall_s, strict=True):
                w.writerow([row[0], f"{row[1]:.6f}", f"{row[2]:.6f}", f"{row[3]:.6f}",
                            f"{row[4]:.3f}"])

    @classmethod
    def read_csv(cls, path: Path) -> Curve:
        c = cls()
        with path.open() as fh:
            for r in csv.DictReader(fh):
                c.timesteps.append(int(r["timesteps"]))
                c.reward.append(float(r["reward_per_step"]))
                c.E.append(float(r["E_m"]))
                c.W.append(float(r["W_s"]))
                c.wall_s.append(float(r["wall_s"]))
        return c


def make_tracker_factory(step_rate_hz: float) -> Any:
    """() -> a fresh gcs_plugin.loop.tracker.Tracker with the paper's defaults at dt = 1 / rate."""
    dt = 1.0 / step_rate_hz

    def factory() -> Any:
        return Tracker(dt=dt)

    return factory


def make_env(cache: PolicyCache, args: PolicyTrainArgs, tracker_factory: Any,
             episode_steps: int | None = None) -> Any:
    """The WindowEnv of args (state mask, feature control, interpolation, reward weights)
    over cache; episode_steps defaults to args.episode_steps."""
    return WindowEnv(cache, tracker_factory,
                     episode_steps=args.episode_steps if episode_steps is None else episode_steps,
                     state_mask=parse_state_mask(args.state_mask), mask_value=args.mask_value,
                     feature_control=args.feature_control, interpolation=args.interpolation,
                     lambdas=(args.lambda_e, args.lambda_w, args.lambda_xi),
                     reward_error=args.reward_error)


def make_vec_env(cache: PolicyCache, args: PolicyTrainArgs, tracker_factory: Any) -> Any:
    """The n_envs cached WindowEnvs in a DummyVecEnv under VecNormalize (reward only); with
    args.critic == "privileged" each under models.privileged_critic.PrivilegedObs."""
    feats = None
    if args.critic == "privileged":

        feats = critic_features(cache, args.gamma, args.reward_error)
    elif args.critic not in CRITICS:
        raise ValueError(f"critic must be one of {CRITICS}, got {args.critic!r}")

    def make(i: int) -> Any:
        def thunk() -> Any:
            env = make_env(cache, args, tracker_factory)
            if feats is not None:
                env = PrivilegedObs(env, feats)
            env.reset(seed=args.seed * 1000 + i)
            env.action_space.seed(args.seed * 1000 + i)
            return env
        return thunk

    venv = DummyVecEnv([make(i) for i in range(args.n_envs)])
    venv.seed(args.seed * 1000)
    return VecNormalize(venv, norm_obs=False, norm_reward=args.norm_reward, gamma=args.gamma)


def _curve_callback(curve: Curve, t0: float, progress: bool, total: int) -> Any:

    class CurveCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self._r: list[float] = []
            self._e: list[float] = []
            self._w: list[float] = []
            self._bar = tqdm(total=total, desc="ppo", unit="step", disable=not progress,
                             file=sys.stderr)

        def _on_step(self) -> bool:
            env = self.training_env
            raw = env.get_original_reward() if hasattr(env, "get_original_reward") \
                else self.locals["rewards"]
            self._r.extend(float(v) for v in np.asarray(raw).reshape(-1))
            for info in self.locals["infos"]:
                self._e.append(float(info.get("E", np.nan)))
                self._w.append(float(info.get("W", np.nan)))
            self._bar.update(int(env.num_envs))
            return True

        def _on_rollout_end(self) -> None:
            curve.timesteps.append(int(self.num_timesteps))
            curve.reward.append(float(np.mean(self._r)))
            curve.E.append(float(np.nanmean(self._e)))
            curve.W.append(float(np.nanmean(self._w)))
            curve.wall_s.append(time.perf_counter() - t0)
            self._bar.set_postfix(r=f"{curve.reward[-1]:.3f}", E=f"{curve.E[-1]:.2f}",
                                  W=f"{curve.W[-1]:.2f}")
            self._r, self._e, self._w = [], [], []

        def _on_training_end(self) -> None:
            self._bar.close()

    return CurveCallback()


@dataclass(frozen=True)
class TrainResult:
    """One trained policy: the SB3 model, its learning curve and the training wall time (s)."""

    model: Any
    curve: Curve
    wall_s: float


def train(args: PolicyTrainArgs, cache: PolicyCache, tracker_factory: Any | None = None,
          progress: bool = True) -> TrainResult:
    """Train PPO on the cached environment. Deterministic for `args.seed`."""
    if args.timesteps < 1:
        raise ValueError(f"timesteps must be >= 1, got {args.timesteps}")
    torch.set_num_threads(args.torch_threads)
    set_random_seed(args.seed)
    tf = tracker_factory or make_tracker_factory(cache.step_rate_hz)
    venv = make_vec_env(cache, args, tf)
    policy_class = (PrivilegedCriticPolicy if args.critic == "privileged"
                    else SigmoidGaussianActorCriticPolicy)
    model = PPO(
        policy_class, venv,
        learning_rate=args.learning_rate, n_steps=args.per_env_steps(),
        batch_size=args.batch_size, n_epochs=args.n_epochs, gamma=args.gamma,
        gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef,
        vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm,
        # Adam as SB3 sets it up (eps 1e-5), with the multi-tensor ("foreach") update:
        # the same arithmetic, ~1.5x faster for these tiny MLPs on CPU
        policy_kwargs={"log_std_init": args.log_std_init, "entropy_mode": args.entropy,
                       "optimizer_kwargs": {"eps": 1e-5, "foreach": True}},
        # SB3 seeds env i with (seed + i): spread the seeds so that two runs never share
        # an environment stream (seed 0 -> envs 0..7, seed 1 -> envs 1000..1007)
        seed=args.seed * 1000, device="cpu",
        verbose=0,
    )
    curve = Curve()
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.timesteps,
                callback=_curve_callback(curve, t0, progress, args.timesteps))
    return TrainResult(model=model, curve=curve, wall_s=time.perf_counter() - t0)


def plot_curve(curves: list[Curve], path: Path, title: str) -> Path:
    """Learning curve PNG: mean reward per step vs timesteps; several curves give mean +- 3 std."""
    # function-local (start-up time): matplotlib.pyplot costs ~0.8 s to import on the 2-core
    # dev machine (`python -c "import time; ...; import matplotlib.pyplot"`), and only the
    # learning-curve plot needs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(len(c.timesteps) for c in curves)
    x = np.asarray(curves[0].timesteps[:n])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, key, label in zip(axes, ("reward", "E", "W"),
                              ("mean reward per step", "E (m)", "mean W (s)"), strict=True):
        ys = np.array([getattr(c, key)[:n] for c in curves])
        m = ys.mean(axis=0)
        ax.plot(x, m, color="C0", label=f"mean of {len(curves)}" if len(curves) > 1 else "run")
        if len(curves) > 1:
            s = ys.std(axis=0)
            ax.fill_between(x, m - 3 * s, m + 3 * s, color="C0", alpha=0.25, label="+- 3 std")
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path




def run_one(args: PolicyTrainArgs, progress: bool = True) -> Path:
    """Train one seed and write its run directory; returns the directory."""
    out = args.run_dir()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cache = get_or_build_cache(args.cache_spec(), progress)
    t_cache = time.perf_counter() - t0
    res = train(args, cache, progress=progress)
    res.model.save(out / "model.zip")
    res.curve.write_csv(out / "curve.csv")
    plot_curve([res.curve], out / "curve.png", f"PPO seed {args.seed}")
    run_info = {
        "args": asdict(args),
        "cache": str(args.cache_path()),
        "cache_meta": cache.meta,
        "cache_load_or_build_s": t_cache,
        "train_wall_s": res.wall_s,
        "final_reward_per_step": res.curve.reward[-1] if res.curve.reward else None,
        "final_E_m": res.curve.E[-1] if res.curve.E else None,
        "final_W_s": res.curve.W[-1] if res.curve.W else None,
    }
    (out / "run.json").write_text(json.dumps(run_info, indent=2) + "\n")
    return out
