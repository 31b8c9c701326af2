"""`cuas eval`: each --benchmark to the evaluation that scores its kind of set.

- single-array sets of one drone (rooftop-test, carpark-test, rooftop-val):
  sim_harness.eval.evaluate (Table I and the cue metrics per cell);
- site sets (rooftop-test-tri3, ..., the -pair and -trio site sets): sim_harness.eval.site_eval
  (every array, then the fusion; a "mot" block per cell);
- single-array sets of several drones (evaluate.MULTI_DRONE_BENCHMARKS: rooftop-test-pair,
  rooftop-val-pair): sim_harness.eval.multi_eval (the array's tracks vs every drone, in 3D
  and in direction).

One --out for all of them (OUT/BENCH[-quick] each, resumed).
"""

from __future__ import annotations

import argparse

from adapters.output_dir import prepare_output_dir
from sim_harness.eval import site_eval
from sim_harness.eval.evaluate import MULTI_DRONE_BENCHMARKS, is_eval_output
from sim_harness.eval.multi_eval import run_benchmarks


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`cuas eval`'s arguments (sim_harness.eval.evaluate's)."""
    site_eval.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run every --benchmark; 1 if a cell of any of them failed."""
    multi = [b for b in dict.fromkeys(args.benchmark) if b in MULTI_DRONE_BENCHMARKS]
    rest = [b for b in dict.fromkeys(args.benchmark) if b not in MULTI_DRONE_BENCHMARKS]
    rc = site_eval.run(argparse.Namespace(**{**vars(args), "benchmark": rest})) if rest else 0
    if not multi:
        return rc
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    prepare_output_dir(args.out, "eval", args.force, resumable=True, is_own=is_eval_output)
    return 1 if run_benchmarks(args, multi) or rc else 0
