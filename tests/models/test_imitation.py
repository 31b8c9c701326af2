"""Grid search and imitation baselines on the toy cache, through their shipped runtime classes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gcs_plugin.loop.policies import GridSearchPolicy, ImitationPolicy
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import AcousticState
from models.imitation import ImitationArgs, build_baselines, oracle_unit_action, run_fixed
from models.policy_cache import make_toy_cache


def _tracker() -> Tracker:
    return Tracker(dt=0.1)


def test_grid_search_and_imitation(tmp_path: Path) -> None:
    cache = make_toy_cache(0, n_flights=2, n_steps=200, grid_W=(0.1, 0.22, 0.52, 1.16, 2.0),
                           grid_alpha=(0.5, 1.0))
    res = build_baselines(cache, _tracker, tmp_path, ImitationArgs(epochs=40))
    grid = json.loads((tmp_path / "grid.json").read_text())
    table = grid["table"]
    assert len(table) == len(cache.grid_W) * len(cache.grid_alpha)
    best = max(table, key=lambda r: r["reward"])
    assert grid["best"] == {"W": best["W"], "alpha": best["alpha"]}
    # the table's figures are those of a fixed run
    again = run_fixed(cache, _tracker, best["W"], best["alpha"]).summary()
    assert again["reward"] == best["reward"]
    g = GridSearchPolicy(tmp_path / "grid.json")
    assert best["W"] == g.act(AcousticState(0.5, 0.5, 0.5, 0.5)).W
    # the oracle's choice is the per-step minimum error of the grid
    f = cache.flights[0]
    a = oracle_unit_action(cache, f, 7)
    W = 0.1 + a[0] * 1.9
    i = int(np.argmin(np.abs(cache.grid_W - W)))
    j = int(np.argmin(np.abs(cache.grid_alpha - a[1])))
    errs = np.linalg.norm(f.p[7].astype(np.float64) - f.truth[7], axis=-1)
    assert errs[i, j] == errs.min()
    # the imitation MLP runs through onnxruntime and learned the oracle's tendency:
    # short windows for a clean probe, long ones for a poor one
    im = ImitationPolicy(tmp_path / "imitation.onnx")
    clean = im.act(AcousticState(0.95, 0.1, 0.9, 0.5))
    poor = im.act(AcousticState(0.45, 0.1, 0.9, 0.5))
    assert clean.W < poor.W
    card = json.loads((tmp_path / "imitation.json").read_text())
    assert card["onnx_parity_max_abs"] < 1e-5
    assert card["loss_per_epoch"][-1] < card["loss_per_epoch"][0]
    # imitating the oracle beats the best fixed window on this cache
    assert res["imitation_train"]["reward"] > best["reward"]
    assert res["oracle_train"]["E"] < res["imitation_train"]["E"]
