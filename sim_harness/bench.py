"""`make bench` / `cuas bench`: every performance figure of the project in one run.

Each area contributes a function returning `list[BenchRow]`, registered in
`SUITES` as "module:function" (imported lazily, so one suite's extra
dependency does not stop the others). Each row carries its baseline measured
in the same run, so the ratio means something on a noisy machine: we quote
medians and ratios, never a single timing.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path


@dataclass(frozen=True)
class BenchRow:
    """One figure.

    Attributes:
        suite: area (e.g. "sim", "aacs").
        name: what was measured.
        value: the figure.
        unit: its unit (e.g. "ms", "x realtime").
        baseline_name: what it is compared against ("" if none).
        baseline_value: the baseline measured in the same run (NaN if none).
        goal: the goal in words (e.g. "< 0.3 ms").
        met: whether the goal holds (None when there is no goal).
    """

    suite: str
    name: str
    value: float
    unit: str
    baseline_name: str = ""
    baseline_value: float = float("nan")
    goal: str = ""
    met: bool | None = None

    @property
    def ratio(self) -> float:
        """baseline / value for times (higher is better for the candidate)."""
        if self.baseline_value != self.baseline_value or self.value == 0:
            return float("nan")
        return self.baseline_value / self.value


# suite name -> "module:function"; each function takes `quick: bool` and returns list[BenchRow]
SUITES: dict[str, str] = {
    "core": "gcs_plugin.bench_core:bench",
    "mavlink": "gcs_plugin.mavlink_bench:bench",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", action="append", choices=sorted(SUITES) or None,
                        help="run only this suite (repeatable); default: all")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")


def _fmt(v: float) -> str:
    if v != v:
        return "-"
    return f"{v:.4g}"


def run(args: argparse.Namespace) -> int:
    names = args.suite or list(SUITES)
    rows: list[BenchRow] = []
    for name in names:
        mod_name, fn_name = SUITES[name].split(":")
        t0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        fn = getattr(importlib.import_module(mod_name), fn_name)
        rows.extend(fn(quick=bool(args.quick)))
        print(f"[bench] {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    header = f"{'suite':<8} {'figure':<52} {'value':>10} {'unit':<12} {'baseline':<34} " \
             f"{'base':>10} {'ratio':>7}  goal"
    print(header)
    print("-" * len(header))
    for r in rows:
        met = "" if r.met is None else ("  ok" if r.met else "  MISSED")
        print(f"{r.suite:<8} {r.name:<52} {_fmt(r.value):>10} {r.unit:<12} {r.baseline_name:<34} "
              f"{_fmt(r.baseline_value):>10} {_fmt(r.ratio):>7}  {r.goal}{met}")
    if args.json is not None:
        args.json.write_text(json.dumps([asdict(r) | {"ratio": r.ratio} for r in rows], indent=2))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(prog="cuas bench", description="performance figures")
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
