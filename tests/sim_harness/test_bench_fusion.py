"""The fusion bench (sim_harness.bench.fusion): it times a fusion that tracks the drone."""

from __future__ import annotations

import pytest

from sim_harness.bench.fusion import WARMUP_STEPS, FusionScenario, bench, measure


def test_measure_times_sites_that_track_the_drone() -> None:
    r = measure(5, sizes=(16, 3))
    for n in (16, 3):
        assert r[n]["cpu_ms"] > 0 and r[n]["cpu_p99_ms"] >= r[n]["cpu_ms"]
        assert r[n]["wall_ms"] > 0


def test_check_tracked_refuses_a_fusion_without_the_track() -> None:
    s = FusionScenario(16)
    with pytest.raises(RuntimeError, match="expected one confirmed track"):
        s.check_tracked(WARMUP_STEPS)


def test_bench_rows_name_the_goal_and_the_same_run_baseline() -> None:
    rows = bench(quick=True)
    assert rows[0].name.startswith("fusion of 16 arrays, one step")
    assert rows[0].goal == "<= 2 ms" and rows[0].baseline_name.startswith("3 arrays")
    assert rows[0].met == (rows[0].value <= 2.0)
