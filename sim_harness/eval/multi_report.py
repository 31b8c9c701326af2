"""The several-drones section of `cuas report`: the "mot" and "direction" blocks as tables,
the goals, and one multi-target figure per benchmark.

Inputs: every metrics.json under the `cuas eval` output whose cells have a "mot" block of
two or more drones: site sets of several drones (sim_harness.eval.site_eval: rooftop-test-
tri3-pair, -trio, rooftop-val-tri3-pair) and single-array sets (sim_harness.eval.multi_eval:
rooftop-test-pair, rooftop-val-pair). Full sets first, then --quick ones.

Per benchmark: a table of the mot block per cell (GOSPA c = 5 m, p = 2 and its parts in
m^2; per-drone E, m, and detect; confirmed ghost tracks; id switches; swap events (an
exchange of two drones' tracks counted once); fragmentations), for a single-array set a
table of the direction block per cell and drone, the goals with the measured value of
every cell, and a figure (sim_harness.eval.site_figures.plot_mot) of the cell with the
lowest mean GOSPA on its first session.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from adapters.site_session import is_site_session, read_site_session
from sim_harness.eval.site_figures import plot_mot

MOT_GOALS: dict[str, tuple[tuple[str, str, float], ...]] = {
    "rooftop-test-tri3-pair": (("E", "<=", 0.5), ("detect", ">=", 0.9),
                               ("false_tracks", "<=", 0)),
}
"""Goals on the mot block: (key, comparison, bound); per-drone keys (E, detect) must hold
for every drone."""
DIRECTION_GOALS: dict[str, tuple[tuple[str, str, float], ...]] = {
    "rooftop-test-pair": (("dir_median_sep_deg", "<=", 2.0),),
}
"""Goals on the direction block (every drone)."""


def load_multi_evals(eval_dir: Path) -> dict[str, dict[str, Any]]:
    """BENCH or BENCH-quick -> metrics.json of every set of several drones under eval_dir."""
    found: dict[str, dict[str, Any]] = {}
    for mj in sorted(Path(eval_dir).glob("*/metrics.json")):
        doc = json.loads(mj.read_text())
        several = any(len((e.get("mot") or {}).get("E", [])) > 1
                      for e in doc.get("cells", {}).values())
        if not (doc.get("multi_drone") or several):
            continue
        doc["_dir"] = str(mj.parent)
        found[mj.parent.name] = doc
    return dict(sorted(found.items(), key=lambda kv: (kv[1]["quick"], kv[0])))


def _f(v: Any, fmt: str = ".2f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v, fmt)


def _list(values: list[Any], fmt: str) -> str:
    return " / ".join(_f(v, fmt) for v in values)


def mot_table(doc: dict[str, Any]) -> str:
    """Markdown table of the cells' mot blocks."""
    lines = ["| cell | GOSPA (m) | loc (m²) | missed (m²) | false (m²) | E per drone (m) | "
             "detect per drone | ghost tracks | id switches | swap events | fragmentations |",
             "|" + "---|" * 11]
    for name, e in doc["cells"].items():
        mot = e.get("mot")
        if e["status"] != "ok" or not mot:
            if e.get("policy") != "constant":
                lines.append(f"| {name} | {e['status']}: {e.get('reason', 'no mot block')} |")
            continue
        lines.append(f"| {name} | {_f(mot['gospa_mean'])} | {_f(mot['loc_m2'])} | "
                     f"{_f(mot['missed_m2'])} | {_f(mot['false_m2'])} | "
                     f"{_list(mot['E'], '.2f')} | {_list(mot['detect'], '.3f')} | "
                     f"{mot['false_tracks']} | {mot['id_switches']} | {mot['id_swap_events']} | "
                     f"{mot['fragmentations']} |")
    return "\n".join(lines)


def direction_table(doc: dict[str, Any]) -> str:
    """Markdown table of the cells' direction blocks, one row per (cell, drone)."""
    lines = ["| cell | drone | direction median (deg) | detect | median when >= "
             f"{doc.get('separated_deg', 15):g} deg apart | detect then | steps then | "
             "range error median (m) | relative |", "|" + "---|" * 9]
    for name, e in doc["cells"].items():
        d = e.get("direction")
        if e["status"] != "ok" or not d:
            continue
        for i in range(len(d["dir_detect"])):
            lines.append(f"| {name} | {i} | {_f(d['dir_median_deg'][i])} | "
                         f"{_f(d['dir_detect'][i], '.3f')} | {_f(d['dir_median_sep_deg'][i])} | "
                         f"{_f(d['dir_detect_sep'][i], '.3f')} | {d['sep_steps'][i]} | "
                         f"{_f(d['range_median_m'][i])} | {_f(d['range_rel_median'][i])} |")
    return "\n".join(lines)


def _holds(v: Any, op: str, bound: float) -> bool:
    if v is None or not math.isfinite(float(v)):
        return False
    return float(v) <= bound if op == "<=" else float(v) >= bound


