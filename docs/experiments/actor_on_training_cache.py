"""Did PPO learn? An actor's deterministic reward over its whole training cache.

Runs `models.finalize_policy.training_cache_rollouts` (what `cuas train policy --finalize`
puts in the card) for one or more actors: the actor, the constant action (0.5, 0.5) an
untrained actor outputs, and the grid search's best fixed action.

    .venv/bin/python docs/experiments/actor_on_training_cache.py \
        runs/policy/cache_rooftop-train-levels_onnx_crossfit.npz models/artifacts/grid.json \
        models/artifacts/actor.onnx runs/policy_lvl1m/seed0/actor.onnx

The environment uses the default PolicyTrainArgs (the paper's reward weights, the full
state, feature control on): for an ablation actor pass its own settings in code instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from models.finalize_policy import training_cache_rollouts  # noqa: E402
from models.policy_cache import load_cache  # noqa: E402
from models.train_policy import PolicyTrainArgs  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cache", type=Path, help="the training cache .npz")
    ap.add_argument("grid", type=Path, help="grid.json of the same cache (cuas train policy "
                                            "--baselines)")
    ap.add_argument("actors", type=Path, nargs="+", help="actor .onnx files")
    ns = ap.parse_args(argv)
    for p in (ns.cache, ns.grid, *ns.actors):
        if not p.is_file():
            print(f"error: {p} does not exist", file=sys.stderr)
            return 2
    cache = load_cache(ns.cache)
    for actor in ns.actors:
        res = training_cache_rollouts(cache, actor, PolicyTrainArgs(), ns.grid)
        print(f"{actor}: beats every constant: {res['actor_beats_constants']}")
        for name, s in res.items():
            if isinstance(s, dict):
                print(f"  {name:44s} reward {s['reward']:.4f}  E {s['E']:.3f} m  "
                      f"W {s['W']:.3f} +- {s['W_std']:.3f} s  alpha {s['alpha']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
