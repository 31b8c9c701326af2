"""`cuas eval` on site sessions: per-array evaluate tasks, then the fusion of their stored steps,
which must give what `cuas replay SITE` gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from adapters.site_session import ARRAYS_DIR
from gcs_plugin.artifacts import LOCALIZER_ONNX
from sim_harness.eval.evaluate import Cell, EvalConfig, run_task
from sim_harness.eval.site_eval import (
    FUSED_DIR,
    aggregate_site_cell,
    array_tasks,
    fuse_site_cell,
    site_cells,
    site_summary_table,
)
from sim_harness.eval.site_replay import replay_site
from sim_harness.world.layouts import get_layout
from sim_harness.world.simulate import SimConfig
from sim_harness.world.site_sim import write_simulated_site

SHORT = SimConfig(scene="rooftop", drone="avata", trajectory="mmaud:Avata", start_s=60.0,
                  duration_s=5.0, seed=7)
CELL = Cell("fixed:0.23", "classical")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_simulated_site(SHORT, get_layout("triangle-3"),
                                tmp_path_factory.mktemp("site") / "tri3")


def test_site_cells_default_to_fixed_and_adaptive_with_the_constant(tmp_path: Path) -> None:
    cfg = EvalConfig(benchmark="rooftop-test-tri3", out=tmp_path, localizers=("classical",))
    assert [c.name for c in site_cells(cfg)] == ["fixed:0.23@classical",
                                                 "adaptive@classical", "constant"]


def test_eval_fusion_of_stored_steps_is_the_site_replay(site: Path, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    tasks = array_tasks([CELL], [site], runs, LOCALIZER_ONNX)
    assert [t.session_dir.name for t in tasks] == ["a", "b", "c"]
    assert all(t.out_dir == runs / CELL.cell_id / site.name / ARRAYS_DIR / t.session_dir.name
               for t in tasks)
    for t in tasks:
        assert run_task(t)["status"] == "ok"
    res = fuse_site_cell(CELL, site, runs)
    assert (runs / CELL.cell_id / site.name / FUSED_DIR / "steps.npz").is_file()
    rep = replay_site(site, "fixed:0.23", "classical", out_dir=tmp_path / "replay")
    assert rep.metrics is not None and rep.cue_metrics is not None
    # the same fusion of the same steps (stored as float32: millimetres at most)
    assert res["metrics"]["E"] == pytest.approx(rep.metrics.E, abs=2e-3)
    assert res["metrics"]["steps"] == rep.metrics.steps
    assert res["metrics"]["detect"] == pytest.approx(rep.cue_metrics.detect)
    assert res["confirmed_tracks"] == rep.extra["confirmed_tracks"]
    entry = aggregate_site_cell(CELL, [site], runs, {site.name: res})
    assert entry["status"] == "ok" and set(entry["arrays"]) == {"a", "b", "c"}
    for a, m in entry["arrays"].items():
        assert m["E"] == pytest.approx(rep.arrays[a].metrics.E, rel=1e-4)
    best = min(m["E"] for m in entry["arrays"].values())
    assert entry["metrics"]["E"] < best
    assert np.isfinite(entry["metrics"]["E_multi"])
    table = site_summary_table({"benchmark": "t", "quick": True, "aggregation": "pooled",
                                "cells": {CELL.name: entry}})
    assert "fused" in table and "array c" in table
