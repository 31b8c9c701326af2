"""The multi-target block of `cuas eval`: the one-target truth of several drones, the pooling
of sessions' mot blocks, and a two-drone site session through stage 1 and 2 of site_eval."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from adapters.session import Truth, read_session
from gcs_plugin.artifacts import LOCALIZER_ONNX
from sim_harness.eval.drone_truth import single_target_truth
from sim_harness.eval.evaluate import Cell, benchmark_sources, concat_steps, load_steps, run_task
from sim_harness.eval.mot_eval import MOT_FILE, load_mot, pool_mot
from sim_harness.eval.mot_metrics import compute_mot_metrics, track_rows
from sim_harness.eval.multi_report import write_multi_results
from sim_harness.eval.site_eval import (
    FUSED_DIR,
    aggregate_site_cell,
    array_tasks,
    fuse_site_cell,
    site_summary_table,
    steps_from_arrays,
    write_site_table,
)
from sim_harness.eval.site_replay import replay_site
from sim_harness.eval.site_report import write_fusion_results
from sim_harness.world.layouts import get_layout
from sim_harness.world.simulate import DroneSpec, SimConfig
from sim_harness.world.site_sim import write_simulated_site

PAIR = SimConfig(scene="rooftop", drone="avata", trajectory="mmaud:Avata", start_s=60.0,
                 duration_s=3.0, seed=7,
                 extra_drones=(DroneSpec(drone="m300", trajectory="mmaud:M300", start_s=60.0,
                                         rotate_deg=20.0),))
CELL = Cell("fixed:0.23", "classical")


def _two_drones() -> Truth:
    t = np.array([0.0, 1.0, 2.0])
    a = Truth(t=t, pos=np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]),
              present=np.array([True, True, True]))
    b = Truth(t=t, pos=np.array([[0.0, 10, 0], [1, 10, 0], [2, 10, 0]]),
              present=np.array([True, True, False]))
    return Truth.of_drones([a, b])


def test_the_one_target_truth_is_the_present_drone_nearest_the_position() -> None:
    truth = _two_drones()
    near = np.array([[0.0, 9, 0], [np.nan, np.nan, np.nan], [2, 9, 0]])
    pos, present = single_target_truth(truth, np.array([0.0, 1.0, 2.0]), near)
    # drone 1 is nearer at t=0; no preference at t=1 -> drone 0; drone 1 is gone at t=2
    np.testing.assert_allclose(pos, [[0, 10, 0], [1, 0, 0], [2, 0, 0]])
    assert present.tolist() == [True, True, True]
    one = truth.for_drone(1)
    pos1, pres1 = single_target_truth(one, np.array([0.5, 2.0]))
    np.testing.assert_allclose(pos1, one.position_at(np.array([0.5, 2.0])))
    assert pres1.tolist() == one.present_at(np.array([0.5, 2.0])).tolist()


def test_pooling_two_sessions_weights_by_steps_and_sums_the_counts() -> None:
    truth = _two_drones()
    t = np.array([0.0, 1.0, 2.0])
    # session 1: drone 0 tracked at 1 m off, drone 1 untracked; session 2: both exact
    m1 = compute_mot_metrics(truth, t, track_rows([(k, 1, (k, 1.0, 0)) for k in t]))
    m2 = compute_mot_metrics(truth, t, track_rows([(0.0, 5, (0, 0, 0)), (0.0, 6, (0, 10, 0)),
                                                   (1.0, 6, (1, 0, 0)), (1.0, 5, (1, 10, 0)),
                                                   (2.0, 6, (2, 0, 0))]))
    pooled = pool_mot([m1.as_dict(), m2.as_dict()])
    assert pooled["steps"] == 6 and pooled["sessions"] == 2
    assert pooled["gospa_mean"] == pytest.approx((m1.gospa.sum() + m2.gospa.sum()) / 6,
                                                 abs=1e-3)
    # drone 0: 3 steps at 1 m and 3 at 0 m; drone 1: 0 of 2 then 2 of 2 present steps
    assert pooled["E"][0] == pytest.approx(0.5)
    assert pooled["detect"] == [1.0, 0.5] and pooled["present_steps"] == [6, 4]
    assert pooled["id_switches"] == m2.id_switches == 2 and pooled["id_swap_events"] == 1
    with pytest.raises(ValueError, match="different cut-offs"):
        pool_mot([m1.as_dict(), compute_mot_metrics(truth, t, track_rows([]),
                                                    cutoff_m=2.0).as_dict()])


@pytest.fixture(scope="module")
def pair_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_simulated_site(PAIR, get_layout("triangle-3"),
                                tmp_path_factory.mktemp("pair") / "tri3")


def test_a_two_drone_site_gets_a_mot_block_of_every_confirmed_track(pair_site: Path,
                                                                    tmp_path: Path) -> None:
    bdir = tmp_path / "eval" / "rooftop-val-tri3-pair"
    runs = bdir / "runs"
    assert benchmark_sources("rooftop-val-tri3-pair") == "multi"
    assert benchmark_sources("rooftop-val-tri3") == "single"
    tasks = array_tasks([CELL], [pair_site], runs, LOCALIZER_ONNX, "multi")
    for t in tasks:
        res = run_task(t)  # each array's single-target metrics: nearest drone
        assert res["status"] == "ok" and res["metrics"]["steps"] > 0
    # the further bearings are stored and read back as the pipeline gave them (the array
    # that found the most: the front-end finds the second drone on some arrays only)
    task = max(tasks, key=lambda t: np.isfinite(load_steps(t.out_dir)["src_sigma"]).sum())
    stored = load_steps(task.out_dir)
    assert stored["src_u"].shape[:2] == stored["src_sigma"].shape == stored["src_score"].shape
    assert np.isfinite(stored["src_sigma"]).any(), "no further source on any array"
    back = steps_from_arrays(stored, read_session(task.session_dir, load_audio=False).utc0)
    n_src = np.isfinite(stored["src_sigma"]).sum(axis=1)
    assert [len(s.sources) for s in back] == n_src.tolist()
    for s, u in zip(back, stored["src_u"], strict=True):
        for j, d in enumerate(s.sources):
            np.testing.assert_allclose(d.u, u[j], atol=1e-6)
    no_src = {k: v for k, v in stored.items() if not k.startswith("src_")}
    assert all(s.sources == () for s in steps_from_arrays(no_src, back[0].utc_k))
    res = fuse_site_cell(CELL, pair_site, runs)
    mot = res["mot"]
    assert len(mot["E"]) == len(mot["detect"]) == 2 and mot["steps"] > 0
    assert mot["present_steps"][0] > 0 and mot["present_steps"][1] > 0
    assert mot["gospa_mean"] is not None and mot["gospa_mean"] > 0
    z = load_mot(runs / CELL.cell_id / pair_site.name / FUSED_DIR)
    assert (runs / CELL.cell_id / pair_site.name / FUSED_DIR / MOT_FILE).is_file()
    assert z["gospa"].shape == z["t"].shape and set(np.unique(z["truth_drone"])) == {0, 1}
    # what is stored is what was scored: recompute from the file
    again = compute_mot_metrics(_truth_of(z), z["t"], track_rows(
        [(t, i, p) for t, i, p in zip(z["track_t"], z["track_id"], z["track_pos"],
                                      strict=True)]))
    assert again.gospa_mean == pytest.approx(mot["gospa_mean"], abs=1e-3)
    # cuas replay SITE --sources multi: the same fusion of the same steps, the same block
    rep = replay_site(pair_site, CELL.policy, CELL.localizer, out_dir=tmp_path / "replay",
                      sources="multi")
    assert rep.mot is not None and rep.as_dict()["mot"] == rep.mot
    assert rep.mot["detect"] == pytest.approx(mot["detect"], abs=0.02)
    assert rep.mot["id_switches"] == mot["id_switches"]
    entry = aggregate_site_cell(CELL, [pair_site], runs, {pair_site.name: res})
    assert entry["mot"]["E"] == mot["E"] and entry["mot"]["sessions"] == 1
    assert entry["sessions_mot"][pair_site.name] == mot
    table = site_summary_table({"benchmark": "t", "quick": True, "aggregation": "pooled",
                                "cells": {CELL.name: entry}})
    assert "every confirmed fused track vs every drone" in table
    write_site_table(tmp_path / "m.csv", {CELL.name: entry})
    with open(tmp_path / "m.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["what"] == "fused" and rows[0]["mot_detect_1"] != ""
    assert rows[1]["what"] == "array a" and rows[1]["mot_gospa_mean"] == ""
    # cuas report: the mot table and the figure from what cuas eval wrote
    doc = {"benchmark": "rooftop-val-tri3-pair", "quick": False, "site": True,
           "aggregation": "pooled", "sessions": [pair_site.name], "cells": {CELL.name: entry}}
    (bdir / "metrics.json").write_text(json.dumps(doc, allow_nan=True))
    (bdir / "manifest.json").write_text(json.dumps({"sessions": [pair_site.name],
                                                    "session_dirs": [str(pair_site)]}))
    md = write_multi_results(tmp_path / "eval", tmp_path / "report", "cuas report ...")
    assert md is not None and (tmp_path / "report" / "img" /
                               "mot_rooftop-val-tri3-pair.png").stat().st_size > 0
    # the fusion section's figure of the same set (its rays end at the nearest drone)
    fusion_md = write_fusion_results(tmp_path / "eval", tmp_path / "report", {}, "...")
    assert fusion_md is not None
    assert (tmp_path / "report" / "img" / "fusion_rooftop-val-tri3-pair.png").is_file()
    # the per-flight-kind table of the same cells (sim_harness.eval.window_tradeoff)
    fusion_text = fusion_md.read_text()
    assert "Fused E by flight kind" in fusion_text
    assert f"| {CELL.name} | " in fusion_text.split("Fused E by flight kind")[1]
    text = md.read_text()
    assert f"| {CELL.name} | {mot['gospa_mean']:.2f} |" in text
    assert "ghost tracks" in text and "mot_rooftop-val-tri3-pair.png" in text


def _truth_of(z: dict[str, np.ndarray]) -> Truth:
    return Truth(t=z["truth_t"], pos=z["truth_pos"], present=z["truth_present"].astype(bool),
                 drone=z["truth_drone"])


def test_sessions_with_different_numbers_of_further_sources_concatenate() -> None:
    a = {"t_k": np.zeros(2), "src_sigma": np.full((2, 1), 0.1, np.float32),
         "src_u": np.zeros((2, 1, 3), np.float32), "src_score": np.ones((2, 1), np.float32)}
    b = {"t_k": np.ones(3), "src_sigma": np.full((3, 2), 0.2, np.float32),
         "src_u": np.zeros((3, 2, 3), np.float32), "src_score": np.ones((3, 2), np.float32)}
    c = concat_steps([a, b])
    assert c["src_u"].shape == (5, 2, 3) and c["src_sigma"].shape == (5, 2)
    assert np.isnan(c["src_sigma"][:2, 1]).all() and (c["src_sigma"][2:] == 0.2).all()
    assert c["t_k"].tolist() == [0, 0, 1, 1, 1]
