"""Finalize stage III: choose the seed, export the actor, evaluate it, write its model card.

`cuas train policy --finalize RUN_DIR...` (`finalize`) picks the run best on
`--select-benchmark` (default rooftop-val; only validation sets are accepted) by the mean
reward r_k with exact windows (the replay through gcs_plugin.loop.pipeline,
sim_harness.eval.evaluate.replay_steps), exports its actor to models/artifacts/actor.onnx
and writes the model card actor.json with the rooftop-test / carpark-test figures of the
adaptive policy and the baselines, the learning curves of every seed and a self-check
on the training cache (`training_cache_rollouts`). `--export-ablation RUN_DIR...`
(`export_ablation`) exports state / feature-control ablation runs as actor_<tag>.onnx for
the report's Table IV. `--finalize-site RUN_DIR...` (`finalize_site`) chooses among site
actors (the bearing-error reward) by the fused E of `SITE_SELECT_BENCHMARK` and exports the
chosen one as models/artifacts/site_actor.onnx beside the best fixed window of its
training cache, site_grid.json.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO

from gcs_plugin.artifacts import (
    ACTOR_ONNX,
    ARTIFACTS_DIR,
    GRID_JSON,
    IMITATION_ONNX,
    REPO_ROOT,
    write_card,
)
from gcs_plugin.loop.policies import SITE_ACTOR_ONNX, SITE_GRID_JSON, OnnxActorPolicy
from gcs_plugin.loop.policy import (
    STATE_CUES,
    W_MAX,
    W_MIN,
    StateControl,
    action_to_unit,
    parse_state_mask,
    window_fraction,
)
from gcs_plugin.types import Action
from models.dataclass_flags import field_docs
from models.env import LAMBDA_E, LAMBDA_W, LAMBDA_XI, rollout
from models.imitation import LONG_EPISODE, grid_search
from models.policy_cache import (
    DEFAULT_RUNS,
    benchmark_sessions,
    get_or_build_cache,
    load_cache,
    make_localizer_factory,
    verify_cache,
)
from models.policy_net import export_actor
from models.train_policy import (
    Curve,
    PolicyTrainArgs,
    make_env,
    make_tracker_factory,
    plot_curve,
)
from sim_harness.eval.evaluate import EvalConfig, concat_steps, git_commit, replay_steps
from sim_harness.eval.metrics import compute_metrics
from sim_harness.eval.site_eval import evaluate_site_benchmark


def export_run_actor(run_dir: Path) -> tuple[Path, float]:
    """Export the deterministic actor of a run to RUN/actor.onnx (+ its small card with the
    state mask, so OnnxActorPolicy feeds the masked cues as in training). (path, parity)."""
    info = json.loads((run_dir / "run.json").read_text())
    model = PPO.load(run_dir / "model.zip", device="cpu")
    exp = export_actor(model.policy, run_dir / ACTOR_ONNX.name)  # type: ignore[arg-type]
    write_card(exp.path, control_of(info["args"]).to_card())
    return exp.path, exp.max_abs_diff


def control_of(run_args: dict[str, Any]) -> StateControl:
    """The StateControl a run was trained with (its run.json args: state_mask letters,
    mask_value, feature_control)."""
    return StateControl(mask=parse_state_mask(run_args["state_mask"]),
                        mask_value=run_args["mask_value"],
                        feature_control=run_args["feature_control"])


def ablation_tag(state_mask: list[bool], feature_control: bool) -> str:
    """File tag of an ablation actor: the hidden cues and/or 'nofc', e.g. 'noQ', 'noX_nofc'."""
    hidden = "".join(n for n, keep in zip(STATE_CUES, state_mask, strict=True) if not keep)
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
    info = json.loads((run_dir / "run.json").read_text())
    a = info["args"]
    control = control_of(a)
    tag = ablation_tag(list(control.mask), control.feature_control)
    path, parity = export_run_actor(run_dir)
    out = artifacts / f"actor_{tag}.onnx"
    shutil.copyfile(path, out)
    write_card(out.with_suffix(".json"), {
        "name": f"ppo-actor-{tag}", "file": out.name,
        "what": "state / feature-control ablation of the PPO actor (paper Table IV): the "
                "hidden cues are fed mask_value, as in training; not the shipped policy",
        **control.to_card(), "seed": a["seed"],
        "critic": a.get("critic", "state"),
        "timesteps": a["timesteps"], "train_wall_s": info.get("train_wall_s"),
        "final_reward_per_step": info.get("final_reward_per_step"),
        "final_E_m": info.get("final_E_m"), "final_W_s": info.get("final_W_s"),
        "onnx_parity_max_abs": parity, "training_cache": info.get("cache"),
        "run_dir": str(run_dir), "code_commit": git_commit(),
    })
    return out


def evaluate_policy(benchmark: str, policy_spec: str, args: PolicyTrainArgs,
                    out_root: Path, alpha: float = 1.0, progress: bool = False) -> dict[str, Any]:
    """`cuas replay` (exact windows, gcs_plugin.loop.pipeline) of a policy over a benchmark,
    with args' localizer (sim_harness.eval.evaluate.replay_steps per session).

    Returns Table I over all its steps with the drone present (sim_harness.eval.metrics),
    the mean reward r_k of the paper, the mean / std of the W used (W, shrunk at the
    stream edges) and of the W the policy chose (W_policy), and the mean alpha.
    """
    tag = policy_spec.replace(":", "_").replace("/", "_")[-60:]
    a = concat_steps([replay_steps(d, policy_spec, args.localizer,
                                   out_root / benchmark / tag / d.name,
                                   model_path=Path(args.model_path), alpha=alpha,
                                   progress=progress)
                      for d in benchmark_sessions(benchmark, args.data_dir, args.quick)])
    e, t, w, v = a["est"], a["truth"], a["W"], a["present"]
    x = np.nan_to_num(a["xi"], nan=0.0)
    m = compute_metrics(e, t, w, a["L_i"], v)
    ok = v & np.all(np.isfinite(e), axis=1)
    err = np.linalg.norm(e[ok] - t[ok], axis=1)
    reward = -LAMBDA_E * err - LAMBDA_W * window_fraction(w[ok]) \
        - LAMBDA_XI * (1 - x[ok])
    return {"policy": policy_spec, "benchmark": benchmark, "metrics": m.as_dict(),
            "reward": float(reward.mean()), "W_mean": float(w[v].mean()),
            "W_std": float(w[v].std()), "alpha_mean": float(a["alpha"][v].mean()),
            "W_policy_mean": float(a["W_policy"][v].mean()),
            "W_policy_std": float(a["W_policy"][v].std()),
            "steps_total": int(v.size), "steps_present": int(v.sum())}


def training_cache_rollouts(cache: Any, actor_path: Path, args: PolicyTrainArgs,
                            grid_path: Path | None = None) -> dict[str, Any]:
    """Did PPO learn? Deterministic passes over every present stretch of the training cache
    (models.env.rollout, the reward PPO maximised): the actor, the constant action
    (0.5, 0.5) an untrained actor outputs (sigmoid(0)), and the grid search's best fixed
    action (if grid_path exists). Returns {name: Rollout.summary()} plus
    "actor_beats_constants": whether the actor's mean reward is above every constant's.
    """
    env = make_env(cache, args, make_tracker_factory(cache.step_rate_hz), LONG_EPISODE)
    actor = OnnxActorPolicy(actor_path)
    out: dict[str, Any] = {"actor": rollout(env, lambda o, f, k: actor.unit_action(o[None])[0]
                                            ).summary()}
    consts = {"constant (0.5, 0.5) (untrained actor)": np.array([0.5, 0.5])}
    if grid_path is not None and grid_path.is_file():
        best = json.loads(grid_path.read_text())["best"]
        consts[f"grid best (W {best['W']:g} s, alpha {best['alpha']:g})"] = action_to_unit(
            Action(W=float(best["W"]), alpha=float(best["alpha"])))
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
    train_cache_path = Path(json.loads((run_dirs[0] / "run.json").read_text())["cache"])
    train_cache = load_cache(train_cache_path)
    cross_fit = train_cache.meta.get("cross_fit")
    cache_check_m = verify_cache(train_cache,
                                 make_localizer_factory(args.localizer, args.model_path))
    print(f"[finalize] training cache vs the shipped localizer (exact windows): max "
          f"{cache_check_m:.2e} m", file=sys.stderr)
    if cross_fit:
        print(f"[finalize] the training cache is cross-fitted ({cross_fit}): it differs from "
              f"the shipped localizer by design", file=sys.stderr)
    elif not cache_check_m < 1e-2:  # trained against another localizer: say so in the card
        print(f"[finalize] WARNING: training cache {train_cache_path} differs from the "
              f"localizer {args.model_path} by {cache_check_m:.3g} m: the policy was trained "
              f"with another localizer than the one it is evaluated with", file=sys.stderr)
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
    actor = artifacts / ACTOR_ONNX.name
    shutil.copyfile(best["onnx"], actor)
    best_args = best["args"]
    curves = [Curve.read_csv(Path(x["run"]) / "curve.csv") for x in runs]
    img = (REPO_ROOT / "docs" / "img" / "ppo_learning_curve.png"
           if artifacts == ARTIFACTS_DIR.resolve()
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

    # the shipped actor needs the card's mask fields at run time: write them first
    card: dict[str, Any] = {
        "model": "PPO actor (paper Sec. III-C): 2 x 64 ReLU MLP, sigmoid-bounded diagonal "
                 "Gaussian; exported: the deterministic action sigmoid(mu)",
        "inputs": {"state": "float32 [B, 4] = [Q, D, C_clo, xi_bar_{k-1}] in [0, 1]"},
        "outputs": {"action": "float32 [B, 2] = [a_W, a_feat] in [0, 1]; "
                              "W = W_min + a_W (W_max - W_min), alpha = a_feat"},
        "W_min": W_MIN, "W_max": W_MAX,
        **control_of(best_args).to_card(),
    }
    write_card(actor, card)
    train_rollouts = training_cache_rollouts(train_cache, actor,
                                             PolicyTrainArgs(**{**asdict(args),
                                                                **_env_args(best_args)}),
                                             artifacts / GRID_JSON.name)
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
    w_fix = min(max(w_fix, W_MIN), W_MAX)
    jobs = [("rooftop-test", f"fixed:{w_fix:g}", 1.0)]
    names = [f"fixed:{w_fix:g}"]
    for name, fname in (("grid", GRID_JSON.name), ("heuristic", ""),
                        ("imitation", IMITATION_ONNX.name)):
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
        test["oracle"] = oracle_from_cache(get_or_build_cache(test_args.cache_spec(), progress))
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
        "hyperparameters": best_args, "hyperparameter_docs": _field_docs(),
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
        "learning_curve": aggregate_curves(curves) | {"png": (str(img.relative_to(REPO_ROOT))
                                                              if img.is_relative_to(REPO_ROOT)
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
        "acceptance": acceptance, "runs": n, "code_commit": git_commit(),
        "finalize_wall_s": time.perf_counter() - t0,
    })
    write_card(actor, card)
    return card


ENV_FIELDS = ("state_mask", "mask_value", "feature_control", "interpolation", "lambda_e",
              "lambda_w", "lambda_xi", "reward_error")
"""PolicyTrainArgs fields that define the environment a run was trained in."""


def _env_args(a: dict[str, Any]) -> dict[str, Any]:
    """The ENV_FIELDS of a run's args (run.json), for rebuilding its environment."""
    return {k: a[k] for k in ENV_FIELDS if k in a}




