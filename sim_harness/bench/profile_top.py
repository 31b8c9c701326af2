"""Top entries of a py-spy profile: `python -m sim_harness.bench.profile_top RAW [--under F]`.

RAW is what `py-spy record -f raw -o RAW -- CMD` writes: one collapsed stack per line,
"frame;frame;...;frame COUNT", each frame "function (file:line)". Printed: the functions
with the most samples inclusive (anywhere on the stack) and self (the innermost frame),
as a percentage of the samples under `--under` (a function name that must be on the
stack, e.g. `Pipeline.push`; default: every sample), lines merged per function.
The tables in docs/performance.md are this script's output.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import Counter
from pathlib import Path

_FRAME = re.compile(r"^(?P<fn>.*?) \((?P<file>[^():]*?)(?::\d+)?\)$")


def _function(frame: str) -> str:
    """'name (path/file.py:12)' -> 'name (file.py)': one entry per function, not per line."""
    m = _FRAME.match(frame.strip())
    if m is None:
        return frame.strip()
    return f"{m['fn']} ({m['file'].rsplit('/', 1)[-1]})"


def top_entries(lines: list[str], under: str | None = None, n: int = 15,
                ) -> tuple[int, list[tuple[str, int]], list[tuple[str, int]]]:
    """Collapsed stacks -> (total samples, top n inclusive, top n self) as (function, count)."""
    inclusive: Counter[str] = Counter()
    self_: Counter[str] = Counter()
    total = 0
    for line in lines:
        stack, _, count = line.rstrip("\n").rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = [_function(f) for f in stack.split(";")]
        if under is not None:
            hit = [i for i, f in enumerate(frames) if f.split(" (")[0] == under]
            if not hit:
                continue
            frames = frames[hit[0]:]
        k = int(count)
        total += k
        for f in set(frames):
            inclusive[f] += k
        self_[frames[-1]] += k
    return total, inclusive.most_common(n), self_.most_common(n)


def format_top(total: int, inclusive: list[tuple[str, int]], self_: list[tuple[str, int]],
               ) -> str:
    """Two markdown tables (inclusive, self) with percentages of `total`."""
    out = [f"{total} samples", "", "| inclusive % | function |", "|---:|---|"]
    out += [f"| {100 * k / max(total, 1):.1f} | `{f}` |" for f, k in inclusive]
    out += ["", "| self % | function |", "|---:|---|"]
    out += [f"| {100 * k / max(total, 1):.1f} | `{f}` |" for f, k in self_]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_harness.bench.profile_top",
                                description=(__doc__ or "").split("\n")[0])
    p.add_argument("raw", type=Path, help="py-spy raw (collapsed stacks) output")
    p.add_argument("--under", default=None, help="only samples with this function on the stack")
    p.add_argument("-n", type=int, default=15, help="entries per table")
    args = p.parse_args(argv)
    if not args.raw.is_file():
        print(f"profile_top: error: {args.raw} does not exist", file=sys.stderr)
        return 2
    total, inc, slf = top_entries(args.raw.read_text().splitlines(), args.under, args.n)
    print(format_top(total, inc, slf))
    return 0


if __name__ == "__main__":
    sys.exit(main())
