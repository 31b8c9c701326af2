"""Start-up cost of one array's loop against the mic count M: `python -m sim_harness.bench.startup`.

What `cuas run` does when an array's geometry is known (gcs_plugin.app.live.ArrayRunner._build):
build the loop, push W_max of silence through a throw-away copy (warm-up), build it again.
Each M runs in its own process, so the peak RSS (ru_maxrss) is that of one build; the
figure printed is the peak RSS of the child, MiB, and the wall time of the build, s.

The array is a ring of M mics (radius 0.3 m, alternate mics 0.05 m up) at 48 kHz.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time

import numpy as np


def ring(m: int, radius_m: float = 0.3) -> np.ndarray:
    """(M, 3) m: a ring of M mics, alternate ones 0.05 m up (not planar)."""
    a = 2 * math.pi * np.arange(m) / m
    return np.stack([radius_m * np.cos(a), radius_m * np.sin(a),
                     0.05 * (np.arange(m) % 2)], axis=1)


def one(m: int, localizer: str) -> dict[str, float]:
    """Build one array's loop as `cuas run` does; peak RSS MiB and seconds."""
    # deliberately function-local: the suite runs `one` in a fresh child process (--child),
    # so what building the loop imports is part of the peak RSS it reports
    from adapters.types import ArrayGeometry, AudioChunk
    from gcs_plugin.acoustic.reflection_ranging import ReflectorSite
    from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER
    from gcs_plugin.app.config import ArrayConfig, ModelsConfig
    from gcs_plugin.app.live import build_pipeline

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    geom = ArrayGeometry(ring(m), 48000, "rig1")
    models = ModelsConfig(localizer=localizer)
    refl = ReflectorSite(-1.5, 343.0) if localizer == REFLECTION_LOCALIZER else None
    t0 = time.perf_counter()
    warm = build_pipeline(geom, models, 20.0, reflector=refl)
    n = int(warm.w_max * geom.fs) + warm.n_probe
    warm.push(AudioChunk("rig1", 0, 0, 0, geom.fs, np.zeros((m, n), dtype=np.float32)))
    build_pipeline(geom, models, 20.0, reflector=refl)
    dt = time.perf_counter() - t0
    _ = ArrayConfig  # the same import path as cuas run
    return {"M": m, "pairs": m * (m - 1) // 2, "seconds": round(dt, 2),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "rss_before_mib": round(rss0, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mics", type=int, nargs="+", default=[4, 16, 32, 64])
    ap.add_argument("--localizer", default="classical")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child is not None:
        print(json.dumps(one(a.child, a.localizer)))
        return 0
    for m in a.mics:
        out = subprocess.run([sys.executable, "-m", "sim_harness.bench.startup", "--child",
                              str(m), "--localizer", a.localizer], capture_output=True,
                             text=True, check=True)
        print(out.stdout.strip(), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