def _field_docs() -> dict[str, str]:
    """name -> docstring of every PolicyTrainArgs field (for the model card)."""
    docs = field_docs(PolicyTrainArgs)
    return {f.name: docs.get(f.name, "") for f in fields(PolicyTrainArgs)}


SITE_SELECT_BENCHMARK = "rooftop-val-tri3"
"""The validation site set the site actor is chosen on (docs/experiments/selection_rules.md,
rule_site_bearing)."""
SITE_TIE_M = 0.005
"""Fused E within this (m) of the best is a tie; the shorter mean window wins."""


def finalize_site(run_dirs: list[Path], artifacts: Path, args: PolicyTrainArgs,
                  eval_out: Path, jobs: int = 2, progress: bool = True) -> dict[str, Any]:
    """Choose a site actor and export it (rule_site_bearing).

    Every run's actor is exported (RUN/actor.onnx), the grid search on the training cache
    (args.cache_spec(), args.reward_error) is written to artifacts/site_grid.json, every
    actor runs as `adaptive-site:RUN/actor.onnx` with args.localizer through `cuas eval` on
    SITE_SELECT_BENCHMARK (sim_harness.eval.site_eval, output under eval_out), the run with
    the lowest fused E is chosen (a tie within SITE_TIE_M goes to the lower mean window
    latency Lw), and its actor is copied to artifacts/site_actor.onnx with a card: the
    selection table, the training-cache rollouts (actor, constant, grid) and the run's
    arguments. Returns the card.

    Raises:
        ValueError: no run directory, or a run trained with another reward error or
            localizer than args.
    """
    if not run_dirs:
        raise ValueError("--finalize-site needs at least one run directory")
    infos = {rd: json.loads((rd / "run.json").read_text()) for rd in run_dirs}
    for rd, info in infos.items():
        a = info["args"]
        if a.get("reward_error", "E") != args.reward_error or a["localizer"] != args.localizer:
            raise ValueError(f"run {rd} was trained with reward_error="
                             f"{a.get('reward_error', 'E')!r}, localizer={a['localizer']!r}; "
                             f"finalizing {args.reward_error!r}, {args.localizer!r}")
    cache = get_or_build_cache(args.cache_spec(), progress)
    tf = make_tracker_factory(cache.step_rate_hz)
    artifacts.mkdir(parents=True, exist_ok=True)
    grid = grid_search(cache, tf, args.reward_error)
    grid["cache_meta"] = cache.meta
    grid_path = artifacts / SITE_GRID_JSON.name
    write_card(grid_path, grid)
    exported = {rd: export_run_actor(rd) for rd in run_dirs}
    specs = {rd: f"adaptive-site:{exported[rd][0]}" for rd in run_dirs}
    cfg = EvalConfig(benchmark=SITE_SELECT_BENCHMARK, out=eval_out,
                     localizers=(args.localizer,), policies=tuple(specs.values()), jobs=jobs,
                     progress=progress,
                     command="cuas train policy --finalize-site " + " ".join(map(str, run_dirs)))
    doc = evaluate_site_benchmark(cfg)
    table = []
    for rd in run_dirs:
        m = doc["cells"][f"{specs[rd]}@{args.localizer}"]["metrics"]
        table.append({"run": str(rd), "seed": infos[rd]["args"]["seed"], "E": m["E"],
                      "Lt": m["Lt"], "Lw": m["Lw"], "detect": m["detect"], "steps": m["steps"]})
    e_best = min(r["E"] for r in table)
    chosen = min((r for r in table if r["E"] <= e_best + SITE_TIE_M), key=lambda r: r["Lw"])
    rd = Path(chosen["run"])
    out = artifacts / SITE_ACTOR_ONNX.name
    shutil.copyfile(exported[rd][0], out)
    a = infos[rd]["args"]
    card = {
        "name": "ppo-site-actor", "file": out.name,
        "what": "PPO window controller for an array that feeds a site's fusion: the paper's "
                "reward with the error term replaced by the bearing error x true range "
                f"(reward_error {a['reward_error']}), localizer {a['localizer']}",
        **control_of(a).to_card(),
        "selection": {"rule": "rule_site_bearing (docs/experiments/selection_rules.md): "
                              "lowest fused E on " + SITE_SELECT_BENCHMARK
                              + f", ties within {SITE_TIE_M} m to the lower Lw",
                      "benchmark": SITE_SELECT_BENCHMARK, "candidates": table,
                      "chosen": chosen},
        "training_cache_rollouts": training_cache_rollouts(
            cache, out, dataclass_replace_args(args, a), grid_path),
        "grid": grid["best"], "args": a, "training_cache": infos[rd].get("cache"),
        "train_wall_s": infos[rd].get("train_wall_s"), "onnx_parity_max_abs": exported[rd][1],
        "code_commit": git_commit(),
    }
    write_card(out.with_suffix(".json"), card)
    return card


def dataclass_replace_args(args: PolicyTrainArgs, run_args: dict[str, Any]) -> PolicyTrainArgs:
    """args with the environment fields (ENV_FIELDS) of a run's run.json args."""
    return PolicyTrainArgs(**{**asdict(args), **_env_args(run_args)})
