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

`--finalize RUN_DIR...` picks the run best on `--select-benchmark` (default rooftop-val;
only validation sets are accepted; exact windows,
through gcs_plugin.loop.pipeline), exports its actor to models/artifacts/actor.onnx
and writes the model card actor.json with the rooftop-test / carpark-test
figures of the adaptive policy and the baselines. `--baselines` writes
grid.json and imitation.onnx (models.imitation) from the training cache.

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

import argparse
import csv
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_RUNS = REPO / "runs" / "policy"
DEFAULT_DATA = REPO / "data_cache"
DEFAULT_LOCALIZER = REPO / "models" / "artifacts" / "localizer.onnx"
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
    or sample (-log pi(a|s), the one-sample estimate; runs before 2026-12-16, late);
    models.policy_net docstring"""
    lambda_e: float = 1.0
    """reward weight of the error E_k, per m (paper)"""
    lambda_w: float = 0.2
    """reward weight of the normalised window W~_k (paper)"""
    lambda_xi: float = 0.1
    """reward weight of 1 - xi_k (paper)"""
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
    model_path: str = str(DEFAULT_LOCALIZER)
    """the localizer ONNX file (for localizer = onnx)"""
    grid_alpha: str = "0,0.5,1"
    """alphas of the cache grid (comma-separated); "1" for a localizer that ignores alpha"""
    localizer_checkpoint: str = ""
    """torch checkpoint of the ONNX localizer: the cache is then built batched in torch
    (models.env.build_cache_torch, checked against the ONNX file); empty: window by window"""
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

    def cache_path(self) -> Path:
        if self.cache:
            return Path(self.cache)
        q = "_quick" if self.quick else ""
        x = ("_crossfit" + ("" if self.cross_fit_calibration else "_nocal")
             if self.cross_fit else "")
        return DEFAULT_RUNS / f"cache_{self.benchmark}{q}_{self.localizer}{x}.npz"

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
    from gcs_plugin.loop.tracker import Tracker

    dt = 1.0 / step_rate_hz

    def factory() -> Any:
        return Tracker(dt=dt)

    return factory


def make_env(cache: Any, args: PolicyTrainArgs, tracker_factory: Any,
             episode_steps: int | None = None) -> Any:
    """The WindowEnv of args (state mask, feature control, interpolation, reward weights)
    over cache; episode_steps defaults to args.episode_steps."""
    from models.env import WindowEnv, parse_state_mask

    return WindowEnv(cache, tracker_factory,
                     episode_steps=args.episode_steps if episode_steps is None else episode_steps,
                     state_mask=parse_state_mask(args.state_mask), mask_value=args.mask_value,
                     feature_control=args.feature_control, interpolation=args.interpolation,
                     lambdas=(args.lambda_e, args.lambda_w, args.lambda_xi))


def make_vec_env(cache: Any, args: PolicyTrainArgs, tracker_factory: Any) -> Any:
    """The n_envs cached WindowEnvs in a DummyVecEnv under VecNormalize (reward only); with
    args.critic == "privileged" each under models.privileged_critic.PrivilegedObs."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    feats = None
    if args.critic == "privileged":
        from models.privileged_critic import critic_features

        feats = critic_features(cache, args.gamma)
    elif args.critic not in CRITICS:
        raise ValueError(f"critic must be one of {CRITICS}, got {args.critic!r}")

    def make(i: int) -> Any:
        def thunk() -> Any:
            env = make_env(cache, args, tracker_factory)
            if feats is not None:
                from models.privileged_critic import PrivilegedObs

                env = PrivilegedObs(env, feats)
            env.reset(seed=args.seed * 1000 + i)
            env.action_space.seed(args.seed * 1000 + i)
            return env
        return thunk

    venv = DummyVecEnv([make(i) for i in range(args.n_envs)])
    venv.seed(args.seed * 1000)
    return VecNormalize(venv, norm_obs=False, norm_reward=args.norm_reward, gamma=args.gamma)


def _curve_callback(curve: Curve, t0: float, progress: bool, total: int) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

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


