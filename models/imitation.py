"""Baselines of the paper's Table V that need training data: grid search and imitation.

Both read the stage III training cache (models.env, rooftop-train, frozen
localizer), whose grid windows are exactly the windows the localizer ran on,
so a fixed grid action or an oracle choice reads real localizer outputs.

- Grid search (`grid_search`): every fixed (W, alpha) of the cache grid is run
  over every present stretch of rooftop-train with a fresh tracker; the best is
  the one with the highest mean reward r_k (the PPO objective, so it is the
  fair fixed competitor of the learned policy). The whole table goes into
  `models/artifacts/grid.json` (gcs_plugin.loop.policies.GridSearchPolicy).
- Imitation (`train_imitation`): the oracle's action per step (the grid
  candidate with the smallest error E_k, as gcs_plugin OraclePolicy) is the
  label; the states are those seen when the oracle drives the tracker. An MLP
  4 -> 64 -> 64 -> 2 (ReLU, sigmoid output, the actor's architecture) is fitted
  by mean squared error on the unit actions (Adam), and exported with the
  actor's ONNX contract to `models/artifacts/imitation.onnx` + `.json`.

Glossary: S steps, G_W x G_A grid, B batch.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from gcs_plugin.artifacts import GRID_JSON, IMITATION_ONNX, write_card
from gcs_plugin.loop.policy import StateControl, action_to_unit
from gcs_plugin.types import Action
from models.env import Rollout, WindowEnv, rollout, step_error
from models.policy_cache import FlightCache, PolicyCache
from models.policy_net import export_state_action

LONG_EPISODE = 10 ** 9
"""episode_steps of the evaluation envs: one episode per present stretch."""


def run_fixed(cache: PolicyCache, tracker_factory: Any, W: float, alpha: float,
              reward_error: str = "E") -> Rollout:
    """A fixed (W, alpha) over every present stretch of the cache (reward_error: models.env)."""
    env = WindowEnv(cache, tracker_factory, episode_steps=LONG_EPISODE,
                    reward_error=reward_error)
    a = action_to_unit(Action(W=W, alpha=alpha))
    return rollout(env, lambda obs, f, k: a)


def grid_search(cache: PolicyCache, tracker_factory: Any, reward_error: str = "E"
                ) -> dict[str, Any]:
    """Every grid (W, alpha) on the cache; the best by mean reward (its error term
    `reward_error`, models.env.step_error; "E" in the table is that error). JSON-ready."""
    table = []
    for W in cache.grid_W:
        for alpha in cache.grid_alpha:
            s = run_fixed(cache, tracker_factory, float(W), float(alpha),
                          reward_error).summary()
            table.append({"W": float(W), "alpha": float(alpha), "reward": s["reward"],
                          "E": s["E"], "steps": s["steps"]})
    best = max(table, key=lambda r: r["reward"])
    return {"best": {"W": best["W"], "alpha": best["alpha"]}, "reward_error": reward_error,
            "criterion": "highest mean reward r_k = -E - 0.2 W~ - 0.1 (1 - xi) over the "
                         "present steps of the training cache (the PPO objective)",
            "best_E_min": min(table, key=lambda r: r["E"]),
            "table": table}


def oracle_unit_action(cache: PolicyCache, f: FlightCache, k: int,
                       reward_error: str = "E") -> np.ndarray:
    """(2,) unit action of the grid candidate with the smallest error at step k (uses truth;
    the error of models.env.step_error)."""
    E = step_error(f.p[k].astype(np.float64), f.truth[k], reward_error)  # (G_W, G_A)
    i, j = np.unravel_index(int(np.argmin(E)), E.shape)
    return action_to_unit(Action(W=float(cache.grid_W[i]), alpha=float(cache.grid_alpha[j])))


def run_oracle(cache: PolicyCache, tracker_factory: Any, reward_error: str = "E") -> Rollout:
    """The oracle over every present stretch (its states carry the xi_bar it produces)."""
    env = WindowEnv(cache, tracker_factory, episode_steps=LONG_EPISODE,
                    reward_error=reward_error)
    return rollout(env, lambda obs, f, k: oracle_unit_action(cache, f, k, reward_error))


@dataclass
class ImitationArgs:
    """Settings of the imitation MLP (written into imitation.json)."""

    seed: int = 0
    """torch seed (init and minibatch order)"""
    epochs: int = 60
    """passes over the oracle dataset"""
    batch_size: int = 256
    """minibatch size"""
    learning_rate: float = 1e-3
    """Adam learning rate"""
    hidden: int = 64
    """units of each of the two hidden layers (as the actor)"""


def make_mlp(hidden: int = 64) -> Any:
    """state (B, 4) -> unit action (B, 2): Linear-ReLU-Linear-ReLU-Linear-Sigmoid."""

    return nn.Sequential(nn.Linear(4, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, 2), nn.Sigmoid())


def train_imitation(states: np.ndarray, actions: np.ndarray,
                    args: ImitationArgs) -> tuple[Any, list[float]]:
    """Fit the MLP to (states (S, 4), unit actions (S, 2)) by MSE. Returns (module, loss/epoch)."""

    if states.ndim != 2 or states.shape[1] != 4 or actions.shape != (states.shape[0], 2):
        raise ValueError(f"need states (S, 4) and actions (S, 2), got {states.shape}, "
                         f"{actions.shape}")
    torch.manual_seed(args.seed)
    net = make_mlp(args.hidden)
    opt = torch.optim.Adam(net.parameters(), lr=args.learning_rate)
    X = torch.from_numpy(states.astype(np.float32))
    Y = torch.from_numpy(actions.astype(np.float32))
    gen = torch.Generator().manual_seed(args.seed)
    losses = []
    for _ in range(args.epochs):
        perm = torch.randperm(X.shape[0], generator=gen)
        tot = 0.0
        for b0 in range(0, X.shape[0], args.batch_size):
            idx = perm[b0:b0 + args.batch_size]
            loss = torch.mean((net(X[idx]) - Y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += loss.item() * idx.numel()
        losses.append(tot / X.shape[0])
    return net.eval(), losses


def build_baselines(cache: PolicyCache, tracker_factory: Any, artifacts: Path,
                    args: ImitationArgs | None = None, reward_error: str = "E"
                    ) -> dict[str, Any]:
    """Grid search -> grid.json; oracle dataset -> imitation MLP -> imitation.onnx + .json
    (the reward's and the oracle's error: `reward_error`, models.env.step_error)."""

    iargs = args or ImitationArgs()
    t0 = time.perf_counter()
    grid = grid_search(cache, tracker_factory, reward_error)
    grid["cache_meta"] = cache.meta
    grid["wall_s"] = time.perf_counter() - t0
    write_card(artifacts / GRID_JSON.name, grid)
    t1 = time.perf_counter()
    orc = run_oracle(cache, tracker_factory, reward_error)
    net, losses = train_imitation(orc.states, orc.actions, iargs)
    exp = export_state_action(net, 4, artifacts / IMITATION_ONNX.name)
    with torch.no_grad():
        fit = net(torch.from_numpy(orc.states.astype(np.float32))).numpy()
    imitated = rollout(WindowEnv(cache, tracker_factory, episode_steps=LONG_EPISODE,
                                 reward_error=reward_error),
                       lambda obs, f, k: net(torch.from_numpy(obs[None]))[0].detach().numpy())
    card = {
        "model": "imitation MLP 4-64-64-2 (ReLU, sigmoid output) of the oracle's actions",
        "inputs": {"state": "float32 [B, 4] = [Q, D, C_clo, xi_bar_{k-1}] in [0, 1]"},
        "outputs": {"action": "float32 [B, 2] = [a_W, a_feat] in [0, 1]"},
        **StateControl().to_card(),
        "args": asdict(iargs), "loss_per_epoch": losses,
        "train_mse": float(np.mean((fit - orc.actions) ** 2)),
        "onnx_parity_max_abs": exp.max_abs_diff,
        "oracle_on_train": orc.summary(), "imitation_on_train_cache": imitated.summary(),
        "training_data": cache.meta, "wall_s": time.perf_counter() - t1,
    }
    write_card(artifacts / IMITATION_ONNX.name, card)
    return {"grid": grid["best"], "imitation_train": imitated.summary(),
            "oracle_train": orc.summary()}
