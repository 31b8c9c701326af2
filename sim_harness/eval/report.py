"""`cuas report --eval DIR --out DIR`: the paper's tables and figures from a `cuas eval` run.

Writes OUT/results.md and OUT/img/results_*.png (defaults: docs/); site sets also
OUT/fusion_results.md (sim_harness.eval.site_report) and sets of several drones
OUT/multi_target_results.md with OUT/img/mot_*.png (sim_harness.eval.multi_report). The output
depends only on the eval directory (and the model cards it recorded, and
runs/policy for learning curves), so running it twice gives the same bytes.

Tables (each with its provenance: commit, command, model cards):

- Table I analog   rooftop-test: every policy of our model, the classical
                   localizer at fixed windows, the constant predictor.
- Table II analog  carpark-test (zero-shot cross-domain), same rows.
- Table III        E at each fixed window vs the adaptive policy.
- Table IV         state / feature-control ablation (actors found in models/artifacts).
- Table V          policy ablation.
- Centred vs causal windows at 0.23, 1.0 and 2.0 s.
- What the user receives: E beside E_track, E_cue, detect and false_cue_s
  (sim_harness.eval.metrics) for every evaluated cell; Tables I, II and V carry the
  same four columns beside the paper's (the paper has no such figure: "—").

Under each of our rows sits the paper's figure for the same cell (`PAPER_*`,
copied from the paper), so a reader sees both. Numbers are the pooled
metrics of metrics.json, formatted with `DIGITS`; a cell that was not
evaluated or whose artifact is missing says so in the row.
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER
from gcs_plugin.loop.policy import STATE_CUES, StateControl
from sim_harness.eval.evaluate import FIXED_WINDOWS, REPO, load_steps
from sim_harness.eval.multi_report import write_multi_results
from sim_harness.eval.site_report import write_fusion_results

# --------------------------------------------------------------------------------------------
# The paper's numbers. Source: H. Lei, M. Feng, D. Wang, S. Yuan, "Audio-based UAV
# Localization with Adaptive Temporal Correspondence via Reinforcement Learning"
# (../shared/paper/000_77829254a10e5a5b.txt; condensed in ../shared/paper/method.md).
# MMAUD-V1 rooftop (in-domain) unless stated; errors m, times s, SR %.
# --------------------------------------------------------------------------------------------
_T1_KEYS = ("Dx", "Dy", "Dz", "E", "P95", "SR03", "SR05", "Lw", "Li", "Lt")
PAPER_TABLE_I: dict[str, dict[str, float]] = {
    name: dict(zip(_T1_KEYS, vals, strict=True)) for name, vals in {
        "AudioNet": (0.19, 0.43, 0.46, 0.76, 1.72, 18.6, 35.8, 2.0, 0.023, 1.023),
        "VorasNet": (0.28, 0.61, 0.61, 1.06, 2.31, 12.3, 25.4, 1.0, 0.021, 0.521),
        "TAME": (0.11, 0.30, 0.34, 0.55, 1.24, 30.7, 49.6, 1.0, 0.024, 0.524),
        "AAUTE": (0.14, 0.26, 0.25, 0.48, 1.08, 36.5, 56.8, 2.0, 0.018, 1.018),
        "ASDNet (audio+image)": (0.31, 0.69, 0.44, 0.99, 2.12, 13.7, 27.9, 1.0, 0.053, 0.553),
        "AV-PED (audio+image)": (0.31, 0.43, 0.52, 0.87, 1.89, 16.2, 31.7, 1.0, 0.047, 0.547),
        "AV-FDTI (audio+image)": (0.13, 0.23, 0.36, 0.53, 1.17, 33.4, 52.3, 1.0, 0.052, 0.552),
        "Lei et al. (audio+image)": (0.15, 0.16, 0.19, 0.29, 0.69, 68.7, 87.4, 1.0, 0.095,
                                     0.595),
        "AV-DTEC (audio+image)": (0.33, 0.25, 0.27, 0.58, 1.29, 27.8, 46.1, 2.0, 0.086, 1.086),
        "Ours": (0.17, 0.18, 0.12, 0.30, 0.61, 72.6, 89.2, 0.23, 0.021, 0.136),
    }.items()}
"""Paper Table I: comparison on MMAUD-V1."""

_T2_KEYS = ("Dx", "Dy", "Dz", "E", "Lw", "Li", "Lt")
PAPER_TABLE_II: dict[str, dict[str, float]] = {
    name: dict(zip(_T2_KEYS, vals, strict=True)) for name, vals in {
        "AudioNet": (1.53, 0.94, 1.26, 2.89, 2.0, 0.023, 1.023),
        "VorasNet": (1.24, 1.31, 1.23, 3.57, 1.0, 0.021, 0.521),
        "TAME": (1.43, 0.78, 1.04, 2.34, 1.0, 0.024, 0.524),
        "AAUTE": (1.39, 1.05, 0.98, 2.56, 2.0, 0.018, 1.018),
        "ASDNet (audio+image)": (0.97, 1.23, 1.02, 2.03, 1.0, 0.053, 0.553),
        "AV-PED (audio+image)": (1.03, 1.63, 1.23, 2.65, 1.0, 0.047, 0.547),
        "AV-FDTI (audio+image)": (0.78, 0.89, 1.04, 1.78, 1.0, 0.052, 0.552),
        "Lei et al. (audio+image)": (0.54, 0.58, 0.79, 1.32, 1.0, 0.095, 0.595),
        "AV-DTEC (audio+image)": (1.03, 0.94, 1.06, 2.21, 2.0, 0.086, 1.086),
        "Ours": (0.48, 0.65, 0.45, 0.96, 0.72, 0.029, 0.389),
    }.items()}
"""Paper Table II: zero-shot cross-domain, trained on MMAUD-V1, tested on MMAUD-V2."""

PAPER_TABLE_III: dict[str, dict[float, float]] = {
    name: dict(zip(FIXED_WINDOWS, vals, strict=True)) for name, vals in {
        "AudioNet": (3.78, 1.34, 0.84, 0.69, 0.76),
        "VorasNet": (2.62, 1.89, 1.17, 1.06, 0.98),
        "TAME": (1.42, 0.89, 0.53, 0.55, 0.57),
        "AAUTE": (3.94, 2.43, 1.12, 0.89, 0.48),
        "ASDNet (audio+image)": (2.45, 1.05, 0.85, 0.99, 0.89),
        "AV-PED (audio+image)": (1.99, 1.23, 0.83, 0.87, 0.78),
        "AV-FDTI (audio+image)": (2.45, 1.56, 0.89, 0.53, 0.43),
        "Lei et al. (audio+image)": (1.21, 0.78, 0.35, 0.29, 0.43),
        "AV-DTEC (audio+image)": (2.82, 1.62, 0.98, 0.76, 0.58),
        "Ours-Fixed": (1.02, 0.63, 0.79, 0.98, 1.29),
    }.items()}
"""Paper Table III: E (m) at each fixed window (s); Ours-Adaptive: E 0.30 at mean W 0.23 s."""
PAPER_ADAPTIVE_E = 0.30

PAPER_TABLE_IV: tuple[tuple[tuple[bool, bool, bool, bool], bool, float, float], ...] = (
    ((False, False, False, False), False, 2.00, 1.29),
    ((True, False, False, False), False, 0.58, 1.38),
    ((True, True, False, False), False, 0.92, 0.81),
    ((True, True, True, False), False, 0.46, 0.55),
    ((True, True, False, True), False, 0.41, 0.53),
    ((True, False, True, True), False, 0.32, 0.61),
    ((True, True, True, True), False, 0.23, 0.39),
    ((True, True, True, True), True, 0.23, 0.30),
)
"""Paper Table IV: (state mask [Q, D, C_clo, xi_bar], feature control, L_w s, E m)."""

_T5_KEYS = ("Dx", "Dy", "Dz", "E", "Lw", "Lt")
PAPER_TABLE_V: dict[str, dict[str, float]] = {
    name: dict(zip(_T5_KEYS, vals, strict=True)) for name, vals in {
        "Fixed": (0.32, 0.49, 0.36, 0.63, 0.23, 0.132),
        "Grid Search": (0.27, 0.35, 0.28, 0.54, 0.28, 0.164),
        "Heuristic": (0.30, 0.43, 0.35, 0.64, 0.36, 0.208),
        "MLP imitation": (0.23, 0.31, 0.25, 0.46, 0.31, 0.182),
        "Ours-PPO": (0.17, 0.18, 0.12, 0.30, 0.23, 0.136),
        "Oracle": (0.15, 0.15, 0.18, 0.28, 0.33, 0.178),
    }.items()}
"""Paper Table V: policy ablation on MMAUD-V1."""

PAPER_CAUSAL_E: dict[float, float] = {0.23: 3.84, 1.0: 2.87, 2.0: 3.02}
"""Paper, "Centered vs. Causal Window": E (m) of fixed causal windows (s)."""

PAPER_FIXED_WINDOW: dict[str, float] = {
    "AudioNet": 2.0, "VorasNet": 1.0, "TAME": 1.0, "AAUTE": 2.0, "ASDNet": 1.0, "AV-PED": 1.0,
    "AV-FDTI": 1.0, "Lei et al.": 1.0, "AV-DTEC": 2.0}
"""The fixed window (s) each of the paper's baselines uses (Table I, L_w)."""

