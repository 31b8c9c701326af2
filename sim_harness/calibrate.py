"""`cuas train classical`: calibrate the classical localizer's band source level.

It lives in sim_harness (not gcs_plugin) because its default input is a simulated
benchmark (`sim_harness.benchmarks.materialize_benchmark`), and gcs_plugin never
imports the simulator. The fit itself is `gcs_plugin.localizer.calibrate_source_level`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gcs_plugin.localizer import DEFAULT_CALIBRATION_PATH, calibrate_source_level
from sim_harness.benchmarks import materialize_benchmark


def calibrate_main(argv: list[str]) -> int:
    """`cuas train classical [SESSION ...] [--benchmark NAME] [--cache DIR] [--out PATH]`.

    Calibrates the source level on the given session directories, or (default) on every
    session of the benchmark (default rooftop-train, simulated into --cache if missing),
    and writes the JSON (default models/artifacts/classical.json).
    """
    p = argparse.ArgumentParser(prog="cuas train classical",
                                description="calibrate the classical localizer's source level")
    p.add_argument("sessions", nargs="*", type=Path, help="session directories with truth")
    p.add_argument("--benchmark", default="rooftop-train",
                   help="benchmark to use when no session is given (default rooftop-train)")
    p.add_argument("--cache", type=Path, default=Path("data_cache"),
                   help="where benchmark sessions live / are simulated (default data_cache)")
    p.add_argument("--quick", action="store_true", help="the benchmark's short quick sessions")
    p.add_argument("--out", type=Path, default=DEFAULT_CALIBRATION_PATH, help="output JSON")
    args = p.parse_args(argv)
    sessions: list[Path] = list(args.sessions)
    if not sessions:
        sessions = materialize_benchmark(args.benchmark, args.cache, quick=args.quick)
    for s in sessions:
        if not Path(s).is_dir():
            raise FileNotFoundError(f"session directory {s} does not exist")
    cal = calibrate_source_level([Path(s) for s in sessions])
    cal.to_json(args.out)
    print(f"source level {cal.source_level_db:.2f} dB SPL at 1 m in {cal.band_hz[0]:g}-"
          f"{cal.band_hz[1]:g} Hz (spread {cal.spread_db:.2f} dB over {cal.n_steps} windows of "
          f"{len(sessions)} sessions) -> {args.out}")
    return 0