def train(args: PolicyTrainArgs, cache: Any, tracker_factory: Any | None = None,
          progress: bool = True) -> TrainResult:
    """Train PPO on the cached environment. Deterministic for `args.seed`."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    from models.policy_net import SigmoidGaussianActorCriticPolicy
    from models.privileged_critic import PrivilegedCriticPolicy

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


def localizer_factory(args: PolicyTrainArgs) -> Any:
    """session -> the frozen localizer named by args (acoustic.registry.make_localizer)."""
    return make_localizer_factory(args.localizer, args.model_path)


def make_localizer_factory(name: str, model_path: str | Path | None = None) -> Any:
    """session -> localizer `name` ("onnx": model_path; "classical": the session's full scale;
    "classical+refl": also range from the ground reflection, the plane and temperature of the
    session's meta.toml)."""
    from gcs_plugin.acoustic.reflection_ranging import site_from_scene
    from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER, make_localizer

    def factory(session: Any) -> Any:
        if name == REFLECTION_LOCALIZER:
            site = site_from_scene(session.scene)
            if site is None:
                raise ValueError(f"session {session.geometry.array_id!r} records no "
                                 f"reflecting plane: cannot use {REFLECTION_LOCALIZER}")
            return make_localizer(REFLECTION_LOCALIZER, session.geometry,
                                  full_scale_pa=session.full_scale_pa, reflector=site)
        if name == "onnx":
            if model_path is None or not Path(model_path).is_file():
                raise FileNotFoundError(f"localizer model {model_path} does not exist")
            return make_localizer("onnx", session.geometry, model_path=str(model_path))
        if name == "classical":
            return make_localizer("classical", session.geometry,
                                  full_scale_pa=session.full_scale_pa)
        raise ValueError(f"unknown localizer {name!r} (choose from onnx, classical, "
                         f"{REFLECTION_LOCALIZER})")

    return factory


def extractor_factory(session: Any) -> Any:
    """session -> the AcousticStateExtractor of its array, with its defaults."""
    from gcs_plugin.acoustic.aacs import AcousticStateExtractor

    return AcousticStateExtractor(session.geometry.mic_positions, session.geometry.fs)


def benchmark_sessions(name: str, data_dir: str | Path, quick: bool) -> list[Path]:
    """Session directories of a benchmark (simulated on first use)."""
    from sim_harness.world.benchmarks import materialize_benchmark

    return list(materialize_benchmark(name, Path(data_dir), quick=quick))


def get_or_build_cache(args: PolicyTrainArgs, progress: bool = True) -> Any:
    """Load the training cache, building it first if it does not exist."""
    from models.env import load_cache, save_cache

    path = args.cache_path()
    if path.is_file():
        return load_cache(path)
    cache = build_benchmark_cache(args, args.benchmark, progress)
    tmp = path.with_name(path.stem + f".tmp{os.getpid()}.npz")
    save_cache(cache, tmp)
    tmp.replace(path)
    return cache


def build_benchmark_cache(args: PolicyTrainArgs, benchmark: str, progress: bool = True) -> Any:
    """The cache of a benchmark with the localizer of args (batched torch when a checkpoint
    of the ONNX localizer is given, else window by window through gcs_plugin)."""
    from models.env import build_cache, build_cache_torch

    if args.cross_fit:
        return build_cross_fit_cache(args, benchmark, progress)
    sessions = benchmark_sessions(benchmark, args.data_dir, args.quick)
    meta = {"benchmark": benchmark, "quick": args.quick, "localizer": args.localizer,
            "model_path": args.model_path if args.localizer == "onnx" else ""}
    ga = args.alphas()
    if args.localizer == "onnx" and args.localizer_checkpoint:
        onnx = args.model_path if Path(args.model_path).is_file() else None
        return build_cache_torch(sessions, args.localizer_checkpoint, extractor_factory,
                                 grid_alpha=ga, onnx_path=onnx, progress=progress, meta=meta,
                                 range_calibration=_range_calibration_of(onnx))
    if args.cache_workers > 1:
        return build_cache_parallel(sessions, args, ga, meta, progress)
    return build_cache(sessions, localizer_factory(args), extractor_factory, grid_alpha=ga,
                       progress=progress, meta=meta)


def _flight_cache_job(job: tuple[str, str, str, tuple[float, ...]]) -> Any:
    """One session's FlightCache (a process-pool job of `build_cache_parallel`)."""
    from adapters.session import read_session
    from models.env import GRID_W, build_flight_cache

    d, name, model_path, ga = job
    s = read_session(d)
    return build_flight_cache(s, Path(d).name, make_localizer_factory(name, model_path)(s),
                              extractor_factory(s), GRID_W, ga)


def build_cache_parallel(sessions: list[Path], args: PolicyTrainArgs, grid_alpha: Any,
                         meta: dict[str, Any], progress: bool = True) -> Any:
    """`models.env.build_cache` with the sessions spread over `args.cache_workers`
    processes (same flights, same order, same arrays)."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from models.env import GRID_W, PolicyCache

    t0 = time.perf_counter()
    jobs = [(str(d), args.localizer, args.model_path, tuple(float(a) for a in grid_alpha))
            for d in sessions]
    with ProcessPoolExecutor(max_workers=args.cache_workers) as ex:
        flights = list(tqdm(ex.map(_flight_cache_job, jobs), total=len(jobs),
                            desc="policy cache", disable=not progress))
    m = dict(meta)
    m.update(build_wall_s=time.perf_counter() - t0, sessions=[str(d) for d in sessions],
             steps=int(sum(f.n_steps for f in flights)), workers=args.cache_workers)
    return PolicyCache(flights=tuple(flights), grid_W=np.asarray(GRID_W, float),
                       grid_alpha=np.asarray(grid_alpha, float), step_rate_hz=10.0, meta=m)


def cross_fit_folds(checkpoints: str) -> dict[str, str]:
    """`--cross-fit CK1,CK2,...` -> {held-out drone: checkpoint}: the one rooftop-train drone
    missing from each checkpoint's training benchmark (e.g. rooftop-train-no-D).

    Raises:
        ValueError: a checkpoint is missing, its training benchmark does not leave out exactly
            one rooftop-train drone (or adds others), or two checkpoints hold out the same drone.
    """
    import torch

    from sim_harness.world.benchmarks import get_benchmark, session_name

    base = get_benchmark("rooftop-train")
    drones = {c.drone for c in base}
    base_names = {session_name(c) for c in base}
    folds: dict[str, str] = {}
    for ck in (c.strip() for c in checkpoints.split(",") if c.strip()):
        if not Path(ck).is_file():
            raise ValueError(f"cross-fit checkpoint {ck} does not exist")
        bench = str(torch.load(ck, map_location="cpu", weights_only=False).get("args", {}).get(
            "train_benchmark", ""))
        cfgs = get_benchmark(bench)
        left_out = sorted(drones - {c.drone for c in cfgs})
        if len(left_out) != 1 or not {session_name(c) for c in cfgs} <= base_names:
            raise ValueError(f"cross-fit checkpoint {ck} was trained on {bench!r}, which is not "
                             f"rooftop-train without exactly one drone (left out: {left_out})")
        drone = left_out[0]
        if drone in folds:
            raise ValueError(f"two cross-fit checkpoints hold out {drone}: {folds[drone]}, {ck}")
        folds[drone] = ck
    if not folds:
        raise ValueError(f"--cross-fit {checkpoints!r} names no checkpoint")
    return folds


def _range_calibration_of(onnx_path: str | None) -> Any:
    """The range calibration in the card of an ONNX localizer (None if none or no file)."""
    if onnx_path is None:
        return None
    from gcs_plugin.acoustic.onnx_localizer import read_card
    from gcs_plugin.acoustic.range_calibration import RangeCalibration

    rc = read_card(onnx_path).get("range_calibration")
    return None if rc is None else RangeCalibration.from_json_dict(rc)


CROSS_FIT_BENCHMARKS = ("rooftop-train", "rooftop-train-levels")
"""Benchmarks a cross-fitted cache can be built on: rooftop-train, and the same training
spans heard at source levels -8..+8 dB (a drone louder or quieter than any the localizer
was trained on, as an unknown type is)."""


def build_cross_fit_cache(args: PolicyTrainArgs, benchmark: str, progress: bool = True) -> Any:
    """The cache of `benchmark` (one of CROSS_FIT_BENCHMARKS) with each flight's localizer
    outputs from the fold localizer that never heard its drone (batched torch,
    models.env.build_cache_torch), with the range calibration of the shipped localizer's
    card (args.model_path) applied as the ONNX graph applies it.

    Raises:
        ValueError: a flight's drone has no fold, or the benchmark is not one of
            CROSS_FIT_BENCHMARKS.
    """
    from models.env import PolicyCache, build_cache_torch
    from sim_harness.world.benchmarks import get_benchmark, session_name

    if benchmark not in CROSS_FIT_BENCHMARKS or args.quick:
        raise ValueError(f"cross-fitting is defined for the full training benchmarks "
                         f"{', '.join(CROSS_FIT_BENCHMARKS)}, not {benchmark!r} "
                         f"(quick={args.quick})")
    folds = cross_fit_folds(args.cross_fit)
    cfgs = get_benchmark(benchmark)
    missing = sorted({c.drone for c in cfgs} - set(folds))
    if missing:
        raise ValueError(f"no cross-fit checkpoint holds out {missing} (got {sorted(folds)})")
    sessions = {p.name: p for p in benchmark_sessions(benchmark, args.data_dir, False)}
    # the shipped ONNX localizer appends its range calibration to the network's output:
    # the fold localizers' outputs get the same one, so that the cache holds what the
    # deployed pipeline would compute from such a network
    calibration = _range_calibration_of(
        args.model_path if args.cross_fit_calibration and Path(args.model_path).is_file()
        else None)
    parts: dict[str, Any] = {}
    for drone, ck in folds.items():
        dirs = [sessions[session_name(c)] for c in cfgs if c.drone == drone]
        parts[drone] = build_cache_torch(dirs, ck, extractor_factory, grid_alpha=args.alphas(),
                                         onnx_path=None, progress=progress,
                                         meta={"benchmark": benchmark, "drone": drone},
                                         range_calibration=calibration)
    by_name = {f.name: f for part in parts.values() for f in part.flights}
    first = next(iter(parts.values()))
    for drone, part in parts.items():
        if not (np.array_equal(part.grid_W, first.grid_W)
                and np.array_equal(part.grid_alpha, first.grid_alpha)):
            raise ValueError(f"cross-fit fold {drone} was cached on another grid")
    flights = tuple(by_name[session_name(c)] for c in cfgs)
    meta = {"benchmark": benchmark, "quick": False, "localizer": args.localizer,
            "model_path": "", "cross_fit": folds,
            "range_calibration": None if calibration is None else calibration.to_json_dict(),
            "range_calibration_from": args.model_path if calibration is not None else "",
            "sessions": [str(sessions[session_name(c)]) for c in cfgs],
            "steps": int(sum(f.n_steps for f in flights)),
            "build_wall_s": float(sum(p.meta.get("build_wall_s", 0.0) for p in parts.values())),
            "folds": {d: p.meta for d, p in parts.items()}}
    return PolicyCache(flights=flights, grid_W=first.grid_W, grid_alpha=first.grid_alpha,
                       step_rate_hz=first.step_rate_hz, meta=meta)


def run_one(args: PolicyTrainArgs, progress: bool = True) -> Path:
    """Train one seed and write its run directory; returns the directory."""
    out = args.run_dir()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cache = get_or_build_cache(args, progress)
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


# -- evaluation with exact windows, selection, export, model card -----------------------

def export_run_actor(run_dir: Path) -> tuple[Path, float]:
    """Export the deterministic actor of a run to RUN/actor.onnx (+ its small card with the
    state mask, so OnnxActorPolicy feeds the masked cues as in training). (path, parity)."""
    from stable_baselines3 import PPO

    from models.env import parse_state_mask
    from models.policy_net import export_actor, write_card

    info = json.loads((run_dir / "run.json").read_text())
    model = PPO.load(run_dir / "model.zip", device="cpu")
    exp = export_actor(model.policy, run_dir / "actor.onnx")  # type: ignore[arg-type]
    a = info["args"]
    write_card(run_dir / "actor.json", {
        "state_mask": list(parse_state_mask(a["state_mask"])), "mask_value": a["mask_value"],
        "feature_control": a["feature_control"]})
    return exp.path, exp.max_abs_diff


def ablation_tag(state_mask: list[bool], feature_control: bool) -> str:
    """File tag of an ablation actor: the hidden cues and/or 'nofc', e.g. 'noQ', 'noX_nofc'."""
    hidden = "".join(n for n, keep in zip("QDCX", state_mask, strict=True) if not keep)
    parts = ([f"no{hidden}"] if hidden else []) + ([] if feature_control else ["nofc"])
    if not parts:
        raise ValueError("not an ablation: every cue is seen and alpha is controlled")
    return "_".join(parts)


def export_ablation(run_dir: Path, artifacts: Path) -> Path:
    """Export one ablation run (a --state-mask or --no-feature-control policy) as
    artifacts/actor_<tag>.onnx with its card; `cuas eval` then adds it to Table IV.

    Raises:
        ValueError: the run sees every cue with feature control (use --finalize for that).
    """
    import shutil

    from models.policy_net import write_card

    info = json.loads((run_dir / "run.json").read_text())
    a = info["args"]
    mask = _mask_list(a)
    tag = ablation_tag(mask, bool(a["feature_control"]))
    path, parity = export_run_actor(run_dir)
    out = artifacts / f"actor_{tag}.onnx"
    shutil.copyfile(path, out)
    write_card(out.with_suffix(".json"), {
        "name": f"ppo-actor-{tag}", "file": out.name,
        "what": "state / feature-control ablation of the PPO actor (paper Table IV): the "
                "hidden cues are fed mask_value, as in training; not the shipped policy",
        "state_mask": mask, "mask_value": a["mask_value"],
        "feature_control": a["feature_control"], "seed": a["seed"],
        "critic": a.get("critic", "state"),
        "timesteps": a["timesteps"], "train_wall_s": info.get("train_wall_s"),
        "final_reward_per_step": info.get("final_reward_per_step"),
        "final_E_m": info.get("final_E_m"), "final_W_s": info.get("final_W_s"),
        "onnx_parity_max_abs": parity, "training_cache": info.get("cache"),
        "run_dir": str(run_dir), "code_commit": _git_commit(),
    })
    return out


def evaluate_policy(benchmark: str, policy_spec: str, args: PolicyTrainArgs,
                    out_root: Path, alpha: float = 1.0, progress: bool = False) -> dict[str, Any]:
    """`cuas replay` (exact windows, gcs_plugin.loop.pipeline) of a policy over a benchmark.

    Returns Table I over all its steps with the drone present (sim_harness.eval.metrics),
    the mean reward r_k of the paper, the mean / std of the W used (W, shrunk at the
    stream edges) and of the W the policy chose (W_policy), and the mean alpha.
    """
    from models.env import LAMBDA_E, LAMBDA_W, LAMBDA_XI
    from sim_harness.eval.metrics import compute_metrics
    from sim_harness.eval.replay import replay_session

    est, truth, W, L_i, valid, xi, al, Wp = [], [], [], [], [], [], [], []
    for d in benchmark_sessions(benchmark, args.data_dir, args.quick):
        res = replay_session(d, policy_spec=policy_spec, alpha=alpha,
                             localizer_name=args.localizer,
                             model_path=args.model_path if args.localizer == "onnx" else None,
                             out_dir=out_root / benchmark / policy_spec.replace(":", "_").replace(
                                 "/", "_")[-60:] / d.name, sinks=[], progress=progress)
        if res.truth is None or res.present is None:
            raise ValueError(f"benchmark session {d} has no truth")
        est.append(res.estimates)
        truth.append(res.truth)
        valid.append(res.present)
        W.append([st.estimate.W for st in res.steps])
        L_i.append([st.estimate.L_i for st in res.steps])
        xi.append([st.track.xi for st in res.steps])
        al.append([st.estimate.alpha for st in res.steps])
        Wp.append([st.action.W for st in res.steps])
    e, t = np.concatenate(est), np.concatenate(truth)
    w, li, v = np.concatenate(W), np.concatenate(L_i), np.concatenate(valid)
    x = np.nan_to_num(np.concatenate(xi), nan=0.0)
    m = compute_metrics(e, t, w, li, v)
    ok = v & np.all(np.isfinite(e), axis=1)
    err = np.linalg.norm(e[ok] - t[ok], axis=1)
    reward = -LAMBDA_E * err - LAMBDA_W * (w[ok] - 0.1) / 1.9 - LAMBDA_XI * (1 - x[ok])
    return {"policy": policy_spec, "benchmark": benchmark, "metrics": m.as_dict(),
            "reward": float(reward.mean()), "W_mean": float(w[v].mean()),
            "W_std": float(w[v].std()), "alpha_mean": float(np.concatenate(al)[v].mean()),
            "W_policy_mean": float(np.concatenate(Wp)[v].mean()),
            "W_policy_std": float(np.concatenate(Wp)[v].std()),
            "steps_total": int(v.size), "steps_present": int(v.sum())}


def training_cache_rollouts(cache: Any, actor_path: Path, args: PolicyTrainArgs,
                            grid_path: Path | None = None) -> dict[str, Any]:
    """Did PPO learn? Deterministic passes over every present stretch of the training cache
    (models.env.rollout, the reward PPO maximised): the actor, the constant action
    (0.5, 0.5) an untrained actor outputs (sigmoid(0)), and the grid search's best fixed
    action (if grid_path exists). Returns {name: Rollout.summary()} plus
    "actor_beats_constants": whether the actor's mean reward is above every constant's.
    """
    from gcs_plugin.loop.policies import OnnxActorPolicy
    from models.env import rollout
    from models.imitation import LONG_EPISODE, unit_of

    env = make_env(cache, args, make_tracker_factory(cache.step_rate_hz), LONG_EPISODE)
    actor = OnnxActorPolicy(actor_path)
    out: dict[str, Any] = {"actor": rollout(env, lambda o, f, k: actor.unit_action(o[None])[0]
                                            ).summary()}
    consts = {"constant (0.5, 0.5) (untrained actor)": np.array([0.5, 0.5])}
    if grid_path is not None and grid_path.is_file():
        best = json.loads(grid_path.read_text())["best"]
        consts[f"grid best (W {best['W']:g} s, alpha {best['alpha']:g})"] = unit_of(
            float(best["W"]), float(best["alpha"]))
    for name, act in consts.items():

        def constant(o: np.ndarray, f: Any, k: int, a: np.ndarray = act) -> np.ndarray:
            return a

        out[name] = rollout(env, constant).summary()
    out["actor_beats_constants"] = bool(all(out["actor"]["reward"] > out[n]["reward"]
                                            for n in consts))
    return out


def oracle_from_cache(cache: Any) -> dict[str, Any]:
    """Oracle figures from a cache (its grid = the oracle's candidates): per present step the
    minimum-error candidate. Equals OraclePolicy through the pipeline except at the stream
    edges (which a cache does not contain)."""
    E, W = [], []
    for f in cache.flights:
        err = np.linalg.norm(f.p.astype(np.float64) - f.truth[:, None, None, :], axis=-1)
        flat = err.reshape(f.n_steps, -1)
        best = flat.argmin(axis=1)
        pres = f.present.astype(bool)
        E.append(flat[np.arange(f.n_steps), best][pres])
        W.append(cache.grid_W[best // len(cache.grid_alpha)][pres])
    e, w = np.concatenate(E), np.concatenate(W)
    return {"E": float(e.mean()), "W_mean": float(w.mean()), "Lt_window_part": float(w.mean() / 2),
            "steps": int(e.size)}


def aggregate_curves(curves: list[Curve]) -> dict[str, Any]:
    """Mean and std over runs per rollout (truncated to the shortest run)."""
    n = min(len(c.timesteps) for c in curves)
    out: dict[str, Any] = {"timesteps": curves[0].timesteps[:n], "runs": len(curves)}
    for key in ("reward", "E", "W"):
        ys = np.array([getattr(c, key)[:n] for c in curves])
        out[f"{key}_mean"] = np.round(ys.mean(axis=0), 5).tolist()
        out[f"{key}_std"] = np.round(ys.std(axis=0), 5).tolist()
    return out


def _git_commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def finalize(run_dirs: list[Path], artifacts: Path, args: PolicyTrainArgs,
             progress: bool = True, eval_root: Path | None = None,
             workers: int = 2) -> dict[str, Any]:
    """Select the run best on validation, ship its actor, evaluate, write actor.json.

    Selection: highest mean reward r_k on args.select_benchmark (default rooftop-val) with
    exact windows (`cuas replay`).
    Self-check: the shipped actor's deterministic reward over its own training cache
    against constant actions (`training_cache_rollouts`; a warning if it is no better).
    The replays of the test policies run in `workers` processes.
    Figures on rooftop-test: adaptive, FixedPolicy at the adaptive mean window (rounded to
    10 ms, alpha 1), grid, heuristic, imitation (when their artifacts exist), and the oracle
    (from a rooftop-test cache, see `oracle_from_cache`); carpark-test: adaptive.
    """
    artifacts = Path(artifacts).resolve()
    import shutil

    from models.policy_net import write_card

    if not run_dirs:
        raise ValueError("--finalize needs at least one run directory")
    sel = args.select_benchmark
    if not sel.startswith("rooftop-val"):
        raise ValueError(f"--select-benchmark {sel!r} is not a validation benchmark "
                         f"(rooftop-val...): a test benchmark never chooses")
    for r in run_dirs:
        if not (r / "model.zip").is_file():
            raise FileNotFoundError(f"{r / 'model.zip'} does not exist (train that seed first)")
    out_root = eval_root or DEFAULT_RUNS / "eval"
    t0 = time.perf_counter()
    from models.env import load_cache, verify_cache

    train_cache_path = Path(json.loads((run_dirs[0] / "run.json").read_text())["cache"])
    train_cache = load_cache(train_cache_path)
    cross_fit = train_cache.meta.get("cross_fit")
    cache_check_m = verify_cache(train_cache, localizer_factory(args))
    print(f"[finalize] training cache vs the shipped localizer (exact windows): max "
          f"{cache_check_m:.2e} m", file=sys.stderr)
    if cross_fit:
        print(f"[finalize] the training cache is cross-fitted ({cross_fit}): it differs from "
              f"the shipped localizer by design", file=sys.stderr)
    elif not cache_check_m < 1e-2:  # trained against another localizer: say so in the card
        print(f"[finalize] WARNING: training cache {train_cache_path} differs from the "
              f"localizer {args.model_path} by {cache_check_m:.3g} m: the policy was trained "
              f"with another localizer than the one it is evaluated with", file=sys.stderr)
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=max(1, workers))
    exported = [export_run_actor(r) for r in run_dirs]
    vals = [pool.submit(evaluate_policy, sel, f"adaptive:{path}", args,
                        out_root / r.name, 1.0, False)
            for r, (path, _) in zip(run_dirs, exported, strict=True)]
    runs = []
    for r, (path, parity), fut in zip(run_dirs, exported, vals, strict=True):
        val = fut.result()
        info = json.loads((r / "run.json").read_text())
        runs.append({"run": str(r), "seed": info["args"]["seed"], "onnx": str(path),
                     "parity": parity, "val": val, "train_wall_s": info["train_wall_s"],
                     "cache_s": info["cache_load_or_build_s"], "args": info["args"]})
        print(f"[finalize] {r.name}: val reward {val['reward']:.4f}, E "
              f"{val['metrics']['E']:.3f} m, W {val['W_mean']:.3f} s", file=sys.stderr)
    best = max(runs, key=lambda x: x["val"]["reward"])
    artifacts.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(best["onnx"], artifacts / "actor.onnx")
    best_args = best["args"]
    curves = [Curve.read_csv(Path(x["run"]) / "curve.csv") for x in runs]
    img = (REPO / "docs" / "img" / "ppo_learning_curve.png"
           if artifacts == (REPO / "models" / "artifacts").resolve()
           else artifacts / "ppo_learning_curve.png")  # another artifacts dir: keep docs/ as is
    bench = train_cache.meta.get("benchmark", "rooftop-train")
    plot_curve(curves, img, f"PPO on {bench}, {len(curves)} seeds (mean +- 3 std)")

    def ev_many(jobs: list[tuple[str, str, float]]) -> list[dict[str, Any]]:
        """evaluate_policy of (benchmark, spec, alpha) jobs, `workers` at a time."""
        futs = [pool.submit(evaluate_policy, b, sp, args, out_root / "final", al, False)
                for b, sp, al in jobs]
        out = []
        for (b, sp, _), fut in zip(jobs, futs, strict=True):
            res = fut.result()
            m = res["metrics"]
            print(f"[finalize] {b} {sp}: E {m['E']:.3f} m, Lt {m['Lt']:.3f} s, "
                  f"W chosen {res['W_policy_mean']:.3f} +- {res['W_policy_std']:.3f} s, "
                  f"alpha {res['alpha_mean']:.2f}", file=sys.stderr)
            out.append(res)
        return out

    actor = str(artifacts / "actor.onnx")
    # the shipped actor needs the card's mask fields at run time: write them first
    card: dict[str, Any] = {
        "model": "PPO actor (paper Sec. III-C): 2 x 64 ReLU MLP, sigmoid-bounded diagonal "
                 "Gaussian; exported: the deterministic action sigmoid(mu)",
        "inputs": {"state": "float32 [B, 4] = [Q, D, C_clo, xi_bar_{k-1}] in [0, 1]"},
        "outputs": {"action": "float32 [B, 2] = [a_W, a_feat] in [0, 1]; "
                              "W = W_min + a_W (W_max - W_min), alpha = a_feat"},
        "W_min": 0.1, "W_max": 2.0,
        "state_mask": _mask_list(best_args), "mask_value": best_args["mask_value"],
        "feature_control": best_args["feature_control"],
    }
    write_card(artifacts / "actor.json", card)
    train_rollouts = training_cache_rollouts(train_cache, artifacts / "actor.onnx",
                                             PolicyTrainArgs(**{**asdict(args),
                                                                **_env_args(best_args)}),
                                             artifacts / "grid.json")
    for name, summ in train_rollouts.items():
        if isinstance(summ, dict):
            print(f"[finalize] training cache, {name}: reward {summ['reward']:.4f}, "
                  f"E {summ['E']:.3f} m, W {summ['W']:.3f} s", file=sys.stderr)
    if not train_rollouts["actor_beats_constants"]:
        print("[finalize] WARNING: on its own training cache the actor is no better than a "
              "constant action: PPO has not learned (more timesteps?)", file=sys.stderr)
    test: dict[str, Any] = {}
    test["adaptive"], carpark = ev_many([("rooftop-test", f"adaptive:{actor}", 1.0),
                                         ("carpark-test", f"adaptive:{actor}", 1.0)])
    w_fix = round(test["adaptive"]["W_policy_mean"], 2)
    w_fix = min(max(w_fix, 0.1), 2.0)
    jobs = [("rooftop-test", f"fixed:{w_fix:g}", 1.0)]
    names = [f"fixed:{w_fix:g}"]
    for name, fname in (("grid", "grid.json"), ("heuristic", ""),
                        ("imitation", "imitation.onnx")):
        if fname and not (artifacts / fname).is_file():
            test[name] = {"missing": str(artifacts / fname)}
            continue
        jobs.append(("rooftop-test", name if not fname else f"{name}:{artifacts / fname}", 1.0))
        names.append(name)
    for name, res in zip(names, ev_many(jobs), strict=True):
        test[name] = res
    pool.shutdown()
    # the oracle runs on the shipped localizer's rooftop-test cache (never cross-fitted)
    test_args = PolicyTrainArgs(**{**asdict(args), "benchmark": "rooftop-test", "cache": "",
                                   "cross_fit": ""})
    if test_args.cache_path().is_file() or args.localizer_checkpoint:
        test["oracle"] = oracle_from_cache(get_or_build_cache(test_args, progress))
    else:  # a window-by-window build would take hours: say so instead
        test["oracle"] = {"missing": f"{test_args.cache_path()} (build it with cuas train policy "
                                     f"--cache-only --benchmark rooftop-test "
                                     f"--localizer-checkpoint CK, then --oracle-into-card)"}
    a_m = test["adaptive"]["metrics"]
    others = {k: v["metrics"]["E"] for k, v in test.items()
              if k not in ("adaptive", "oracle") and "metrics" in v}
    acceptance = {
        "E_adaptive": a_m["E"],
        "E_lower_than": {k: bool(a_m["E"] < e) for k, e in others.items()},
        "Lt_adaptive_s": a_m["Lt"], "Lt_below_0.25s": bool(a_m["Lt"] < 0.25),
        "gap_to_oracle_E_m": a_m["E"] - test["oracle"]["E"] if "E" in test["oracle"] else None,
        "W_std_rooftop_test_s": test["adaptive"]["W_policy_std"],
        "W_std_above_0.05s": bool(test["adaptive"]["W_policy_std"] > 0.05),
        "W_mean_rooftop_test_s": test["adaptive"]["W_policy_mean"],
        "W_mean_carpark_test_s": carpark["W_policy_mean"],
        "carpark_W_longer": bool(carpark["W_policy_mean"] > test["adaptive"]["W_policy_mean"]),
        "W_note": "W chosen by the policy (StepResult.action.W) over the steps with the drone "
                  "present; the W used can be shorter at the stream edges",
    }
    n = len(runs)
    card.update({
        "fs": 48000, "M": 4,
        "hyperparameters": best_args, "hyperparameter_docs": field_docs(),
        "seeds": [x["seed"] for x in runs],
        "train_wall_s": {str(x["seed"]): round(x["train_wall_s"], 1) for x in runs},
        "train_wall_s_mean": float(np.mean([x["train_wall_s"] for x in runs])),
        "machine": f"{os.cpu_count()} CPU cores (shared), torch threads "
                   f"{best_args['torch_threads']}",
        "selection": {"criterion": f"highest mean reward on {sel} (exact windows)",
                      "best_seed": best["seed"],
                      "per_seed": {str(x["seed"]): {"reward": x["val"]["reward"],
                                                    "E": x["val"]["metrics"]["E"],
                                                    "W_mean": x["val"]["W_mean"]}
                                   for x in runs},
                      "onnx_parity_max_abs": best["parity"]},
        "learning_curve": aggregate_curves(curves) | {"png": (str(img.relative_to(REPO))
                                                              if img.is_relative_to(REPO)
                                                              else str(img)),
                                                      "band": "mean +- 3 std over seeds"},
        "training_cache": json.loads((Path(best["run"]) / "run.json").read_text())["cache_meta"],
        "training_cache_check_max_abs_m": cache_check_m,
        "training_cache_rollouts": train_rollouts,
        "training_cache_cross_fit": cross_fit or None,
        "training_cache_note": "training reads localizer outputs cached on the grid of "
                               "models.env.GRID_W x GRID_ALPHA (nearest grid point for a "
                               "continuous action); every evaluation here runs the exact "
                               "window through gcs_plugin.loop.pipeline",
        "localizer": {"name": args.localizer, "model_path": args.model_path},
        "evaluation": {"rooftop-test": test, "carpark-test": {"adaptive": carpark},
                       "note": "fixed/grid/heuristic/imitation/adaptive: cuas replay with the "
                               "same localizer; oracle: min-error grid candidate per step "
                               "from the rooftop-test cache"},
        "acceptance": acceptance, "runs": n, "code_commit": _git_commit(),
        "finalize_wall_s": time.perf_counter() - t0,
    })
    write_card(artifacts / "actor.json", card)
    return card


ENV_FIELDS = ("state_mask", "mask_value", "feature_control", "interpolation", "lambda_e",
              "lambda_w", "lambda_xi")
"""PolicyTrainArgs fields that define the environment a run was trained in."""


def _env_args(a: dict[str, Any]) -> dict[str, Any]:
    """The ENV_FIELDS of a run's args (run.json), for rebuilding its environment."""
    return {k: a[k] for k in ENV_FIELDS if k in a}


def _mask_list(a: dict[str, Any]) -> list[bool]:
    from models.env import parse_state_mask

    return list(parse_state_mask(a["state_mask"]))


# -- CLI ---------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`cuas train policy` options (one per PolicyTrainArgs field that users change)."""
    from gcs_plugin.acoustic.registry import LOCALIZER_NAMES

    d = PolicyTrainArgs()
    parser.add_argument("--seed", type=int, default=d.seed, help="seed (default %(default)s)")
    parser.add_argument("--timesteps", type=int, default=d.timesteps,
                        help="environment steps (default %(default)s)")
    parser.add_argument("--state-mask", default=d.state_mask,
                        help="cues the agent sees, subset of Q,D,C,X (default %(default)s)")
    parser.add_argument("--no-feature-control", action="store_true",
                        help="fix alpha = 1 (ablation)")
    parser.add_argument("--lambda-w", type=float, default=d.lambda_w,
                        help="reward weight of the window length (default %(default)s, paper)")
    parser.add_argument("--entropy", choices=["gaussian", "sample"], default=d.entropy,
                        help="entropy of the bonus: of the pre-sigmoid Gaussian, or the "
                             "one-sample -log pi(a|s) (pulls actions towards 1/2; runs before "
                             "2026-12-16, late) (default %(default)s)")
    parser.add_argument("--gamma", type=float, default=d.gamma,
                        help="discount (default %(default)s, the paper's; other values are "
                             "ablations, docs/ppo.md)")
    parser.add_argument("--ent-coef", type=float, default=d.ent_coef,
                        help="entropy coefficient (default %(default)s, the paper's; other "
                             "values are ablations)")
    parser.add_argument("--critic", choices=CRITICS, default=d.critic,
                        help="what the critic reads in training: the four cues (the paper's) "
                             "or the cues plus the cached errors of this and later steps "
                             "(models.privileged_critic; the actor reads the cues either "
                             "way) (default %(default)s)")
    parser.add_argument("--n-envs", type=int, default=d.n_envs,
                        help="lock-step environments (default %(default)s)")
    parser.add_argument("--localizer", choices=LOCALIZER_NAMES,
                        default=d.localizer,
                        help="frozen localizer (default %(default)s)")
    parser.add_argument("--model", default=d.model_path, help="localizer ONNX file")
    parser.add_argument("--localizer-checkpoint", default="",
                        help="torch checkpoint of the ONNX localizer (fast batched cache build)")
    parser.add_argument("--cross-fit", default="", metavar="CK,CK,CK",
                        help="build the --benchmark cache (rooftop-train or "
                             "rooftop-train-levels) cross-fitted: one localizer "
                             "checkpoint per training drone D, trained on rooftop-train-no-D "
                             "(`cuas train localizer --train-benchmark rooftop-train-no-D`)")
    parser.add_argument("--cross-fit-no-calibration", action="store_true",
                        help="build the cross-fitted cache without the shipped localizer's "
                             "range calibration (how caches were built before 2026-12-16, "
                             "the shipped actor's among them)")
    parser.add_argument("--cache", default="", help="training cache .npz (built if missing)")
    parser.add_argument("--grid-alpha", default=d.grid_alpha,
                        help="alphas of the cache grid (default %(default)s; use 1 for the "
                             "classical localizer, which ignores alpha)")
    parser.add_argument("--baselines", action="store_true",
                        help="grid search + imitation on the training cache -> grid.json, "
                             "imitation.onnx (in --artifacts)")
    parser.add_argument("--cache-workers", type=int, default=d.cache_workers,
                        help="processes for a window-by-window cache build (default 1)")
    parser.add_argument("--cache-only", action="store_true",
                        help="only build the training cache")
    parser.add_argument("--oracle-into-card", action="store_true",
                        help="put the oracle figures of the --benchmark cache (rooftop-test) "
                             "into --artifacts/actor.json")
    parser.add_argument("--out", default="", help="run directory (default runs/policy/seed<N>)")
    parser.add_argument("--data-dir", default=d.data_dir, help="benchmark session cache")
    parser.add_argument("--quick", action="store_true", help="quick benchmark sessions (CI)")
    parser.add_argument("--benchmark", default=d.benchmark,
                        help="benchmark of the cache / training (default %(default)s)")
    parser.add_argument("--finalize", nargs="+", metavar="RUN_DIR", default=None,
                        help="pick the run best on --select-benchmark, export actor.onnx, "
                             "write the card")
    parser.add_argument("--select-benchmark", default=d.select_benchmark,
                        help="validation benchmark --finalize picks the seed on "
                             "(default %(default)s; rooftop-val-types for actors trained on "
                             "rooftop-train-types)")
    parser.add_argument("--export-ablation", nargs="+", metavar="RUN_DIR", default=None,
                        help="export state/feature-control ablation runs as "
                             "--artifacts/actor_<tag>.onnx (+ card) for the report's Table IV")
    parser.add_argument("--artifacts", default=str(REPO / "models" / "artifacts"),
                        help="where --finalize writes actor.onnx / actor.json")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def args_from_namespace(ns: argparse.Namespace) -> PolicyTrainArgs:
    from models.env import parse_state_mask

    parse_state_mask(ns.state_mask)  # validates
    a = PolicyTrainArgs(
        seed=ns.seed, timesteps=ns.timesteps, state_mask=ns.state_mask,
        feature_control=not ns.no_feature_control, n_envs=ns.n_envs, localizer=ns.localizer,
        model_path=ns.model, cache=ns.cache, out_dir=ns.out, data_dir=ns.data_dir,
        quick=ns.quick, localizer_checkpoint=ns.localizer_checkpoint, grid_alpha=ns.grid_alpha,
        benchmark=ns.benchmark, lambda_w=ns.lambda_w, cross_fit=ns.cross_fit,
        select_benchmark=ns.select_benchmark, gamma=ns.gamma, ent_coef=ns.ent_coef,
        cross_fit_calibration=not ns.cross_fit_no_calibration, entropy=ns.entropy,
        cache_workers=ns.cache_workers, critic=ns.critic)
    a.per_env_steps()
    a.alphas()
    return a


def run(args: argparse.Namespace) -> int:
    """Entry of `cuas train policy`."""
    progress = not args.no_progress
    targs = args_from_namespace(args)
    if args.export_ablation:
        for rd in args.export_ablation:
            print(f"exported {export_ablation(Path(rd), Path(args.artifacts))}")
        return 0
    if args.finalize:
        card = finalize([Path(p) for p in args.finalize], Path(args.artifacts), targs,
                        progress=progress)
        print(json.dumps({k: card[k] for k in ("selection", "acceptance")}, indent=2))
        return 0
    if args.oracle_into_card:
        from models.env import load_cache
        from models.policy_net import write_card

        card_path = Path(args.artifacts) / "actor.json"
        card = json.loads(card_path.read_text())
        orc = oracle_from_cache(load_cache(targs.cache_path()))
        card["evaluation"]["rooftop-test"]["oracle"] = orc
        e_a = card["evaluation"]["rooftop-test"]["adaptive"]["metrics"]["E"]
        card["acceptance"]["gap_to_oracle_E_m"] = e_a - orc["E"]
        write_card(card_path, card)
        print(json.dumps(orc))
        return 0
    if args.cache_only or args.baselines:
        t0 = time.perf_counter()
        cache = get_or_build_cache(targs, progress)
        print(f"cache {targs.cache_path()}: {cache.meta.get('steps')} steps "
              f"({time.perf_counter() - t0:.1f} s)")
        if args.baselines:
            from models.imitation import build_baselines

            res = build_baselines(cache, make_tracker_factory(cache.step_rate_hz),
                                  Path(args.artifacts))
            print(json.dumps(res, indent=2))
        return 0
    out = run_one(targs, progress)
    info = json.loads((out / "run.json").read_text())
    print(f"trained seed {targs.seed} in {info['train_wall_s']:.1f} s "
          f"(cache {info['cache_load_or_build_s']:.1f} s): final reward/step "
          f"{info['final_reward_per_step']:.4f}, E {info['final_E_m']:.3f} m, "
          f"W {info['final_W_s']:.3f} s -> {out}")
    return 0


def field_docs() -> dict[str, str]:
    """name -> docstring of every PolicyTrainArgs field (for the model card)."""
    import ast
    import inspect

    src = inspect.getsource(PolicyTrainArgs)
    tree = ast.parse(src)
    docs: dict[str, str] = {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    for a, b in zip(body, body[1:], strict=False):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and \
                isinstance(b.value, ast.Constant):
            docs[a.target.id] = str(b.value.value)  # type: ignore[union-attr]
    return {f.name: docs.get(f.name, "") for f in fields(PolicyTrainArgs)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cuas train policy", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