DIGITS = {"Dx": 2, "Dy": 2, "Dz": 2, "E": 2, "P95": 2, "SR03": 1, "SR05": 1, "Lw": 3, "Li": 4,
          "Lt": 3, "E_track": 2, "E_cue": 2, "detect": 3, "false_cue_s": 1}
"""Decimals of each column in the Markdown (the JSON keeps full precision)."""
HEAD = {"Dx": "D_x", "Dy": "D_y", "Dz": "D_z", "E": "E", "P95": "P95", "SR03": "SR_0.3",
        "SR05": "SR_0.5", "Lw": "L_w", "Li": "L_i", "Lt": "L_t", "E_track": "E_track",
        "E_cue": "E_cue", "detect": "detect", "false_cue_s": "false_cue_s"}
CUE_COLS = ("E_track", "E_cue", "detect", "false_cue_s")
"""The cue metrics (sim_harness.eval.metrics CUE_METRIC_KEYS less cue_steps) beside the paper's."""
T1_COLS = _T1_KEYS + CUE_COLS
T5_COLS = _T5_KEYS + CUE_COLS


def fmt(key: str, value: float | None) -> str:
    """A metric as printed in the Markdown (`DIGITS[key]` decimals; "nan" when not finite)."""
    if value is None:
        return "—"
    v = float(value)
    return f"{v:.{DIGITS[key]}f}" if np.isfinite(v) else "nan"


