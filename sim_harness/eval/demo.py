"""`make demo`: simulate a held-out rooftop flight and run the closed loop on it.

Steps (each printed as it runs):
1. simulate 40 s of the Avata flight (a `rooftop-test` flight, never trained on)
   heard by the `mmaud-rig` array on the `rooftop` scene, into out/demo/session;
2. replay it with the classical localizer at a fixed 1.0 s window, with and without
   range from the roof reflection (the roof 1.5 m below the array, from meta.toml), and
   with the reflection and its own PPO window controller (models/artifacts/refl_actor.onnx);
3. replay it with the shipped ONNX models: the adaptive PPO policy and the
   Mamba localizer at a fixed 1.0 s window, when `models/artifacts/` has them;
4. print the paper's metrics (Table I columns) of every run side by side, and beside
   them what the user receives (sim_harness.eval.metrics): E_trk (confirmed track vs truth
   at t_k), E_cue (the cue as emitted, predicted to t_out, vs truth at t_out), detect
   (fraction of drone-present steps with a confirmed track) and false_s (seconds of
   confirmed track with no drone within 15 m).

Usage: `python -m sim_harness.eval.demo [--out DIR] [--duration S]`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from adapters.session import write_session
from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER
from gcs_plugin.artifacts import ACTOR_ONNX, LOCALIZER_ONNX, REFL_ACTOR_ONNX
from sim_harness.eval.metrics import CueMetrics, Metrics, format_table
from sim_harness.eval.replay import replay_session
from sim_harness.world.simulate import SimConfig, simulate_session


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_harness.eval.demo",
                                description=(__doc__ or "").split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    p.add_argument("--duration", type=float, default=40.0, help="session length, s")
    p.add_argument("--start", type=float, default=60.0, help="flight time to start at, s")
    args = p.parse_args(argv)
    if args.duration < 5.0:
        print("demo: error: --duration must be at least 5 s", file=sys.stderr)
        return 2
    cfg = SimConfig(scene="rooftop", array="mmaud-rig", drone="avata", trajectory="mmaud:Avata",
                    start_s=args.start, duration_s=args.duration, seed=200)
    sdir = args.out / "session"
    t0 = time.perf_counter()
    print(f"[demo] simulating {cfg.duration_s:g} s of {cfg.trajectory} ({cfg.drone}, "
          f"{cfg.scene}, {cfg.array}) -> {sdir}", flush=True)
    write_session(simulate_session(cfg, progress=True), sdir)
    print(f"[demo] simulated in {time.perf_counter() - t0:.1f} s", flush=True)
    runs: list[tuple[str, str, str]] = [
        ("classical fixed 1.0 s", "classical", "fixed:1.0"),
        ("classical+refl 1.0 s", REFLECTION_LOCALIZER, "fixed:1.0")]
    if REFL_ACTOR_ONNX.is_file():
        runs.append(("classical+refl PPO", REFLECTION_LOCALIZER,
                     f"adaptive:{REFL_ACTOR_ONNX}"))
    have_loc = LOCALIZER_ONNX.is_file()
    have_actor = ACTOR_ONNX.is_file()
    if have_loc:
        runs.append(("mamba fixed 1.0 s", "onnx", "fixed:1.0"))
        if have_actor:
            runs.insert(0, ("mamba adaptive (PPO)", "onnx", "adaptive"))
    rows: dict[str, Metrics] = {}
    cues: dict[str, CueMetrics] = {}
    for name, loc, pol in runs:
        t1 = time.perf_counter()
        out = args.out / "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name)
        res = replay_session(sdir, policy_spec=pol, alpha=1.0, localizer_name=loc, out_dir=out,
                             progress=True)
        if res.metrics is not None:
            rows[name] = res.metrics
        if res.cue_metrics is not None:
            cues[name] = res.cue_metrics
        first = res.first_confirmed_t()
        print(f"[demo] {name}: {len(res.steps)} steps in {time.perf_counter() - t1:.1f} s, "
              f"first confirmed at t={first if first is None else round(first, 2)} s, "
              f"tracks -> {res.tracks_csv}", flush=True)
    if not have_loc or not have_actor:
        print("[demo] note: models/artifacts lacks "
              + ", ".join(n for n, h in (("localizer.onnx", have_loc), ("actor.onnx", have_actor))
                          if not h) + "; those runs were left out", flush=True)
    print()
    print(format_table(rows, cues))
    return 0


if __name__ == "__main__":
    sys.exit(main())
