"""`cuas sim`: write one simulated session directory, or a site session of several arrays.

    cuas sim --scene rooftop --array mmaud-rig --drone mavic2 \\
        --trajectory mmaud:Mavic2 --start 30 --duration 20 --seed 1 --out sessions/demo
    cuas sim --layout triangle-3 --drone avata --trajectory mmaud:Avata --duration 20 \\
        --clock-offset b=0.020 --out sessions/site

`--layout single` (the default) writes the single-array session it always has, byte for
byte; any other layout (a preset of sim_harness.world.layouts or a site.toml path) writes
a site session (adapters.site_session) whose arrays are the layout's, so `--array` and
`--array-id` do not apply to it (other than their defaults, they are an error).
`--clock-offset ID=SECONDS` (repeatable) records array ID's clock as that far off
(sim_harness.world.site_sim).

Several drones: `--drone`/`--trajectory` given more than once (matched in order; `--start`
once for every drone or once per drone), or `--scenario FILE` (sim_harness.world.scenario:
each drone's profile, trajectory, start, level and rotation). Every drone's sound is summed
into the one session (single array or site); truth.csv then has a `drone` column. One drone
writes the one-drone session it always has, byte for byte.

    cuas sim --drone avata --trajectory mmaud:Avata --drone m300 --trajectory mmaud:M300 \\
        --duration 30 --out sessions/pair
    cuas sim --layout triangle-3 --scenario pair.toml --duration 30 --out sessions/site-pair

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
from adapters.site_session import read_site_session
from sim_harness.world.layouts import LAYOUTS, get_layout
from sim_harness.world.scenario import load_scenario, with_drones
from sim_harness.world.scenes import SCENES
from sim_harness.world.simulate import DroneSpec, SimConfig, simulate_session
from sim_harness.world.site_sim import write_simulated_site
from sim_harness.world.sources import DRONE_PROFILES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default="rooftop", choices=sorted(SCENES))
    parser.add_argument("--array", default="mmaud-rig", choices=sorted(ARRAY_PRESETS),
                        help="array preset (geometry) (default %(default)s; --layout single "
                             "only)")
    parser.add_argument("--array-id", default="rig1",
                        help="the array's id in meta.toml, the name `cuas publish` and "
                             "site.toml know it by (default %(default)s, the id of `cuas "
                             "config example`; --layout single only)")
    parser.add_argument("--layout", default="single", metavar="NAME|PATH",
                        help=f"where the arrays stand: {', '.join(LAYOUTS)} or a site.toml "
                             "whose [[arrays]] place them (default %(default)s: one session; "
                             "any other writes a site session of every array)")
    parser.add_argument("--clock-offset", action="append", default=[], metavar="ID=SECONDS",
                        help="record array ID's clock as SECONDS off (its utc_start shifted, "
                             "audio unchanged); repeatable; a layout of several arrays only")
    parser.add_argument("--drone", action="append", default=None, choices=sorted(DRONE_PROFILES),
                        help="drone profile (default mavic2); repeat for several drones, "
                             "each matched with the --trajectory of the same position")
    parser.add_argument("--trajectory", action="append", default=None,
                        help="mmaud:NAME | csv:PATH | synthetic:{hover,pass,orbit,approach} | none "
                             "(default mmaud:Mavic2); repeatable, one per --drone")
    parser.add_argument("--start", action="append", type=float, default=None,
                        help="flight time of sample 0, s (default 0); once for every drone "
                             "or once per drone")
    parser.add_argument("--scenario", type=Path, default=None, metavar="FILE",
                        help="TOML listing the drones ([[drones]] profile, trajectory, start_s, "
                             "level_db, rotate_deg); instead of --drone/--trajectory/--start")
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


def _clock_offsets(specs: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for spec in specs:
        aid, sep, val = spec.partition("=")
        try:
            if not sep or not aid:
                raise ValueError
            out[aid] = float(val)
        except ValueError:
            raise ValueError(f"--clock-offset {spec!r}: expected ID=SECONDS "
                             "(e.g. b=0.020)") from None
    return out


def _run_site(args: argparse.Namespace, cfg: SimConfig, utc_start: Utc | None) -> int:
    if args.array != "mmaud-rig" or args.array_id != "rig1":
        raise ValueError(f"--array/--array-id apply to --layout single only; layout "
                         f"{args.layout!r} names each array's preset and id")
    layout = get_layout(args.layout)
    offsets = _clock_offsets(args.clock_offset)
    ids = [a.placement.array_id for a in layout.arrays]
    for aid in offsets:
        if aid not in ids:
            raise ValueError(f"--clock-offset {aid}=...: layout {layout.name!r} has arrays "
                             f"{', '.join(ids)}")
    prepare_output_dir(args.out, "sim", args.force, sessions_ok=True)
    out = write_simulated_site(cfg, layout, args.out, clock_offsets=offsets,
                               utc_start=utc_start, progress=True)
    site = read_site_session(out, load_audio=False)
    parts = []
    for p in site.placements:
        tr = site.arrays[p.array_id].truth
        rng = "" if tr is None or not tr.present.any() else (
            f" {np.linalg.norm(tr.pos[tr.present], axis=1).min():.1f}-"
            f"{np.linalg.norm(tr.pos[tr.present], axis=1).max():.1f} m")
        parts.append(f"{p.array_id}{rng}")
    dur = np.unique(site.truth.t).size / 10.0 if site.truth is not None else 0.0
    n_drones = "" if cfg.extra_drones == () else f", {1 + len(cfg.extra_drones)} drones"
    print(f"wrote {out}: site session of {len(site.placements)} arrays (layout "
          f"{layout.name}), {dur:.1f} s{n_drones}; range per array: {', '.join(parts)}",
          file=sys.stderr)
    return 0


def _drones(args: argparse.Namespace) -> list[DroneSpec]:
    """The drones the arguments name, in order (see the module docstring)."""
    if args.scenario is not None:
        given = [f"--{k}" for k in ("drone", "trajectory", "start") if getattr(args, k)]
        if given:
            raise ValueError(f"--scenario {args.scenario} lists the drones: drop "
                             f"{', '.join(given)}")
        return list(load_scenario(args.scenario))
    drones = args.drone or ["mavic2"]
    trajs = args.trajectory or ["mmaud:Mavic2"]
    if len(drones) != len(trajs):
        raise ValueError(f"{len(drones)} --drone and {len(trajs)} --trajectory: give one "
                         "--trajectory per --drone (matched in order)")
    starts = args.start or [0.0]
    if len(starts) == 1:
        starts = starts * len(drones)
    if len(starts) != len(drones):
        raise ValueError(f"{len(starts)} --start for {len(drones)} drones: give --start once "
                         "or once per --drone")
    if len(drones) > 1 and "none" in trajs:
        raise ValueError("--trajectory none is a session without a drone; it cannot be one "
                         f"of {len(drones)} drones")
    return [DroneSpec(drone=d, trajectory=t, start_s=s)
            for d, t, s in zip(drones, trajs, starts, strict=True)]


def run(args: argparse.Namespace) -> int:
    cfg = SimConfig(scene=args.scene, array=args.array, duration_s=args.duration,
                    seed=args.seed, fs=args.fs, sample_format=args.sample_format,
                    range_scale=args.range_scale, array_id=args.array_id)
    if args.scenario is None and all(len(getattr(args, k) or [0]) == 1
                                     for k in ("drone", "trajectory", "start")):
        # one drone (trajectory `none` included): the one-drone config as it always was
        cfg = replace(cfg, drone=(args.drone or ["mavic2"])[0],
                      trajectory=(args.trajectory or ["mmaud:Mavic2"])[0],
                      start_s=(args.start or [0.0])[0])
    else:
        cfg = with_drones(cfg, _drones(args))
    utc_start = None if args.utc_start is None else Utc.parse(args.utc_start)
    if args.layout != "single":
        return _run_site(args, cfg, utc_start)
    if args.clock_offset:
        raise ValueError("--clock-offset needs a --layout of several arrays "
                         f"(not single): {', '.join(args.clock_offset)}")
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
          f"{session.fs} Hz {session.sample_format}, "
          f"{'drone' if not cfg.extra_drones else f'{1 + len(cfg.extra_drones)} drones'} "
          f"present {100 * present:.0f} %{rng}",
          file=sys.stderr)
    return 0