# -- reading an eval directory ---------------------------------------------------------------
@dataclass(frozen=True)
class BenchEval:
    """One benchmark of an eval directory: its metrics.json (doc) and manifest.json."""

    benchmark: str
    quick: bool
    directory: Path
    doc: dict[str, Any]
    manifest: dict[str, Any]

    def cell(self, name: str | None) -> dict[str, Any] | None:
        """metrics.json entry of a cell (None when not in this eval)."""
        return None if name is None else self.doc["cells"].get(name)

    def metrics(self, name: str | None) -> dict[str, Any] | None:
        """Pooled metrics of an ok cell, else None."""
        e = self.cell(name)
        return e["metrics"] if e is not None and e["status"] == "ok" else None

    def why_not(self, name: str | None) -> str:
        """Why a cell has no metrics (empty if it has)."""
        e = self.cell(name)
        if e is None:
            return "not evaluated (not in this eval's plan)"
        if e["status"] == "ok":
            return ""
        return f"{e['status']}: {e['reason']}"


def load_evals(eval_dir: Path) -> dict[str, BenchEval]:
    """benchmark -> BenchEval for every OUT/*/metrics.json (a full run wins over --quick).

    Raises:
        FileNotFoundError: no metrics.json under eval_dir.
    """
    found: dict[str, BenchEval] = {}
    for mj in sorted(Path(eval_dir).glob("*/metrics.json")):
        doc = json.loads(mj.read_text())
        if doc.get("site") or doc.get("multi_drone"):
            continue  # a site or several-drone set: sim_harness.eval.site_report/multi_report
        man_p = mj.with_name("manifest.json")
        man = json.loads(man_p.read_text()) if man_p.is_file() else {}
        be = BenchEval(doc["benchmark"], bool(doc["quick"]), mj.parent, doc, man)
        if be.benchmark not in found or (found[be.benchmark].quick and not be.quick):
            found[be.benchmark] = be
    if not found:
        raise FileNotFoundError(f"no */metrics.json under {eval_dir} (run cuas eval --out "
                                f"{eval_dir} first)")
    return found


