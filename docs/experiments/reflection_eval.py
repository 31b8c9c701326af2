"""Experiment: per-window E of the classical localizer with and without range from the ground
reflection (gcs_plugin.acoustic.reflection_ranging), and its sensitivity to the speed of sound.

For each session of a benchmark, windows of W s centred on every STRIDE-th truth row
(models.eval_localizer.eval_windows, as the localizer card's tables), the classical
localizer as shipped (models/artifacts/classical.json: level range, range calibration) and
the same with the reflecting plane and air temperature of the session's meta.toml; then at
W = 1 s with the temperature off by +-1.7 degC (c off by about +-1 m/s) and with the
plane's height off by +-0.1 m.

    .venv/bin/python docs/experiments/reflection_eval.py rooftop-test 30
    .venv/bin/python docs/experiments/reflection_eval.py carpark-test 30
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from adapters.session import read_session
from gcs_plugin.acoustic.reflection_ranging import ReflectorSite, site_from_scene, speed_of_sound
from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER, LocalizerSpec, make_localizer
from models.eval_localizer import eval_windows
from sim_harness.world.benchmarks import materialize_benchmark

WINDOWS = (0.1, 0.23, 0.5, 1.0, 2.0)


def main(argv: list[str]) -> None:
    bench, stride = argv[1], int(argv[2]) if len(argv) > 2 else 30
    if bench.endswith("-train") or "train" in bench:
        raise SystemExit("report on validation or test benchmarks, not training ones")
    dirs = materialize_benchmark(bench, Path("data_cache"))
    keys = ("level", "refl", "c-1", "c+1", "z-0.1", "z+0.1")
    err: dict[str, dict[float, list[float]]] = {k: {w: [] for w in WINDOWS} for k in keys}
    for d in dirs:
        s = read_session(d)
        site = site_from_scene(s.scene)
        assert site is not None, f"{d} records no reflecting plane"
        t = float(s.scene["scene_params"]["temp_c"])
        locs = {"level": make_localizer("classical", s.geometry, full_scale_pa=s.full_scale_pa,
                                        c=site.speed_of_sound_m_s),
                "refl": make_localizer(LocalizerSpec(REFLECTION_LOCALIZER, reflector=site),
                                       s.geometry, full_scale_pa=s.full_scale_pa)}
        for k, dt in (("c-1", -1.7), ("c+1", 1.7)):
            wrong = ReflectorSite(site.plane_z_m, speed_of_sound(t + dt))
            locs[k] = make_localizer(LocalizerSpec(REFLECTION_LOCALIZER, reflector=wrong),
                                     s.geometry, full_scale_pa=s.full_scale_pa)
        for k, dz in (("z-0.1", -0.1), ("z+0.1", 0.1)):
            moved = ReflectorSite(site.plane_z_m + dz, site.speed_of_sound_m_s)
            locs[k] = make_localizer(LocalizerSpec(REFLECTION_LOCALIZER, reflector=moved),
                                     s.geometry, full_scale_pa=s.full_scale_pa)
        for W, win, g in eval_windows(s, WINDOWS, stride):
            for k, loc in locs.items():
                if k not in ("level", "refl") and W != 1.0:
                    continue
                err[k][W].append(float(np.linalg.norm(loc.localize(win, 1.0) - g)))
    print(f"{bench}, stride {stride}, {len(dirs)} sessions; mean E (median) m per W")
    print("| localizer | " + " | ".join(f"{w:g} s" for w in WINDOWS) + " |")
    print("|---|" + "---|" * len(WINDOWS))
    for k, label in (("level", "classical (level range, as shipped)"),
                     ("refl", "classical + ground reflection"),
                     ("c-1", "  + reflection, air temp -1.7 degC"),
                     ("c+1", "  + reflection, air temp +1.7 degC"),
                     ("z-0.1", "  + reflection, plane 0.1 m lower than it is"),
                     ("z+0.1", "  + reflection, plane 0.1 m higher than it is")):
        cells = [f"{np.mean(v):.2f} ({np.median(v):.2f})" if v else "" for v in
                 (err[k][w] for w in WINDOWS)]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("windows per W:", {f"{w:g}": len(err['level'][w]) for w in WINDOWS})


if __name__ == "__main__":
    main(sys.argv)
