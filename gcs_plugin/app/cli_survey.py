"""`cuas survey SESSION --air-temp T`: find the reflecting plane below the array.

Reads a session (a recording by `cuas record`, or a simulated one) with a drone heard in
it, surveys the plane height from the direct x image cross terms (no truth needed,
`gcs_plugin.acoustic.reflector_survey`) and prints the two `site.toml` lines that switch range from
the ground reflection on for that array. Exit status 0 when the windows agree on a plane, 1
when they do not (no drone, only far ones, or no hard surface), 2 on bad input. It cannot
tell a real plane from a structure every window shares: the operator knows whether the
array stands over a hard surface.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from adapters.session import read_session
from gcs_plugin.acoustic.reflector_survey import MIN_AGREEMENT, SurveyResult, survey_reflector


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", type=Path, help="session directory (audio with a drone)")
    parser.add_argument("--air-temp", type=float, required=True, metavar="DEGC",
                        help="air temperature at the site, degC (the survey finds the height "
                             "that goes with it)")
    parser.add_argument("--height-range", type=float, nargs=2, default=(0.3, 5.0),
                        metavar=("LO", "HI"),
                        help="heights of the array above the surface to search, m "
                             "(default 0.3 5.0)")
    parser.add_argument("--start", type=float, default=0.0, help="first second to use")
    parser.add_argument("--duration", type=float, default=None, help="seconds to use")
    parser.add_argument("--plot", type=Path, default=None, help="write the score curve (PNG)")
    parser.add_argument("--json", type=Path, default=None, help="write the result as JSON")


def _plot(res: SurveyResult, path: Path) -> None:
    # function-local (optional heavy dependency): matplotlib (~1 s to import) loads only
    # when a figure is drawn
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(-res.heights_m, res.height_scores, marker=".")
    ax.axvline(-res.plane_z_m, color="C3", ls="--", label=f"{-res.plane_z_m:.2f} m")
    ax.set_xlabel("array height above the reflecting surface (m)")
    ax.set_ylabel("mean cross-term score")
    ax.set_title(f"reflector survey: contrast {res.contrast:.1f}, agreement "
                 f"{res.agreement:.2f}, {res.n_windows} windows, {res.temp_c:g} degC", fontsize=9)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    if not Path(args.session).is_dir():
        raise FileNotFoundError(f"session directory {args.session} does not exist")
    s = read_session(args.session)
    a = int(round(args.start * s.fs))
    b = s.audio.shape[1] if args.duration is None else a + int(round(args.duration * s.fs))
    if not 0 <= a < b <= s.audio.shape[1]:
        raise ValueError(f"--start {args.start} / --duration {args.duration} fall outside the "
                       f"session's {s.audio.shape[1] / s.fs:.1f} s")
    res = survey_reflector(s.audio[:, a:b], s.geometry, temp_c=args.air_temp,
                           height_range_m=tuple(args.height_range), progress=True)
    print(f"{res.n_windows} windows of 0.5 s; best height {-res.plane_z_m:.2f} m above the "
          f"surface at {res.temp_c:g} degC (contrast {res.contrast:.1f}, agreement "
          f"{res.agreement:.2f}; found if the agreement is >= {MIN_AGREEMENT:g})")
    if args.plot is not None:
        _plot(res, args.plot)
        print(f"wrote {args.plot}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "plane_z_m": res.plane_z_m, "temp_c": res.temp_c, "contrast": res.contrast,
            "agreement": res.agreement,
            "found": res.found, "n_windows": res.n_windows,
            "heights_m": np.asarray(res.heights_m).tolist(),
            "height_scores": np.asarray(res.height_scores).tolist()}, indent=2) + "\n")
        print(f"wrote {args.json}")
    if not res.found:
        print("no reflecting plane found: leave reflector_z_m out of site.toml for this array")
        return 1
    print("site.toml, in this array's [[arrays]] table:")
    print(f"reflector_z_m = {res.plane_z_m:.2f}")
    print(f"air_temp_c = {res.temp_c:g}")
    return 0