# -- table rows --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    """One of our rows and the paper's figure for the same cell.

    Attributes:
        label: method name. cell: metrics.json cell name (None: not available).
        paper_label: which paper row is beside it ("" = the paper has none).
        paper: the paper's numbers for the same columns (missing keys print "—").
        why: why `cell` is None (shown in the row).
    """

    label: str
    cell: str | None
    paper_label: str = ""
    paper: dict[str, float] | None = None
    why: str = ""


def _ours_fixed(be: BenchEval) -> tuple[str | None, str]:
    of = be.doc.get("ours_fixed") or {}
    if of.get("cell"):
        return str(of["cell"]), f"Ours-Fixed (W = {of['W']:g} s = adaptive mean)"
    return None, "Ours-Fixed (W = adaptive mean)"


def main_rows(be: BenchEval, in_domain: bool) -> list[Row]:
    """Rows of Table I (in_domain) or Table II (cross-domain)."""
    p1 = PAPER_TABLE_I if in_domain else PAPER_TABLE_II
    src = "Table I" if in_domain else "Table II"
    of_cell, of_label = _ours_fixed(be)
    of_why = "" if of_cell else (be.doc.get("ours_fixed") or {}).get("reason", "")
    rows = [Row("Ours-Adaptive (PPO)", "adaptive@onnx", f"Ours ({src})", p1["Ours"])]
    if in_domain:
        rows.append(Row(of_label, of_cell, "Ours-Fixed 0.23 s (Table V)",
                        PAPER_TABLE_V["Fixed"], why=of_why))
    else:
        rows.append(Row(of_label, of_cell, why=of_why))
    for W in FIXED_WINDOWS:
        paper = {"E": PAPER_TABLE_III["Ours-Fixed"][W], "Lw": W} if in_domain else None
        rows.append(Row(f"Ours, fixed {W:g} s", f"fixed:{W:g}@onnx",
                        "Ours-Fixed (Table III)" if in_domain else "", paper))
    for pol, plabel, label in (("grid", "Grid Search", "Grid search"),
                               ("heuristic", "Heuristic", "Heuristic"),
                               ("imitation", "MLP imitation", "MLP imitation"),
                               ("oracle", "Oracle", "Oracle (uses truth)")):
        rows.append(Row(label, f"{pol}@onnx", f"{plabel} (Table V)" if in_domain else "",
                        PAPER_TABLE_V[plabel] if in_domain else None))
    for W in FIXED_WINDOWS:
        rows.append(Row(f"Classical (GCC-PHAT), fixed {W:g} s", f"fixed:{W:g}@classical"))
    rows.append(Row("Classical (GCC-PHAT), heuristic policy", "heuristic@classical"))
    for W in FIXED_WINDOWS:
        rows.append(Row(f"Classical + ground reflection, fixed {W:g} s",
                        f"fixed:{W:g}@{REFLECTION_LOCALIZER}"))
    rows.append(Row("Classical + ground reflection, its PPO controller",
                    f"adaptive-refl@{REFLECTION_LOCALIZER}"))
    rows.append(Row("Constant (mean rooftop-train position)", "constant"))
    return rows


def _cell_text(name: str | None) -> str:
    return f"`{name}`" if name else "—"


def metric_table(be: BenchEval, rows: list[Row], cols: tuple[str, ...],
                 with_steps: bool = True) -> str:
    """Markdown: one line per row (ours), then a line with the paper's figures beside it."""
    head = ["Method", "cell", *[HEAD[c] for c in cols]] + (["steps"] if with_steps else []) \
        + ["note"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        m = be.metrics(r.cell)
        if m is not None:
            vals = [fmt(c, m.get(c)) for c in cols] + ([str(m["steps"])] if with_steps else [])
            note = ""
        else:
            vals = ["—"] * (len(cols) + with_steps)
            note = r.why or be.why_not(r.cell)
        out.append("| " + " | ".join([r.label, _cell_text(r.cell), *vals, note]) + " |")
        if r.paper_label:
            pv = [fmt(c, r.paper.get(c)) if r.paper else "—" for c in cols]
            out.append("| " + " | ".join([f"↳ *paper: {r.paper_label}*", "MMAUD", *pv]
                                         + ([""] if with_steps else []) + [""]) + " |")
    return "\n".join(out)


def cue_table(be: BenchEval) -> str:
    """Every cell of the eval: the paper's E (raw estimate) beside what is sent."""
    cols = ("E", *CUE_COLS)
    out = ["| cell | " + " | ".join(HEAD[c] for c in cols) + " | cue_steps | steps | note |",
           "|---|" + "---|" * (len(cols) + 3)]
    for name in be.doc["cells"]:
        m = be.metrics(name)
        if m is None:
            vals = ["—"] * (len(cols) + 2)
        else:
            vals = [fmt(c, m.get(c)) for c in cols] + [str(m.get("cue_steps", "—")),
                                                        str(m["steps"])]
        out.append("| " + " | ".join([_cell_text(name), *vals, be.why_not(name)]) + " |")
    return "\n".join(out)


CUE_TEXT = ("E is the paper's error of the raw per-step estimate (every step with an "
            "estimate counts, with or without a confirmed track). The other columns score "
            "what a ground station, camera or interceptor receives, the confirmed track "
            "(`sim_harness/eval/metrics.py`, docs/eval.md): E_track = confirmed track at t_k vs "
            "truth at t_k; E_cue = the cue as emitted, the track predicted with its velocity "
            "to the step's t_out, vs truth at t_out (latency included); both over steps with "
            "a confirmed track and the drone present (cue_steps). detect = fraction of "
            "drone-present steps with a confirmed track; false_cue_s = seconds of confirmed "
            "track with no drone within 15 m of it. Errors m, times s. The constant "
            "predictor's cue is its prediction at every step (detect = 1).")


def paper_reference(table: dict[str, dict[str, float]], cols: tuple[str, ...], title: str) -> str:
    """Markdown of the paper's own rows (reference only)."""
    head = ["Paper method", *[HEAD[c] for c in cols]]
    out = [f"*{title}*", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, vals in table.items():
        out.append("| " + " | ".join([name, *[fmt(c, vals.get(c)) for c in cols]]) + " |")
    return "\n".join(out)


def table_iii(be: BenchEval) -> str:
    """E at each fixed window: our model, the classical localizer, the paper's rows."""
    ws = [f"{w:g} s" for w in FIXED_WINDOWS]
    out = ["| Method | " + " | ".join(ws) + " | adaptive (mean W) | note |",
           "|---|" + "---|" * (len(ws) + 2)]
    ad = be.metrics("adaptive@onnx")
    ad_txt = f"{fmt('E', ad['E'])} ({ad['Lw']:.2f} s)" if ad else "—"
    for label, loc in (("Ours-Fixed (`fixed:W@onnx`)", "onnx"),
                       ("Classical (`fixed:W@classical`)", "classical"),
                       (f"Classical + ground reflection (`fixed:W@{REFLECTION_LOCALIZER}`)",
                        REFLECTION_LOCALIZER)):
        vals, notes = [], []
        for w in FIXED_WINDOWS:
            name = f"fixed:{w:g}@{loc}"
            m = be.metrics(name)
            vals.append(fmt("E", m["E"]) if m else "—")
            if m is None:
                notes.append(f"{name}: {be.why_not(name)}")
        extra = ad_txt if loc == "onnx" else ""
        if loc == "onnx" and ad is None:
            notes.append(f"adaptive@onnx: {be.why_not('adaptive@onnx')}")
        note = "; ".join(dict.fromkeys(n.split(": ", 1)[1] for n in notes)) if notes else ""
        out.append(f"| {label} | " + " | ".join(vals) + f" | {extra} | {note} |")
    for name, vals_p in PAPER_TABLE_III.items():
        extra = f"{PAPER_ADAPTIVE_E:.2f} (0.23 s)" if name == "Ours-Fixed" else ""
        out.append(f"| ↳ *paper: {name}* | "
                   + " | ".join(fmt("E", vals_p[w]) for w in FIXED_WINDOWS) + f" | {extra} | |")
    return "\n".join(out)


_CUES = ("Q", "D", "C_clo", "xi_bar")


def ablation_cells(be: BenchEval) -> dict[tuple[tuple[bool, ...], bool], str]:
    """(state mask, feature control) -> cell name, from the cards of the evaluated actors."""
    out: dict[tuple[tuple[bool, ...], bool], str] = {}
    cards = be.manifest.get("model_cards", {})
    actor = cards.get("actor.json", {}).get("card") or {}
    if be.cell("adaptive@onnx") is not None:
        ctl = StateControl.from_card(actor, where="actor.json")
        out[(ctl.mask, ctl.feature_control)] = "adaptive@onnx"
    out.setdefault(((False,) * 4, False), "fixed:2@onnx")
    for name, e in be.doc["cells"].items():
        if e.get("role") != "ablation":
            continue
        card = (cards.get(Path(e["policy"].partition(":")[2]).with_suffix(".json").name) or {}
                ).get("card") or {}
        ctl = StateControl.from_card(card, where=f"the card of {name}")
        out.setdefault((ctl.mask, ctl.feature_control), name)
    return out


def table_iv(be: BenchEval) -> str:
    """State / feature-control ablation: L_w and E beside the paper's."""
    cells = ablation_cells(be)
    out = ["| Q | D | C_clo | xi_bar | FC | cell | L_w | E | paper L_w | paper E | note |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for mask, fc, plw, pe in PAPER_TABLE_IV:
        name = cells.get((mask, fc))
        m = be.metrics(name)
        if name is None:
            seen = ",".join(c for c, k in zip(_CUES, mask, strict=True) if k) or "none"
            why = (f"missing: no actor trained with state {seen}{'' if fc else ', no FC'} in "
                   f"models/artifacts (actor_*.onnx + card with state_mask / feature_control)")
        else:
            why = "" if m else be.why_not(name)
        ticks = ["✓" if k else "" for k in mask] + ["✓" if fc else ""]
        vals = [fmt("Lw", m["Lw"]), fmt("E", m["E"])] if m else ["—", "—"]
        out.append("| " + " | ".join([*ticks, _cell_text(name), *vals, f"{plw:.2f}", f"{pe:.2f}",
                                      why]) + " |")
    return "\n".join(out)


def table_v_rows(be: BenchEval) -> list[Row]:
    """Rows of Table V (policy ablation)."""
    of_cell, of_label = _ours_fixed(be)
    of_why = "" if of_cell else (be.doc.get("ours_fixed") or {}).get("reason", "")
    return [Row(of_label, of_cell, "Fixed 0.23 s", PAPER_TABLE_V["Fixed"], why=of_why),
            Row("Grid search", "grid@onnx", "Grid Search", PAPER_TABLE_V["Grid Search"]),
            Row("Heuristic", "heuristic@onnx", "Heuristic", PAPER_TABLE_V["Heuristic"]),
            Row("MLP imitation", "imitation@onnx", "MLP imitation",
                PAPER_TABLE_V["MLP imitation"]),
            Row("Ours-PPO", "adaptive@onnx", "Ours-PPO", PAPER_TABLE_V["Ours-PPO"]),
            Row("Oracle (uses truth)", "oracle@onnx", "Oracle", PAPER_TABLE_V["Oracle"])]


def causal_rows(be: BenchEval) -> list[tuple[str, float, str, str]]:
    """(localizer, W, centred cell, causal cell) of the centred vs causal table."""
    out = []
    for loc in ("onnx", "classical"):
        for w in PAPER_CAUSAL_E:
            out.append((loc, w, f"fixed:{w:g}@{loc}", f"fixed:{w:g}@{loc}+causal"))
    return out


def table_causal(be: BenchEval) -> str:
    """Centred vs causal windows: E and L_t of both, beside the paper's E."""
    out = ["| localizer | W | centred cell | E | L_t | causal cell | E | L_t | paper centred E "
           "| paper causal E | note |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for loc, w, cc, ca in causal_rows(be):
        mc, ma = be.metrics(cc), be.metrics(ca)
        notes = [f"{n}: {be.why_not(n)}" for n, m in ((cc, mc), (ca, ma)) if m is None]
        pc = fmt("E", PAPER_TABLE_III["Ours-Fixed"][w]) if loc == "onnx" else "—"
        pa = fmt("E", PAPER_CAUSAL_E[w]) if loc == "onnx" else "—"
        out.append("| " + " | ".join([
            loc, f"{w:g} s", f"`{cc}`", fmt("E", mc["E"]) if mc else "—",
            fmt("Lt", mc["Lt"]) if mc else "—", f"`{ca}`", fmt("E", ma["E"]) if ma else "—",
            fmt("Lt", ma["Lt"]) if ma else "—", pc, pa, "; ".join(notes)]) + " |")
    return "\n".join(out)


# -- provenance --------------------------------------------------------------------------------
def provenance(be: BenchEval) -> str:
    """One paragraph: source file, commit, command, sessions, model cards."""
    man = be.manifest
    cards = man.get("model_cards", {})
    card_txt = []
    for name, c in sorted(cards.items()):
        card = c.get("card") or {}
        commit = card.get("code_commit") or card.get("commit") or "?"
        sha = (c.get("artifact_sha256") or "")[:12]
        card_txt.append(f"`{name}` (" + (f"{c.get('artifact')} sha256 {sha}, " if sha else
                                         "no .onnx beside it, ")
                        + f"code commit {str(commit)[:12]})")
    replay_s = sum(float(e.get("replay_wall_s", 0.0)) for e in be.doc["cells"].values())
    rel = be.directory.resolve() / "metrics.json"
    if rel.is_relative_to(REPO):
        rel = rel.relative_to(REPO)
    lines = [f"Source: `{rel}` ({be.doc['aggregation']}); "
             f"{len(be.doc['sessions'])} sessions of `{be.benchmark}`"
             f"{' (--quick)' if be.quick else ''}; commit `{man.get('commit', '?')}`; "
             f"made by `{man.get('command', '?')}` "
             f"({man.get('jobs', '?')} jobs; replays took {replay_s:.0f} process-s in all, "
             f"this invocation {man.get('wall_s', float('nan')):.0f} s wall; "
             f"{man.get('created_utc', '?')}).",
             "Model cards: " + (", ".join(card_txt) if card_txt else
                                "none in models/artifacts at eval time") + "."]
    return "  \n".join(lines)


# -- figures -----------------------------------------------------------------------------------
def _steps(be: BenchEval, cell: str, session: str) -> dict[str, np.ndarray] | None:
    e = be.cell(cell)
    if e is None or e["status"] != "ok":
        return None
    d = be.directory / "runs" / e["cell_id"] / session
    return load_steps(d) if (d / "steps.npz").is_file() else None


def make_figures(evals: dict[str, BenchEval], img: Path) -> dict[str, tuple[Path, str]]:
    """Draw the four figures; name -> (png path, caption)."""
    # function-local (optional heavy dependency): figures imports matplotlib (~1 s); a report
    # without figures never loads it
    from sim_harness.eval import figures as fg

    be = evals.get("rooftop-test") or next(iter(evals.values()))
    out: dict[str, tuple[Path, str]] = {}
    sess = be.doc["sessions"][0]
    # 1. trajectory
    wanted = [("adaptive@onnx", "adaptive (ours)"), ("fixed:2@onnx", "fixed 2.0 s (ours)")]
    series, notes = [], []
    truth_t: np.ndarray | None = None
    truth_p = np.zeros((0, 3))
    for cell, label in wanted:
        st = _steps(be, cell, sess)
        if st is None:
            notes.append(f"{label}: {be.why_not(cell)}")
            continue
        series.append(fg.Series(label, st["t_k"], st["est"].astype(np.float64)))
        truth_t, truth_p = st["t_k"], st["truth"].astype(np.float64)
    if len(series) < len(wanted):  # show what exists, under its own name
        for cell, label in (("heuristic@classical", "classical, heuristic policy"),
                            ("fixed:2@classical", "classical, fixed 2.0 s")):
            st = _steps(be, cell, sess)
            if st is not None:
                series.append(fg.Series(label, st["t_k"], st["est"].astype(np.float64)))
                truth_t, truth_p = st["t_k"], st["truth"].astype(np.float64)
    if truth_t is None:
        st = _steps(be, "constant", sess)
        if st is None:
            raise FileNotFoundError(f"{be.directory}: no finished cell to draw session {sess}")
        truth_t, truth_p = st["t_k"], st["truth"].astype(np.float64)
    p = fg.trajectory_figure(img / "results_trajectory.png", truth_t, truth_p, series,
                             f"{be.benchmark}: {sess} (top view)", notes)
    out["trajectory"] = (p, f"Test flight `{sess}` of `{be.benchmark}`, top view, with a zoom on "
                            f"its sharpest turn (T = {fg.turn_time(truth_t, truth_p):.1f} s)."
                            + (" Missing: " + "; ".join(notes) + "." if notes else ""))
    # 2. windows
    selected, wnotes = {}, []
    for cell, label in (("adaptive@onnx", "Ours-Adaptive (PPO)"),
                        ("heuristic@onnx", "heuristic (our model)"),
                        ("imitation@onnx", "MLP imitation"), ("oracle@onnx", "oracle"),
                        ("heuristic@classical", "heuristic (classical localizer)")):
        parts = [s for s in (_steps(be, cell, x) for x in be.doc["sessions"]) if s is not None]
        if parts and len(parts) == len(be.doc["sessions"]):
            w = np.concatenate([s["W"][s["present"] & s["localized"]] for s in parts])
            selected[label] = w
        else:
            wnotes.append(f"{label}: {be.why_not(cell)}")
    fixed = dict(PAPER_FIXED_WINDOW)
    of = be.doc.get("ours_fixed") or {}
    if of.get("W"):
        fixed["Ours-Fixed"] = float(of["W"])
    p = fg.window_figure(img / "results_windows.png", selected, fixed,
                         f"{be.benchmark}: windows selected per step vs fixed windows of the "
                         f"paper's baselines", wnotes)
    out["windows"] = (p, "Distribution of the window chosen at each step (steps with truth "
                         "present), against the fixed windows of the paper's baselines."
                      + (" Missing: " + "; ".join(wnotes) + "." if wnotes else ""))
    # 3. learning curves
    curves, src = learning_curves(be)
    p = fg.learning_figure(img / "results_learning.png", curves,
                           "PPO learning curves (stage III, rooftop-train)",
                           [] if curves else [src])
    out["learning"] = (p, f"PPO learning curves, mean +- 3 std over seeds ({src}).")
    # 4. accuracy-latency trade-off
    pts = []
    for name, e in be.doc["cells"].items():
        if e["status"] == "ok":
            m = e["metrics"]
            pts.append(fg.Point(name, float(m["Lt"]), float(m["E"])))
    for name, vals in PAPER_TABLE_I.items():
        pts.append(fg.Point(name, vals["Lt"], vals["E"], paper=True))
    for name in ("Grid Search", "Heuristic", "MLP imitation", "Oracle"):
        pts.append(fg.Point(name, PAPER_TABLE_V[name]["Lt"], PAPER_TABLE_V[name]["E"],
                            paper=True))
    missing = [n for n, e in be.doc["cells"].items() if e["status"] != "ok"]
    p = fg.tradeoff_figure(img / "results_tradeoff.png", pts,
                           f"{be.benchmark}: accuracy vs latency of every evaluated cell "
                           f"(filled) and the paper's MMAUD-V1 methods (hollow)",
                           [f"{len(missing)} cells missing (see tables)"] if missing else [])
    out["tradeoff"] = (p, "Mean 3D error E against L_t for every evaluated cell (filled) and the "
                          "paper's Table I / Table V methods on MMAUD-V1 (hollow).")
    return out


def learning_curves(be: BenchEval, runs_dir: Path = REPO / "runs" / "policy"
                    ) -> tuple[list[Any], str]:
    """PPO curves of the full-state policy: from actor.json's card (`curves`/`learning_curves`:
    list of {seed, timesteps, reward}) or runs/policy/*/curve.csv; (curves, source text)."""
    # function-local (optional heavy dependency): figures imports matplotlib, see make_figures
    from sim_harness.eval.figures import Curve

    card = (be.manifest.get("model_cards", {}).get("actor.json") or {}).get("card") or {}
    for key in ("curves", "learning_curves"):
        items = card.get(key)
        if isinstance(items, list) and items and all(isinstance(c, dict) for c in items):
            try:
                return ([Curve(f"seed {c.get('seed', i)}", np.asarray(c["timesteps"], float),
                               np.asarray(c["reward"], float)) for i, c in enumerate(items)],
                        f"from models/artifacts/actor.json `{key}`")
            except KeyError:
                pass
    curves = []
    for csv_path in sorted(Path(runs_dir).glob("*/curve.csv")):
        run_json = csv_path.with_name("run.json")
        args: dict[str, Any] = {}
        if run_json.is_file():
            info = json.loads(run_json.read_text())
            args = info.get("args", info) if isinstance(info, dict) else {}
        full = ",".join(STATE_CUES)  # the spec `cuas train policy` writes for the full state
        if str(args.get("state_mask", full)) != full or \
                args.get("feature_control", True) is False or args.get("quick", False):
            continue
        with open(csv_path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        col = next((c for c in ("reward_per_step", "reward") if rows and c in rows[0]), None)
        if col is not None and "timesteps" in rows[0]:
            curves.append(Curve(csv_path.parent.name,
                                np.array([float(r["timesteps"]) for r in rows]),
                                np.array([float(r[col]) for r in rows])))
    if curves:
        rel = runs_dir.relative_to(REPO) if runs_dir.is_relative_to(REPO) else runs_dir
        return curves, f"from {rel}/*/curve.csv, {len(curves)} full-state runs"
    return [], ("missing: no learning curve in models/artifacts/actor.json and no full-state "
                "run in runs/policy/*/curve.csv")


# -- the document ------------------------------------------------------------------------------
def build_report(eval_dir: Path, out_dir: Path, command: str) -> Path:
    """Write OUT/results.md and OUT/img/results_*.png; return the Markdown path."""
    evals = load_evals(eval_dir)
    img = Path(out_dir) / "img"
    figs = make_figures(evals, img)
    md: list[str] = ["# Results: the paper's evaluation on our benchmarks", "",
                     f"Generated by `{command}` from the `cuas eval` outputs in `{eval_dir}`; do "
                     "not edit by hand. Metrics: `sim_harness/eval/metrics.py` (paper Table I "
                     "columns: errors in m, SR in %, times in s), pooled over all steps of all "
                     "sessions of a benchmark. Under each of our rows, *↳ paper* gives the "
                     "paper's figure for the same cell (MMAUD-V1 in-domain, MMAUD-V2 "
                     "cross-domain; `sim_harness/eval/report.py` PAPER_* constants). Our "
                     "benchmarks are simulated (`sim_harness/world/benchmarks.py`), so the "
                     "comparison is of shape, not of absolute numbers. L_i is the measured "
                     "per-step compute of one process on a shared CPU (no GPU; the paper: "
                     "RTX 4090).", ""]
    rt = evals.get("rooftop-test")
    cp = evals.get("carpark-test")
    if rt is not None:
        md += ["## Table I analog: rooftop-test (in-domain)", "", provenance(rt), "",
               metric_table(rt, main_rows(rt, True), T1_COLS), "",
               paper_reference(PAPER_TABLE_I, _T1_KEYS, "Paper Table I (MMAUD-V1), all rows:"),
               ""]
    else:
        md += ["## Table I analog: rooftop-test (in-domain)", "", "missing: no rooftop-test "
               f"eval in {eval_dir}", ""]
    if cp is not None:
        md += ["## Table II analog: carpark-test (zero-shot cross-domain)", "", provenance(cp), "",
               metric_table(cp, main_rows(cp, False), T1_COLS), "",
               paper_reference(PAPER_TABLE_II, _T2_KEYS,
                               "Paper Table II (MMAUD-V2, zero-shot), all rows:"), ""]
    else:
        md += ["## Table II analog: carpark-test (zero-shot cross-domain)", "",
               f"missing: no carpark-test eval in {eval_dir}", ""]
    alt = evals.get("rooftop-test-alt")
    if alt is not None:
        md += ["## The held-out synthesis style: rooftop-test-alt (every cell)", "",
               "rooftop-test's flights, drones and seeds through the second synthesis path "
               "(sim_harness/world/alt_synthesis.py: its own source, reflection and noise "
               "models), never used to train or choose: how each localizer carries to a "
               "world that is not our simulator. Compare with the same cells of Table I.", "",
               provenance(alt), "",
               metric_table(alt, [Row(c, c) for c in sorted(alt.doc["cells"])], T1_COLS), ""]
    base = rt or cp or next(iter(evals.values()))
    md += [f"## Table III analog: E (m) at each fixed window vs adaptive ({base.benchmark})", "",
           provenance(base), "", table_iii(base), "",
           f"## Table IV analog: state composition and feature control ({base.benchmark})", "",
           provenance(base), "", table_iv(base), "",
           f"## Table V analog: policy ablation ({base.benchmark})", "", provenance(base), "",
           metric_table(base, table_v_rows(base), T5_COLS, with_steps=False), "",
           f"## Centred vs causal windows ({base.benchmark})", "",
           "Causal: the window ends at t_k and is scored against the truth at t_k "
           "(L_t = L_i); centred: the paper's window centred on t_k (L_t = W/2 + L_i).", "",
           provenance(base), "", table_causal(base), ""]
    for be in (rt, cp):
        if be is not None:
            md += [f"## What the user receives: the cue's own error ({be.benchmark}, every cell)",
                   "", CUE_TEXT, "", provenance(be), "", cue_table(be), ""]
    md += ["## Figures", ""]
    for name, (path, caption) in figs.items():
        md += [f"![{name}](img/{path.name})", "", f"*{caption}*", ""]
    out = Path(out_dir) / "results.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(md).rstrip() + "\n")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--eval", type=Path, required=True, dest="eval_dir",
                        help="output directory of cuas eval")
    parser.add_argument("--out", type=Path, default=Path("docs"),
                        help="where results.md and img/ go (default docs/)")


def run(args: argparse.Namespace) -> int:
    if not Path(args.eval_dir).is_dir():
        raise FileNotFoundError(f"--eval {args.eval_dir} is not a directory")
    cmd = f"cuas report --eval {args.eval_dir} --out {args.out}"
    paper = {"E": PAPER_ADAPTIVE_E} | {k: PAPER_TABLE_I["Ours"][k] for k in ("P95", "SR05", "Lt")}
    site = write_fusion_results(Path(args.eval_dir), Path(args.out), paper, cmd)
    if site is not None:
        print(f"wrote {site} and {Path(args.out) / 'img'}/fusion_*.png")
    multi = write_multi_results(Path(args.eval_dir), Path(args.out), cmd)
    if multi is not None:
        print(f"wrote {multi} and {Path(args.out) / 'img'}/mot_*.png")
    if site is not None or multi is not None:
        docs = [json.loads(p.read_text()) for p in Path(args.eval_dir).glob("*/metrics.json")]
        if not any(not d.get("site") and not d.get("multi_drone") for d in docs):
            return 0
    path = build_report(Path(args.eval_dir), Path(args.out), cmd)
    print(f"wrote {path} and {Path(args.out) / 'img'}/results_*.png")
    return 0
