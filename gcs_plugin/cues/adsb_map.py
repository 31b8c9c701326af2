"""Render a map (PNG) of the ADSB_VEHICLE track in a cues.tlog over a session's truth.

    python -m gcs_plugin.cues.adsb_map SESSION/replay/cues.tlog SESSION \
        --out docs/img/adsb_map_rooftop.png

Axes are longitude and latitude in degrees (WGS84); the truth (truth.csv,
array frame) is converted with the session's site (gcs_plugin.cues.geo); each
ADSB target (ICAO address) is one colour; the array origin is a triangle.
The title gives the median horizontal distance from each ADSB fix to the truth
at the message's send time t_out (a replay stamps its tlog with the UTC of
t_out on the session's timeline: meta.toml [stream] utc_start, default
2025-01-01T00:00:00Z, + t_out); the fix itself is the estimate at
t_k = t_out - W/2 - L_i, so a moving target adds up to speed x (W/2 + L_i) to that distance.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from adapters.session import read_session
from gcs_plugin.cues.geo import enu_to_geodetic, geodetic_to_enu
from gcs_plugin.cues.mavlink.tlog import read_tlog

__all__ = ["adsb_fixes", "main", "render_map"]


def adsb_fixes(tlog_path: str | Path) -> dict[int, np.ndarray]:
    """ADSB_VEHICLE fixes of a tlog per ICAO address: (F, 4) [tlog time s, lat deg, lon deg,
    alt m AMSL]."""
    per: dict[int, list[list[float]]] = {}
    for t, m in read_tlog(tlog_path, types=["ADSB_VEHICLE"]):
        per.setdefault(int(m.ICAO_address), []).append(
            [t, m.lat * 1e-7, m.lon * 1e-7, m.altitude * 1e-3])
    return {k: np.array(v, dtype=np.float64) for k, v in per.items()}


def render_map(tlog_path: str | Path, session_dir: str | Path, out_png: str | Path,
               epoch_s: float | None = None) -> dict[str, float]:
    """Draw the map; returns figures: n_fixes, median_horizontal_error_m (vs truth at t_out).

    Args:
        tlog_path: cues.tlog of a replay (stamps = epoch_s + t_out).
        session_dir: the session (meta.toml + truth.csv).
        out_png: PNG to write.
        epoch_s: the tlog's time origin, Unix s (default: the session's UTC of sample 0).
    Raises:
        FileNotFoundError / ValueError: missing tlog, no truth, or no ADSB_VEHICLE in the tlog.
    """
    # function-local (optional heavy dependency): matplotlib (~1 s to import) loads only
    # when a figure is drawn
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    session = read_session(session_dir, load_audio=False)
    if session.truth is None:
        raise ValueError(f"{session_dir}: session has no truth.csv to draw")
    fixes = adsb_fixes(tlog_path)
    if not fixes:
        raise ValueError(f"{tlog_path}: no ADSB_VEHICLE messages (no confirmed track?)")
    site, truth = session.site, session.truth
    if epoch_s is None:
        epoch_s = session.utc0.unix_s
    tlat, tlon, _ = enu_to_geodetic(truth.pos, site)
    fig, ax = plt.subplots(figsize=(7.0, 7.5), dpi=120)
    ax.plot(tlon, tlat, "-", color="0.3", lw=1.5, label="truth (truth.csv)")
    errs: list[float] = []
    for i, (icao, f) in enumerate(sorted(fixes.items())):
        ax.plot(f[:, 2], f[:, 1], "o", ms=3.5, color=f"C{i % 10}",
                label=f"ADSB_VEHICLE {icao:06X} ({len(f)} fixes)")
        p = geodetic_to_enu(f[:, 1], f[:, 2], f[:, 3], site).reshape(-1, 3)
        gt = truth.position_at(f[:, 0] - epoch_s).reshape(-1, 3)
        errs.extend(np.hypot(p[:, 0] - gt[:, 0], p[:, 1] - gt[:, 1]).tolist())
    ax.plot([site.lon], [site.lat], "^", color="k", ms=9, label=f"array ({site.name})")
    med = float(np.median(errs))
    ax.set_xlabel("longitude (deg, WGS84)")
    ax.set_ylabel("latitude (deg, WGS84)")
    ax.set_aspect(1.0 / np.cos(np.radians(site.lat)))
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{Path(session_dir).name}: ADSB track over truth\n"
                 f"median horizontal distance to truth at t_out {med:.1f} m "
                 f"({len(errs)} fixes)", fontsize=10)
    from matplotlib.ticker import MaxNLocator  # with pyplot above (optional heavy dependency)

    ax.xaxis.set_major_locator(MaxNLocator(3))
    ax.tick_params(axis="x", labelrotation=20)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return {"n_fixes": float(len(errs)), "median_horizontal_error_m": med}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gcs_plugin.cues.adsb_map",
                                     description="map of a cues.tlog's ADSB track over truth")
    parser.add_argument("tlog", type=Path, help="cues.tlog of a replay")
    parser.add_argument("session", type=Path, help="the replayed session directory")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = parser.parse_args(argv)
    try:
        figs = render_map(args.tlog, args.session, args.out)
    except (ValueError, FileNotFoundError) as exc:
        print(f"adsb_map: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {int(figs['n_fixes'])} ADSB fixes, median horizontal distance "
          f"to truth {figs['median_horizontal_error_m']:.2f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
