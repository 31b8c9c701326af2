"""The fusion section of `cuas report`: site benchmarks' tables and the fusion figure.

For every site benchmark in a `cuas eval` output (metrics.json with "site": true; full sets,
then --quick ones), one table: per cell the fused row, then each array alone (pooled over the
benchmark), then the constant predictor and the paper's adaptive row (MMAUD-V1, one array with
a camera-free audio model; passed in by the caller, sim_harness.eval.report); then, except on
the drone-free sets, the fused E per flight kind with each cell's L_t and mean window
(`window_tradeoff.fused_by_kind`). Then the goals
of the site benchmarks, each with the measured value of the best fused cell, and one figure
per benchmark (sim_harness.eval.site_figures) of its best fused cell's first site session.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from sim_harness.eval.site_figures import plot_site_fusion
from sim_harness.eval.window_tradeoff import fused_by_kind

COLS = ("E", "P95", "SR05", "Lt", "E_track", "E_cue", "detect", "false_cue_s")
FUSED_COLS = ("NEES_mean", "NEES_in95", "confirmed_tracks", "E_multi", "E_single")
GOALS: dict[str, tuple[tuple[str, str, float], ...]] = {
    "rooftop-test-tri3": (("E", "<=", 0.25), ("P95", "<=", 0.6), ("SR05", ">=", 90.0),
                          ("E_cue", "<=", 0.5), ("Lt", "<=", 0.15)),
    "carpark-test-quad4": (("E", "<=", 1.0), ("detect", ">=", 0.8)),
    "rooftop-absent-tri3": (("confirmed_tracks", "<=", 0),),
}
"""The site benchmarks' goals: (metric, comparison, bound) on the fused metrics."""


def load_site_evals(eval_dir: Path) -> dict[str, dict[str, Any]]:
    """BENCH or BENCH-quick -> the metrics.json of every site benchmark under eval_dir
    (full sets first, then the quick ones; a full run usually has fewer cells)."""
    found: dict[str, dict[str, Any]] = {}
    for mj in sorted(Path(eval_dir).glob("*/metrics.json")):
        doc = json.loads(mj.read_text())
        if not doc.get("site"):
            continue
        doc["_dir"] = str(mj.parent)
        found[mj.parent.name] = doc
    return dict(sorted(found.items(), key=lambda kv: (kv[1]["quick"], kv[0])))


