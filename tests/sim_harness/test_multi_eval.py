"""`cuas eval` on a single-array set of several drones: direction per drone from the array,
and a two-drone session through the replay, the one-array tracker and the scoring."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from adapters.session import Truth, write_session
from gcs_plugin.artifacts import LOCALIZER_ONNX
from sim_harness.eval.evaluate import MULTI_DRONE_BENCHMARKS, Cell, Task, fingerprint, run_task
from sim_harness.eval.mot_metrics import track_rows
from sim_harness.eval.multi_eval import (
    aggregate_cell,
    direction_errors,
    direction_summary,
    multi_summary_table,
    track_session,
)
from sim_harness.eval.site_eval import FUSED_DIR
from sim_harness.world.benchmarks import BENCHMARKS, get_benchmark
from sim_harness.world.simulate import DroneSpec, SimConfig, simulate_session

CELL = Cell("fixed:0.23", "classical")


def _dir(az_deg: float, el_deg: float, r: float) -> np.ndarray:
    a, e = np.radians(az_deg), np.radians(el_deg)
    return r * np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])


def test_the_multi_drone_benchmarks_are_the_single_array_sets_of_several_drones() -> None:
    several = [b for b in BENCHMARKS if any(c.extra_drones for c in get_benchmark(b, True))]
    assert sorted(several) == sorted(MULTI_DRONE_BENCHMARKS)


def test_each_drone_is_matched_to_the_track_nearest_in_direction() -> None:
    t = np.arange(4) * 0.1
    a = Truth(t=t, pos=np.array([_dir(60, 20, 10)] * 4), present=np.ones(4, bool))
    b_pos = [_dir(70, 20, 20)] * 2 + [_dir(90, 20, 20)] * 2  # 10 deg, then 30 deg apart
    b = Truth(t=t, pos=np.array(b_pos), present=np.array([True, True, True, False]))
    truth = Truth.of_drones([a, b])
    rows = [(t[k], 1, _dir(61, 20, 12)) for k in range(4)]  # 1 deg off drone 0, range +2 m
    rows += [(t[k], 2, _dir(90, 22, 20)) for k in (2, 3)]   # 2 deg off drone 1
    d = direction_errors(truth, t, track_rows(rows))
    s = direction_summary(d)
    assert s["dir_median_deg"][0] == pytest.approx(np.degrees(np.arccos(
        _dir(60, 20, 1) @ _dir(61, 20, 1))), abs=1e-3)
    assert s["dir_detect"] == [1.0, pytest.approx(1 / 3, abs=1e-4)]
    assert s["dir_median_sep_deg"][1] == pytest.approx(2.0, abs=1e-3)
    assert s["sep_steps"] == [2, 1]  # 10 deg apart at steps 0-1; drone 0 alone at step 3
    assert s["dir_detect_sep"] == [1.0, 1.0]
    assert s["range_median_m"][0] == pytest.approx(2.0) and s["range_rel_median"][0] == 0.2


@pytest.fixture(scope="module")
def pair_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SimConfig(scene="rooftop", drone="avata", trajectory="mmaud:Avata", start_s=60.0,
                    duration_s=3.0, seed=7,
                    extra_drones=(DroneSpec(drone="m300", trajectory="mmaud:M300",
                                            start_s=60.0, rotate_deg=20.0),))
    return write_session(simulate_session(cfg), tmp_path_factory.mktemp("pair") / "s")


def test_a_two_drone_session_is_tracked_and_scored_per_drone(pair_session: Path,
                                                             tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    task = Task(CELL, pair_session, runs / CELL.cell_id / pair_session.name,
                fingerprint(CELL, LOCALIZER_ONNX), LOCALIZER_ONNX)
    assert run_task(task)["status"] == "ok"
    res = track_session(CELL, pair_session, runs)
    assert len(res["mot"]["E"]) == 2 and len(res["direction"]["dir_detect"]) == 2
    assert (runs / CELL.cell_id / pair_session.name / FUSED_DIR / "direction.npz").is_file()
    # the classical localizer points at one of the two drones: at least one is followed
    assert max(v or 0.0 for v in res["direction"]["dir_detect"]) > 0.5
    entry = aggregate_cell(CELL, [pair_session], runs, {pair_session.name: res})
    assert entry["status"] == "ok" and entry["direction"] == res["direction"]
    assert entry["metrics"]["steps"] > 0
    table = multi_summary_table({"benchmark": "t", "quick": True, "aggregation": "pooled",
                                 "direction_cutoff_deg": 7.5, "separated_deg": 15.0,
                                 "cells": {CELL.name: entry}})
    assert "every confirmed track vs every drone" in table
    bad = aggregate_cell(CELL, [pair_session], runs, {})
    assert bad["status"] == "error" and bad["reason"] == "not run"
