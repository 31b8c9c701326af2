"""`cuas sim`: write one simulated session directory (issue 2 item 8).

    cuas sim --scene rooftop --array mmaud-rig --drone mavic2 \\
        --trajectory mmaud:Mavic2 --start 30 --duration 20 --seed 1 --out sessions/demo

The same arguments and seed give the same bytes. `--out` must be new or empty,
or an earlier `cuas sim` session with `--force`; a session it did not write
(recorded, imported) is refused even with `--force` (adapters.output_dir).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from adapters.arrays import ARRAY_PRESETS
from adapters.clock import Utc
from adapters.output_dir import prepare_output_dir
from adapters.session import SAMPLE_FORMATS, write_session
from sim_harness.world.scenes import SCENES
from sim_harness.world.simulate import SimConfig, simulate_session
from sim_harness.world.sources import DRONE_PROFILES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default="rooftop", choices=sorted(SCENES))
    parser.add_argument("--array", default="mmaud-rig", choices=sorted(ARRAY_PRESETS),
                        help="array preset (geometry) (default %(default)s)")
    parser.add_argument("--array-id", default="rig1",
                        help="the array's id in meta.toml, the name `cuas publish` and "
                             "site.toml know it by (default %(default)s, the id of `cuas "
                             "config example`)")
    parser.add_argument("--drone", default="mavic2", choices=sorted(DRONE_PROFILES))
    parser.add_argument("--trajectory", default="mmaud:Mavic2",
                        help="mmaud:NAME | csv:PATH | synthetic:{hover,pass,orbit,approach} | none")
    parser.add_argument("--start", type=float, default=0.0, help="flight time of sample 0, s")
    parser.add_argument("--duration", type=float, default=None,
                        help="seconds (default: to the end of the flight; 60 for synthetic/none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fs", type=int, default=48000, help="sample rate, Hz")
    parser.add_argument("--sample-format", default="int16", choices=sorted(SAMPLE_FORMATS))
    parser.add_argument("--range-scale", type=float, default=1.0,
                        help="scale the trajectory about the array origin")
    parser.add_argument("--utc-start", default=None, metavar="RFC3339",
                        help="UTC of sample 0, written to meta.toml [stream] utc_start "
                             "(default 2025-01-01T00:00:00Z, the documented session default)")
    parser.add_argument("--out", type=Path, required=True,
                        help="session directory to write: new or empty; an earlier cuas sim "
                             "session (or another non-empty directory that is not a "
                             "session) only with --force")
    parser.add_argument("--force", action="store_true",
                        help="overwrite an earlier cuas sim session in --out (never a "
                             "recorded or imported session)")


def run(args: argparse.Namespace) -> int:
    cfg = SimConfig(scene=args.scene, array=args.array, drone=args.drone,
                    trajectory=args.trajectory, start_s=args.start, duration_s=args.duration,
                    seed=args.seed, fs=args.fs, sample_format=args.sample_format,
                    range_scale=args.range_scale, array_id=args.array_id)
    utc_start = None if args.utc_start is None else Utc.parse(args.utc_start)
    prepare_output_dir(args.out, "sim", args.force, sessions_ok=True)
    session = simulate_session(cfg, progress=True)
    if utc_start is not None:
        session = replace(session, utc_start=utc_start)
    out = write_session(session, args.out)
    truth = session.truth
    present = 0.0 if truth is None else float(np.mean(truth.present))
    rng = "" if truth is None or not truth.present.any() else (
        f", range {np.linalg.norm(truth.pos[truth.present], axis=1).min():.1f}-"
        f"{np.linalg.norm(truth.pos[truth.present], axis=1).max():.1f} m")
    print(f"wrote {out}: {session.duration_s:.1f} s, {session.geometry.n_mics} mics, "
          f"{session.fs} Hz {session.sample_format}, drone present {100 * present:.0f} %{rng}",
          file=sys.stderr)
    return 0