def _f(v: Any, key: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if key in ("SR05",):
        return f"{v:.1f}"
    if key in ("detect", "NEES_in95"):
        return f"{v:.3f}"
    if key in ("false_cue_s",):
        return f"{v:.1f}"
    if key in ("confirmed_tracks", "steps"):
        return str(int(v))
    return f"{v:.2f}" if key != "Lt" else f"{v:.3f}"


def site_table(doc: dict[str, Any], paper: dict[str, float]) -> str:
    """Markdown table of one site benchmark (module docstring)."""
    cols = (*COLS, *FUSED_COLS)
    head = "| cell | what | " + " | ".join(cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for name, e in doc["cells"].items():
        if e["status"] != "ok":
            lines.append(f"| {name} | {e['status']}: {e.get('reason', '')} |")
            continue
        if e["policy"] == "constant":
            continue
        m = e["metrics"]
        lines.append(f"| **{name}** | **fused** | " + " | ".join(
            f"**{_f(m.get(k), k)}**" for k in cols) + " |")
        for a, am in e.get("arrays", {}).items():
            lines.append(f"| {name} | array {a} alone | " + " | ".join(
                _f(am.get(k), k) if k in COLS else "" for k in cols) + " |")
    for e in doc["cells"].values():
        if e["policy"] == "constant" and e["status"] == "ok":
            m = e["metrics"]
            lines.append("| constant | mean training position | " + " | ".join(
                _f(m.get(k), k) if k in COLS else "" for k in cols) + " |")
    lines.append("| paper (adaptive, MMAUD-V1, one array) | — | " + " | ".join(
        _f(paper.get(k), k) if k in paper else "—" for k in cols) + " |")
    return "\n".join(lines)


def best_cell(doc: dict[str, Any]) -> str | None:
    """The fused cell with the lowest E (the most confirmed-track-free one without a drone)."""
    ok = {n: e for n, e in doc["cells"].items() if e["status"] == "ok" and e["policy"] !=
          "constant"}
    if not ok:
        return None

    def key(n: str) -> tuple[float, float]:
        m = ok[n]["metrics"]
        e = m.get("E")
        return (float(m.get("confirmed_tracks", 0)), 0.0) if doc["benchmark"].startswith(
            "rooftop-absent") else (float(e) if e is not None and math.isfinite(e)
                                    else math.inf, 0.0)

    return min(ok, key=key)


def goal_lines(doc: dict[str, Any]) -> list[str]:
    """One line per goal of the benchmark: held or missed, per fused cell."""
    goals = GOALS.get(doc["benchmark"].removesuffix("-quick"), ())
    out = []
    for key, op, bound in goals:
        for name, e in doc["cells"].items():
            if e["status"] != "ok" or e["policy"] == "constant":
                continue
            v = e["metrics"].get(key)
            held = v is not None and math.isfinite(float(v)) and (
                float(v) <= bound if op == "<=" else float(v) >= bound)
            out.append(f"- {key} {op} {bound:g}: {name} fused {_f(v, key)} — "
                       f"{'holds' if held else 'missed'}")
    return out


def build_site_section(eval_dir: Path, out_dir: Path, paper: dict[str, float],
                       command: str) -> tuple[list[str], list[Path]]:
    """(Markdown lines, figure paths written to out_dir/img) for every site benchmark."""
    evals = load_site_evals(eval_dir)
    md: list[str] = []
    figs: list[Path] = []
    for b, doc in evals.items():
        man_p = Path(doc["_dir"]) / "manifest.json"
        man = json.loads(man_p.read_text()) if man_p.is_file() else {}
        md += [f"### {doc['benchmark']}{' (quick)' if doc['quick'] else ''}", "",
               f"`{man.get('command') or command}` at commit `{man.get('commit', '?')}`; "
               f"{len(doc['sessions'])} site sessions; {doc['aggregation']}; fusion options "
               f"`{json.dumps(doc.get('fusion_options', {}))}`.", "",
               site_table(doc, paper), ""]
        if not b.startswith("rooftop-absent"):
            md += ["Fused E by flight kind (the truth's speed and acceleration, "
                   "`sim_harness.eval.window_tradeoff`), with each cell's L_t and mean window:",
                   "", fused_by_kind(doc["_dir"]), ""]
        gl = goal_lines(doc)
        if gl:
            md += ["Goals:", "", *gl, ""]
        best = best_cell(doc)
        if best is not None and not b.startswith("rooftop-absent") and not doc["quick"]:
            e = doc["cells"][best]
            sess = doc["sessions"][0]
            man_dirs = dict(zip(man.get("sessions", []), man.get("session_dirs", []),
                                strict=False))
            if sess in man_dirs:
                png = Path(out_dir) / "img" / f"fusion_{b}.png"
                plot_site_fusion(Path(doc["_dir"]) / "runs" / e["cell_id"] / sess,
                                 Path(man_dirs[sess]), png, t_span=(0.0, 60.0),
                                 title=f"{b}: {best}, {sess[:40]}")
                figs.append(png)
                md += [f"![fusion {b}](img/{png.name})", "",
                       f"*{b}, {best}: the fused confirmed track (red) over the truth (black) "
                       "in plan view with each array's bearings as rays (every 10th step), "
                       "and the height against time with each array's own estimate; the "
                       "first 60 s.*", ""]
    return md, figs


def write_fusion_results(eval_dir: Path, out_dir: Path, paper: dict[str, float],
                         command: str) -> Path | None:
    """OUT/fusion_results.md (and OUT/img/fusion_*.png) from the site benchmarks of a
    `cuas eval` output; None when it has none."""
    md, _ = build_site_section(eval_dir, out_dir, paper, command)
    if not md:
        return None
    head = ["# Fusion results: site benchmarks", "",
            f"Generated by `{command}` from the `cuas eval` outputs in `{eval_dir}`; do not "
            "edit by hand. Fused rows: the site's fused track (sim_harness/eval/site_eval.py; "
            "E/P95/SR05 score the fused estimate, the primary track's position on scans it "
            "was updated in; E_track/E_cue/detect/false_cue_s the confirmed track; NEES of the "
            "confirmed track, 3 dof, ideal mean 3 and 0.95 in its band; E_multi/E_single: E on "
            "scans where >= 2 / exactly 1 bearing updated the track). Array rows: that array's "
            "own single-array loop against its own truth. Errors m, SR %, times s.", ""]
    out = Path(out_dir) / "fusion_results.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(head + md).rstrip() + "\n")
    return out