def goal_lines(doc: dict[str, Any]) -> list[str]:
    """One line per (goal, cell): the measured value(s) and held or missed."""
    b = doc["benchmark"]
    out = []
    for block, goals in (("mot", MOT_GOALS.get(b, ())), ("direction", DIRECTION_GOALS.get(b, ()))):
        for key, op, bound in goals:
            for name, e in doc["cells"].items():
                blk = e.get(block)
                if e["status"] != "ok" or not blk:
                    continue
                v = blk[key]
                vals = v if isinstance(v, list) else [v]
                held = all(_holds(x, op, bound) for x in vals)
                each = " (every drone)" if isinstance(v, list) else ""
                out.append(f"- {key} {op} {bound:g}{each}: {name} {_list(vals, '.3g')} — "
                           f"{'holds' if held else 'missed'}")
    return out


def array_positions(manifest: dict[str, Any], session: str
                    ) -> dict[str, tuple[float, float]] | None:
    """id -> (east, north) m of a site session's arrays (its placements), from the
    manifest's session directory; None for a single-array session or one not on disk."""
    dirs = dict(zip(manifest.get("sessions", []), manifest.get("session_dirs", []),
                    strict=False))
    d = Path(dirs.get(session, ""))
    if not d.is_dir() or not is_site_session(d):
        return None
    site = read_site_session(d, load_audio=False)
    return {p.array_id: (p.east_m, p.north_m) for p in site.placements}


def best_cell(doc: dict[str, Any]) -> str | None:
    """The cell with the lowest mean GOSPA."""
    ok = {n: e["mot"]["gospa_mean"] for n, e in doc["cells"].items()
          if e["status"] == "ok" and e.get("mot") and e["mot"]["gospa_mean"] is not None}
    return min(ok, key=lambda n: ok[n]) if ok else None


def build_multi_section(eval_dir: Path, out_dir: Path, command: str
                        ) -> tuple[list[str], list[Path]]:
    """(Markdown lines, figure paths under out_dir/img) for every set of several drones."""
    md: list[str] = []
    figs: list[Path] = []
    for b, doc in load_multi_evals(eval_dir).items():
        man_p = Path(doc["_dir"]) / "manifest.json"
        man = json.loads(man_p.read_text()) if man_p.is_file() else {}
        kind = ("one array" if doc.get("multi_drone") else "site, fused tracks")
        md += [f"### {doc['benchmark']}{' (quick)' if doc['quick'] else ''} ({kind})", "",
               f"`{man.get('command') or command}` at commit `{man.get('commit', '?')}`; "
               f"{len(doc['sessions'])} sessions; {doc['aggregation']}.", "",
               "Every confirmed track against every drone:", "", mot_table(doc), ""]
        if doc.get("multi_drone"):
            md += [f"Direction from the array (a track matched to a drone within "
                   f"{doc.get('direction_cutoff_deg', 7.5):g} deg):", "",
                   direction_table(doc), ""]
        gl = goal_lines(doc)
        if gl:
            md += ["Goals:", "", *gl, ""]
        best = best_cell(doc)
        if best is not None and doc["sessions"]:
            sess = doc["sessions"][0]
            fused = Path(doc["_dir"]) / "runs" / doc["cells"][best]["cell_id"] / sess / "fused"
            if (fused / "mot.npz").is_file():
                png = Path(out_dir) / "img" / f"mot_{b}.png"
                plot_mot(fused, png, title=f"{b}: {best}, {sess[:40]}",
                         arrays=array_positions(man, sess))
                figs.append(png)
                md += [f"![several drones {b}](img/{png.name})", "",
                       f"*{b}, {best}, first session: every drone's truth (black) and every "
                       "confirmed track (a colour per id) in plan view, and the GOSPA per "
                       "step (c = 5 m: one missed drone alone is 3.5 m).*", ""]
    return md, figs


def write_multi_results(eval_dir: Path, out_dir: Path, command: str) -> Path | None:
    """OUT/multi_target_results.md (and OUT/img/mot_*.png); None without any set of several
    drones under eval_dir."""
    md, _ = build_multi_section(eval_dir, out_dir, command)
    if not md:
        return None
    head = ["# Several drones: multi-target results", "",
            f"Generated by `{command}` from the `cuas eval` outputs in `{eval_dir}`; do not "
            "edit by hand. Metrics: sim_harness/eval/mot_metrics.py (GOSPA, order 2, "
            "alpha 2, cut-off 5 m; a drone counts at the steps it is present), pooled over "
            "every step of every session (sim_harness/eval/mot_eval.py); one-array "
            "direction figures: sim_harness/eval/multi_eval.py. Drone i is the i-th drone "
            "of each session's config.", ""]
    out = Path(out_dir) / "multi_target_results.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(head + md).rstrip() + "\n")
    return out
