"""`cuas eval --quick` then `cuas report` on it, through the real CLI (the eval acceptance).

One eval of a small plan on the quick rooftop-test sessions (2 x 20 s, cached in
data_cache/) is shared by the tests: classical localizer at two fixed windows,
the heuristic policy, a causal window, the constant predictor, and a cell whose
artifact does not exist.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cuas.cli import main as cuas
from sim_harness.eval.evaluate import concat_steps, load_steps
from sim_harness.eval.metrics import (
    CUE_METRIC_KEYS,
    METRIC_KEYS,
    compute_cue_metrics,
    compute_metrics,
)
from sim_harness.eval.report import DIGITS, HEAD, fmt

REPO = Path(__file__).resolve().parents[2]
CACHE = REPO / "data_cache"
MISSING_ACTOR = "/nonexistent/actor_for_test.onnx"
PLAN = ["--policies", "fixed:0.23", "fixed:1.0", "heuristic", f"adaptive:{MISSING_ACTOR}",
        "constant", "--localizers", "classical", "--causal-windows", "1.0"]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("eval")
    t0 = time.perf_counter()
    rc = cuas(["eval", "--benchmark", "rooftop-test", "--quick", "--jobs", "2", "--out", str(out),
               "--cache-dir", str(CACHE), *PLAN])
    wall = time.perf_counter() - t0
    bdir = out / "rooftop-test-quick"
    return {"rc": rc, "out": out, "bdir": bdir, "wall": wall,
            "doc": json.loads((bdir / "metrics.json").read_text())}


def test_eval_writes_pooled_metrics_of_every_cell(evaluated: dict[str, Any]) -> None:
    assert evaluated["rc"] == 0
    doc, bdir = evaluated["doc"], evaluated["bdir"]
    cells = doc["cells"]
    ok = ["fixed:0.23@classical", "fixed:1@classical", "heuristic@classical",
          "fixed:1@classical+causal", "constant"]
    for name in ok:
        assert cells[name]["status"] == "ok", (name, cells[name])
    assert len(doc["sessions"]) == 2
    for name in ok:
        e = cells[name]
        parts = [load_steps(bdir / "runs" / e["cell_id"] / s) for s in doc["sessions"]]
        allsteps = concat_steps(parts)
        pooled = compute_metrics(allsteps["est"], allsteps["truth"], allsteps["W"],
                                 allsteps["L_i"], allsteps["present"],
                                 window_anchor=e["anchor"]).as_dict()
        pooled |= compute_cue_metrics(allsteps["track"], allsteps["cue"], allsteps["confirmed"],
                                      allsteps["truth"], allsteps["present"],
                                      allsteps["truth_out"], allsteps["present_out"],
                                      step_s=0.1).as_dict()
        assert set(e["metrics"]) == set(METRIC_KEYS + CUE_METRIC_KEYS)
        assert e["metrics"] == pytest.approx(pooled, nan_ok=True)
        assert e["metrics"]["steps"] == sum(m["steps"] for m in e["sessions"].values()) > 300
    fixed = cells["fixed:0.23@classical"]["metrics"]
    assert fixed["Lw"] == pytest.approx(0.23, abs=0.005)
    assert fixed["Lt"] == pytest.approx(fixed["Lw"] / 2 + fixed["Li"], rel=1e-9)
    causal = cells["fixed:1@classical+causal"]["metrics"]
    assert causal["Lt"] == pytest.approx(causal["Li"]) and causal["Lw"] > 0.9
    heur = load_steps(bdir / "runs" / cells["heuristic@classical"]["cell_id"] / doc["sessions"][0])
    assert np.ptp(heur["W"]) > 0.05  # an adaptive policy: the window changes
    const = cells["constant"]
    assert const["metrics"]["Lw"] == 0.0
    assert np.allclose(load_steps(bdir / "runs" / const["cell_id"] / doc["sessions"][0])["est"],
                       doc["constant_position_m"])
    csv_rows = (bdir / "sessions.csv").read_text().strip().splitlines()
    assert len(csv_rows) == 1 + 2 * len(ok)
    assert (bdir / "metrics.csv").read_text().count("\n") == 1 + len(cells)


def test_missing_artifact_is_reported_not_faked(evaluated: dict[str, Any]) -> None:
    e = evaluated["doc"]["cells"][f"adaptive:{MISSING_ACTOR}@classical"]
    assert e["status"] == "missing" and e["metrics"] is None
    assert MISSING_ACTOR in e["reason"]
    man = json.loads((evaluated["bdir"] / "manifest.json").read_text())
    assert f"adaptive:{MISSING_ACTOR}@classical" in man["missing"]
    assert man["command"].startswith("cuas eval --benchmark rooftop-test")


def test_eval_resumes_without_recomputing(evaluated: dict[str, Any]) -> None:
    bdir = evaluated["bdir"]
    results = sorted(bdir.glob("runs/*/*/result.json"))
    before = {p: p.stat().st_mtime_ns for p in results if "constant" not in str(p)}
    t0 = time.perf_counter()
    rc = cuas(["eval", "--benchmark", "rooftop-test", "--quick", "--out", str(evaluated["out"]),
               "--cache-dir", str(CACHE), *PLAN])
    assert rc == 0
    assert time.perf_counter() - t0 < max(8.0, evaluated["wall"] / 3)
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert json.loads((bdir / "metrics.json").read_text())["cells"] == evaluated["doc"]["cells"]


def _tables(md: str) -> list[list[list[str]]]:
    """Markdown tables as lists of rows of cells (header first, separator dropped)."""
    tables, cur = [], []
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= {"-"} for c in cells):
                cur.append(cells)
        elif cur:
            tables.append(cur)
            cur = []
    if cur:
        tables.append(cur)
    return tables


@pytest.fixture(scope="module")
def reported(evaluated: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
             ) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("report")
    rc = cuas(["report", "--eval", str(evaluated["out"]), "--out", str(out)])
    return {"rc": rc, "out": out, "md": (out / "results.md").read_text()}


def test_report_has_every_table_and_figure(reported: dict[str, Any]) -> None:
    assert reported["rc"] == 0
    md = reported["md"]
    for title in ("Table I analog", "Table II analog", "Table III analog", "Table IV analog",
                  "Table V analog", "Centred vs causal"):
        assert f"## {title}" in md
    assert "missing: no carpark-test eval" in md  # only rooftop-test was evaluated
    for fig in ("trajectory", "windows", "learning", "tradeoff"):
        png = reported["out"] / "img" / f"results_{fig}.png"
        assert png.is_file() and png.stat().st_size > 10_000
        assert f"](img/results_{fig}.png)" in md
    assert "commit `" in md and "cuas eval --benchmark rooftop-test" in md
    assert "↳ *paper: Ours (Table I)* | MMAUD | 0.17 | 0.18 | 0.12 | 0.30 | 0.61 | 72.6" in md


def test_report_numbers_equal_the_json(evaluated: dict[str, Any],
                                       reported: dict[str, Any]) -> None:
    cells = evaluated["doc"]["cells"]
    key_of = {v: k for k, v in HEAD.items()}
    checked = 0
    for table in _tables(reported["md"]):
        head = table[0]
        if len(head) < 2 or head[1] != "cell":
            continue
        for row in table[1:]:
            name = row[1].strip("`")
            if name not in cells or cells[name]["status"] != "ok":
                continue
            m = cells[name]["metrics"]
            for col, val in zip(head, row, strict=True):
                if col in key_of:
                    assert val == fmt(key_of[col], m[key_of[col]]), (name, col, val)
                    checked += 1
            if "steps" in head:
                assert row[head.index("steps")] == str(m["steps"])
    assert checked >= 4 * len(DIGITS)  # 4 ok cells of Table I, every column
    causal = next(t for t in _tables(reported["md"]) if t[0][:3] == ["localizer", "W",
                                                                       "centred cell"])
    row = next(r for r in causal if r[0] == "classical" and r[1] == "1 s")
    assert row[3] == fmt("E", cells["fixed:1@classical"]["metrics"]["E"])
    assert row[6] == fmt("E", cells["fixed:1@classical+causal"]["metrics"]["E"])
    assert row[7] == fmt("Lt", cells["fixed:1@classical+causal"]["metrics"]["Lt"])
    t3 = next(t for t in _tables(reported["md"]) if t[0][0] == "Method" and "0.23 s" in t[0])
    classical = next(r for r in t3 if r[0].startswith("Classical"))
    assert classical[2] == fmt("E", cells["fixed:0.23@classical"]["metrics"]["E"])
    assert re.search(r"\| Ours-Adaptive \(PPO\) \| `adaptive@onnx` \|( — \|){15} not evaluated",
                     reported["md"])


def test_report_has_the_cue_metrics_of_every_cell_beside_e(evaluated: dict[str, Any],
                                                           reported: dict[str, Any]) -> None:
    cells = evaluated["doc"]["cells"]
    md = reported["md"]
    assert "## What the user receives: the cue's own error (rooftop-test, every cell)" in md
    table = next(t for t in _tables(md) if t[0][:6] == ["cell", "E", "E_track", "E_cue",
                                                         "detect", "false_cue_s"])
    rows = {r[0].strip("`"): r for r in table[1:]}
    assert set(rows) == set(cells)
    for name, e in cells.items():
        if e["status"] != "ok":
            assert rows[name][1] == "—" and rows[name][-1]
            continue
        m = e["metrics"]
        assert rows[name][1:7] == [fmt("E", m["E"]), fmt("E_track", m["E_track"]),
                                   fmt("E_cue", m["E_cue"]), fmt("detect", m["detect"]),
                                   fmt("false_cue_s", m["false_cue_s"]), str(m["cue_steps"])]
    t1 = next(t for t in _tables(md) if t[0][:2] == ["Method", "cell"] and "P95" in t[0])
    assert t1[0][t1[0].index("L_t") + 1:t1[0].index("L_t") + 5] == ["E_track", "E_cue",
                                                                    "detect", "false_cue_s"]


def test_report_is_deterministic(evaluated: dict[str, Any], reported: dict[str, Any],
                                 tmp_path: Path) -> None:
    rc = cuas(["report", "--eval", str(evaluated["out"]), "--out", str(reported["out"])])
    assert rc == 0
    again = tmp_path / "again"
    cuas(["report", "--eval", str(evaluated["out"]), "--out", str(again)])
    assert (again / "results.md").read_text().replace(str(again), "X") == \
        reported["md"].replace(str(reported["out"]), "X")
    for png in sorted((reported["out"] / "img").glob("*.png")):
        assert (again / "img" / png.name).read_bytes() == png.read_bytes(), png.name


def test_bad_input_is_one_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cuas(["report", "--eval", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert cuas(["report", "--eval", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "no */metrics.json" in capsys.readouterr().err
    assert cuas(["eval", "--benchmark", "rooftop-test", "--jobs", "0", "--out",
                 str(tmp_path)]) == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err


def test_learning_curves_read_the_ppo_runs(tmp_path: Path) -> None:
    from models.train_policy import Curve as TrainCurve
    from sim_harness.eval.figures import learning_figure
    from sim_harness.eval.report import BenchEval, learning_curves

    for seed, quick in ((0, False), (1, False), (2, True)):
        run = tmp_path / f"seed{seed}"
        run.mkdir()
        c = TrainCurve(timesteps=[2048, 4096, 6144], reward=[-2.0 + seed * 0.1, -1.5, -1.2],
                       E=[1.0, 0.8, 0.7], W=[1.0, 0.6, 0.4], wall_s=[1.0, 2.0, 3.0])
        c.write_csv(run / "curve.csv")
        (run / "run.json").write_text(json.dumps(
            {"args": {"state_mask": "Q,D,C,X", "feature_control": True, "quick": quick}}))
    be = BenchEval("rooftop-test", False, tmp_path, {"cells": {}, "sessions": []}, {})
    curves, src = learning_curves(be, runs_dir=tmp_path)
    assert [c.label for c in curves] == ["seed0", "seed1"]  # the quick run is left out
    np.testing.assert_allclose(curves[1].reward, [-1.9, -1.5, -1.2])
    assert "2 full-state runs" in src
    png = learning_figure(tmp_path / "curve.png", curves, "t")
    assert png.stat().st_size > 10_000
    assert learning_curves(be, runs_dir=tmp_path / "none")[0] == []


def test_exclude_drops_policies_by_name_and_the_ablation_actors_by_role() -> None:
    from sim_harness.eval.evaluate import default_plan, exclude_cells

    plan = default_plan("rooftop-test", ["onnx", "classical"], None)
    assert any(c.role == "ablation" for c in plan)  # the shipped Table IV actors
    kept = exclude_cells(plan, ["oracle", "ablation"])
    assert not any(c.role == "ablation" or c.policy == "oracle" for c in kept)
    assert [c for c in plan if c.role != "ablation" and c.policy != "oracle"] == kept
    assert any(c.policy == "adaptive" for c in kept)  # the main actor stays
