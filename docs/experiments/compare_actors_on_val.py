"""Compare actors (or any policy specs) on validation benchmarks with exact windows.

Used to choose between actors trained on different training caches, on validation only:
mean reward r_k of the paper (and E, the chosen W) per benchmark, through
`models.finalize_policy.evaluate_policy` (`cuas replay` of every session, the shipped
localizer).

    .venv/bin/python docs/experiments/compare_actors_on_val.py \
        --candidate nominal=runs/xf_art/actor.onnx --candidate levels=runs/lvl_art/actor.onnx \
        --benchmark rooftop-val --benchmark rooftop-val-levels --out runs/val_select.json

A candidate is NAME=ACTOR.onnx (its card beside it) or NAME=SPEC for another policy
(e.g. imitation:models/artifacts/imitation.onnx). Only validation benchmarks are accepted.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from models.finalize_policy import evaluate_policy  # noqa: E402
from models.train_policy import PolicyTrainArgs  # noqa: E402

VAL_BENCHMARKS = ("rooftop-val", "rooftop-val-levels", "rooftop-val-rot", "rooftop-val-types")


def parse_candidate(text: str) -> tuple[str, str]:
    """NAME=PATH_OR_SPEC -> (name, policy spec)."""
    name, sep, what = text.partition("=")
    if not sep or not name or not what:
        raise argparse.ArgumentTypeError(f"candidate {text!r} is not NAME=ACTOR.onnx or NAME=SPEC")
    if what.endswith(".onnx") and ":" not in what:
        if not Path(what).is_file():
            raise argparse.ArgumentTypeError(f"actor {what} does not exist")
        what = f"adaptive:{what}"
    return name, what


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--candidate", type=parse_candidate, action="append", required=True,
                    help="NAME=ACTOR.onnx or NAME=POLICY_SPEC (repeatable)")
    ap.add_argument("--benchmark", action="append", choices=VAL_BENCHMARKS, required=True,
                    help="validation benchmark (repeatable)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel replays (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    ns = ap.parse_args(argv)
    args = PolicyTrainArgs()
    jobs = [(b, name, spec) for name, spec in ns.candidate for b in ns.benchmark]
    out: dict[str, dict[str, dict[str, float | str]]] = {}
    with ProcessPoolExecutor(max(1, ns.jobs)) as pool:
        futs = [pool.submit(evaluate_policy, b, spec, args,
                            Path("runs/eval_select") / name, 1.0, False)
                for b, name, spec in jobs]
        for (b, name, spec), fut in zip(jobs, futs, strict=True):
            r = fut.result()
            row: dict[str, float | str] = {
                "spec": spec, "reward": r["reward"], "E": r["metrics"]["E"],
                "W_mean": r["W_policy_mean"], "W_std": r["W_policy_std"],
                "steps_present": r["steps_present"]}
            out.setdefault(name, {})[b] = row
            print(f"{name:>12s} {b:20s} reward {r['reward']:.4f}  E {r['metrics']['E']:.3f} m  "
                  f"W {r['W_policy_mean']:.3f} +- {r['W_policy_std']:.3f} s", flush=True)
    if ns.out:
        ns.out.parent.mkdir(parents=True, exist_ok=True)
        ns.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
