"""`cuas train {localizer,policy,classical,uncertainty} ...`: the training commands.

- `localizer`: stages I/II of the Mamba localizer (`models.train_localizer`);
  every field of `TrainArgs` is a flag (`--steps`, `--batch-size`, ...), its
  docstring is the help. `--stage both` runs I then II (II starts from I's best).
- `policy`: stage III PPO (`models.train_policy`): every field of `PolicyTrainArgs` is a
  flag (`--seed`, `--timesteps`, `--state-mask`, ...; `--model` and `--out` for
  model_path and out_dir), its docstring the help; the actions `--cache-only`,
  `--baselines`, `--finalize`, `--export-ablation`, `--oracle-into-card` use the training
  cache (`models.policy_cache`), models.imitation and `models.finalize_policy`.
- `classical`: source-level calibration of the classical localizer
  (`models.train_classical.calibrate_main`, which calls `calibrate_source_level`).
- `uncertainty`: each localizer's calibrated sigma_u and sigma_log_range, fitted on
  validation sessions (`models.fit_uncertainty.main`), written to
  models/artifacts/uncertainty.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from gcs_plugin.acoustic.registry import LOCALIZER_NAMES
from gcs_plugin.artifacts import ACTOR_ONNX, ARTIFACTS_DIR, read_card, write_card
from gcs_plugin.loop.policy import parse_state_mask
from models.dataclass_flags import add_dataclass_flags, dataclass_from_args
from models.env import REWARD_ERRORS
from models.finalize_policy import export_ablation, finalize, finalize_site, oracle_from_cache
from models.fit_uncertainty import main as fit_uncertainty_main
from models.imitation import build_baselines
from models.policy_cache import get_or_build_cache, load_cache
from models.policy_net import ENTROPY_MODES
from models.train_classical import calibrate_main
from models.train_localizer import TrainArgs, train
from models.train_policy import CRITICS, PolicyTrainArgs, make_tracker_factory, run_one

TARGETS = ("localizer", "policy", "classical", "uncertainty")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", required=True, metavar="TARGET")
    loc = sub.add_parser("localizer", help="stages I/II of the Mamba localizer")
    loc.add_argument("--stage", default="both", choices=("1", "2", "both"),
                     help="1: W = W_max, alpha = 1; 2: W, alpha random; both: 1 then 2")
    loc.add_argument("--stage1-steps", type=int, default=None,
                     help="with --stage both: steps of stage I (default: --steps)")
    add_dataclass_flags(loc, TrainArgs, skip=("stage",))
    pol = sub.add_parser("policy", help="stage III PPO policy (models.train_policy)")
    add_policy_arguments(pol)  # its flags start with "--", which REMAINDER would not take
    # its own options follow `--` when the first one starts with a dash:
    # `cuas train classical -- --help`
    cla = sub.add_parser("classical", help="calibrate the classical localizer's source level")
    cla.add_argument("rest", nargs=argparse.REMAINDER,
                     help="arguments for models.train_classical.calibrate_main")
    unc = sub.add_parser("uncertainty", help="fit each localizer's calibrated sigma_u and "
                                             "sigma_log_range on validation")
    unc.add_argument("rest", nargs=argparse.REMAINDER,
                     help="arguments for models.fit_uncertainty (`cuas train uncertainty -- "
                          "--help`)")


def _rest(rest: list[str]) -> list[str]:
    return rest[1:] if rest[:1] == ["--"] else list(rest)


def run(args: argparse.Namespace) -> int:
    if args.target == "localizer":
        return _run_localizer(args)
    if args.target == "policy":
        return run_policy(args)
    if args.target == "classical":
        return int(calibrate_main(_rest(args.rest)) or 0)
    if args.target == "uncertainty":
        return int(fit_uncertainty_main(_rest(args.rest)) or 0)
    raise ValueError(f"unknown target {args.target!r} (choose from {', '.join(TARGETS)})")


def _run_localizer(args: argparse.Namespace) -> int:
    if args.stage in ("1", "2"):
        targs = dataclass_from_args(TrainArgs, args, stage=int(args.stage))
        if targs.stage == 2 and not targs.init_checkpoint:
            default_init = Path(targs.out_dir) / "stage1_best.pt"
            if default_init.is_file():
                targs = dataclasses.replace(targs, init_checkpoint=str(default_init))
        res = train(targs)
        print(f"stage {targs.stage}: best val E {res.best_val_err_m:.3f} m -> "
              f"{res.best_checkpoint} ({res.wall_s:.0f} s)")
        return 0
    base = dataclass_from_args(TrainArgs, args, stage=1)
    s1_steps = args.stage1_steps if args.stage1_steps is not None else base.steps
    r1 = train(dataclasses.replace(base, steps=s1_steps))
    print(f"stage 1: best val E {r1.best_val_err_m:.3f} m -> {r1.best_checkpoint} "
          f"({r1.wall_s:.0f} s)", flush=True)
    r2 = train(dataclasses.replace(base, stage=2, init_checkpoint=str(r1.best_checkpoint)),
               r1.train_sessions, r1.val_sessions, r1.mic_positions)
    print(f"stage 2: best val E {r2.best_val_err_m:.3f} m -> {r2.best_checkpoint} "
          f"({r2.wall_s:.0f} s); stages I+II {r1.wall_s + r2.wall_s:.0f} s")
    return 0


# -- cuas train policy --------------------------------------------------------------------

POLICY_FLAGS = {"model_path": "--model", "out_dir": "--out"}
"""PolicyTrainArgs fields whose flag is not the field name."""


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """`cuas train policy` options: one per PolicyTrainArgs field (its docstring the help),
    then the actions."""
    add_dataclass_flags(parser, PolicyTrainArgs, flags=POLICY_FLAGS,
                        choices={"localizer": LOCALIZER_NAMES, "entropy": ENTROPY_MODES,
                                 "critic": CRITICS, "reward_error": REWARD_ERRORS})
    # the name documented for cross_fit_calibration = False (as --no-cross-fit-calibration)
    parser.add_argument("--cross-fit-no-calibration", dest="cross_fit_calibration",
                        action="store_false", default=None,
                        help="build the cross-fitted cache without the shipped localizer's "
                             "range calibration (how the older caches were built, the "
                             "shipped actor's among them)")
    parser.add_argument("--baselines", action="store_true",
                        help="grid search + imitation on the training cache -> grid.json, "
                             "imitation.onnx (in --artifacts)")
    parser.add_argument("--cache-only", action="store_true",
                        help="only build the training cache")
    parser.add_argument("--oracle-into-card", action="store_true",
                        help="put the oracle figures of the --benchmark cache (rooftop-test) "
                             "into --artifacts/actor.json")
    parser.add_argument("--finalize", nargs="+", metavar="RUN_DIR", default=None,
                        help="pick the run best on --select-benchmark, export actor.onnx, "
                             "write the card")
    parser.add_argument("--finalize-site", nargs="+", metavar="RUN_DIR", default=None,
                        help="site actors (--reward-error bearing_m): pick the run with the "
                             "lowest fused E on rooftop-val-tri3 (cuas eval into "
                             "--site-eval-out), export --artifacts/site_actor.onnx + card and "
                             "site_grid.json (the grid search on the training cache)")
    parser.add_argument("--site-eval-out", default="out/eval_site",
                        help="cuas eval output of --finalize-site (default out/eval_site)")
    parser.add_argument("--export-ablation", nargs="+", metavar="RUN_DIR", default=None,
                        help="export state/feature-control ablation runs as "
                             "--artifacts/actor_<tag>.onnx (+ card) for the report's Table IV")
    parser.add_argument("--artifacts", default=str(ARTIFACTS_DIR),
                        help="where --finalize writes actor.onnx / actor.json")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def policy_args_from_namespace(ns: argparse.Namespace) -> PolicyTrainArgs:
    """The PolicyTrainArgs of the given flags (the others keep their defaults), checked.

    Raises:
        ValueError: a state mask letter, n_steps / n_envs or grid_alpha is wrong.
    """
    a: PolicyTrainArgs = dataclass_from_args(PolicyTrainArgs, ns)
    parse_state_mask(a.state_mask)  # validates
    a.per_env_steps()
    a.alphas()
    return a


def run_policy(args: argparse.Namespace) -> int:
    """Entry of `cuas train policy`."""
    progress = not args.no_progress
    targs = policy_args_from_namespace(args)
    if args.export_ablation:
        for rd in args.export_ablation:
            print(f"exported {export_ablation(Path(rd), Path(args.artifacts))}")
        return 0
    if args.finalize_site:
        card = finalize_site([Path(p) for p in args.finalize_site], Path(args.artifacts),
                             targs, Path(args.site_eval_out), progress=progress)
        print(json.dumps(card["selection"], indent=2))
        return 0
    if args.finalize:
        card = finalize([Path(p) for p in args.finalize], Path(args.artifacts), targs,
                        progress=progress)
        print(json.dumps({k: card[k] for k in ("selection", "acceptance")}, indent=2))
        return 0
    if args.oracle_into_card:
        actor = Path(args.artifacts) / ACTOR_ONNX.name
        card = read_card(actor)
        orc = oracle_from_cache(load_cache(targs.cache_path()))
        card["evaluation"]["rooftop-test"]["oracle"] = orc
        e_a = card["evaluation"]["rooftop-test"]["adaptive"]["metrics"]["E"]
        card["acceptance"]["gap_to_oracle_E_m"] = e_a - orc["E"]
        write_card(actor, card)
        print(json.dumps(orc))
        return 0
    if args.cache_only or args.baselines:
        t0 = time.perf_counter()
        cache = get_or_build_cache(targs.cache_spec(), progress)
        print(f"cache {targs.cache_path()}: {cache.meta.get('steps')} steps "
              f"({time.perf_counter() - t0:.1f} s)")
        if args.baselines:
            res = build_baselines(cache, make_tracker_factory(cache.step_rate_hz),
                                  Path(args.artifacts), reward_error=targs.reward_error)
            print(json.dumps(res, indent=2))
        return 0
    out = run_one(targs, progress)
    info = json.loads((out / "run.json").read_text())
    print(f"trained seed {targs.seed} in {info['train_wall_s']:.1f} s "
          f"(cache {info['cache_load_or_build_s']:.1f} s): final reward/step "
          f"{info['final_reward_per_step']:.4f}, E {info['final_E_m']:.3f} m, "
          f"W {info['final_W_s']:.3f} s -> {out}")
    return 0


def policy_main(argv: list[str] | None = None) -> int:
    """`cuas train policy ARGV` without the dispatcher (tests, `python -m`)."""
    parser = argparse.ArgumentParser(prog="cuas train policy",
                                     description="stage III PPO policy (models.train_policy)")
    add_policy_arguments(parser)
    return run_policy(parser.parse_args(argv))
