"""`make bench` / `cuas bench`: every performance figure of the project in one run.

Each area contributes a function returning `list[BenchRow]`, registered in
`SUITES` as "module:function" (imported lazily by name, so one suite's extra
dependency does not stop the others; this table sits at the top of the house, above every
package it names). The row type is sim_harness.bench.rows.BenchRow. Each row carries its
baseline measured in the same run, so the ratio means something on a noisy machine: we quote
medians and ratios, never a single timing.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

from sim_harness.bench.rows import BenchRow

# suite name -> "module:function"; each function takes `quick: bool` and returns list[BenchRow]
SUITES: dict[str, str] = {
    "core": "sim_harness.bench.core:bench",
    "mavlink": "sim_harness.bench.mavlink:bench",
    "live": "sim_harness.bench.live:bench",
    "fusion": "sim_harness.bench.fusion:bench",
    "sim": "sim_harness.bench.sim:bench",
    "ppo": "models.bench_models:bench_ppo",
    "models": "models.bench_models:bench",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", action="append", choices=sorted(SUITES) or None,
                        help="run only this suite (repeatable); default: all")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    parser.add_argument("--arrays", type=int, default=None, metavar="N",
                        help="with --suite live: only N arrays published against one `cuas "
                             "run` (instead of the suite's 1/4/16), with --workers and --seconds")
    parser.add_argument("--workers", default="auto", metavar="K|auto",
                        help="with --arrays: the runner's --workers (default auto)")
    parser.add_argument("--seconds", type=float, default=60.0, metavar="S",
                        help="with --arrays: seconds of publishing (default 60)")


def _fmt(v: float) -> str:
    if v != v:
        return "-"
    return f"{v:.4g}"


def format_rows(rows: list[BenchRow]) -> str:
    """One table of every row: value, baseline measured in the same run, ratio, goal."""
    head = ("suite", "figure", "value", "unit", "baseline", "base", "ratio", "goal")
    body = [(r.suite, r.name, _fmt(r.value), r.unit, r.baseline_name or "-",
             _fmt(r.baseline_value), _fmt(r.ratio),
             r.goal + ("" if r.met is None else (" ok" if r.met else " MISSED")))
            for r in rows]
    widths = [max([len(h)] + [len(b[i]) for b in body]) for i, h in enumerate(head)]
    right = {2, 5, 6}

    def line(cells: tuple[str, ...]) -> str:
        return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    out = [line(head), "-" * len(line(head))]
    out += [line(b) for b in body]
    return "\n".join(out)


def run_suites(names: list[str], quick: bool) -> tuple[list[BenchRow], dict[str, str]]:
    """Run suites by name; a suite that raises is recorded (name -> error), the rest go on."""
    rows: list[BenchRow] = []
    failed: dict[str, str] = {}
    for name in names:
        mod_name, fn_name = SUITES[name].split(":")
        t0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        try:
            fn = getattr(importlib.import_module(mod_name), fn_name)
            got = list(fn(quick=quick))
        except Exception as exc:  # noqa: BLE001 - one broken suite must not hide the others
            failed[name] = f"{type(exc).__name__}: {exc}"
            print(f"[bench] {name} FAILED after {time.perf_counter() - t0:.1f} s: "
                  f"{failed[name]}", file=sys.stderr)
            continue
        rows.extend(got)
        print(f"[bench] {name} done in {time.perf_counter() - t0:.1f} s ({len(got)} rows)",
              file=sys.stderr)
    return rows, failed


def run(args: argparse.Namespace) -> int:
    names = args.suite or list(SUITES)
    if args.arrays is not None:
        if names != ["live"]:
            raise ValueError(f"--arrays {args.arrays}: only with --suite live (got suites "
                             f"{', '.join(names)})")
        if args.arrays < 1 or not args.seconds > 0:
            raise ValueError(f"--arrays {args.arrays} --seconds {args.seconds}: expected a "
                             "positive number of arrays and of seconds")
        workers = args.workers if args.workers == "auto" else int(args.workers)
        from sim_harness.bench.live import bench_one  # lazily, like the suites: start-up time

        rows = bench_one(args.arrays, workers, args.seconds)
        print(format_rows(rows))
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"rows": [asdict(r) | {"ratio": r.ratio}
                                                      for r in rows]}, indent=2,
                                            allow_nan=True) + "\n")
        return 0
    rows, failed = run_suites(names, bool(args.quick))
    print(format_rows(rows))
    missed = [r for r in rows if r.met is False]
    print(f"\n{len(rows)} figures from {len(names) - len(failed)}/{len(names)} suites; "
          f"goals: {sum(r.met is True for r in rows)} met, {len(missed)} missed"
          + (f"; FAILED suites: {', '.join(f'{k} ({v})' for k, v in failed.items())}"
             if failed else ""))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": [asdict(r) | {"ratio": r.ratio} for r in rows],
                                         "failed": failed, "quick": bool(args.quick)},
                                        indent=2, allow_nan=True) + "\n")
    return 1 if failed else 0


def main() -> int:
    parser = argparse.ArgumentParser(prog="cuas bench", description="performance figures")
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
