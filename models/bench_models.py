"""`make bench` suites "models" and "ppo": the models' latency at run time, one thread each.

"models" (`bench`): localizer latency, onnxruntime vs PyTorch.

Median wall time of one `localize` call of the shipped artifact through
`OnnxLocalizer` (the plugin's path) at W = 0.23 s and 2.0 s; baseline: the
network of the card's architecture in PyTorch (eager, sequential reference
scan, `torch.set_num_threads(1)`), measured in the same run. Its weights are
freshly initialised (the checkpoint is not shipped): the cost is the same.

"ppo" (`bench_ppo`): one window-policy decision, described in its docstring.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.utils import ConstantSchedule

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer
from gcs_plugin.artifacts import ACTOR_ONNX, LOCALIZER_ONNX, read_card
from gcs_plugin.loop.policies import HeuristicPolicy, OnnxActorPolicy
from gcs_plugin.types import AcousticState
from models.localizer import LocalizerConfig, MambaLocalizer
from models.policy_net import DeterministicActor, SigmoidGaussianActorCriticPolicy, export_actor
from sim_harness.bench.rows import BenchRow

GOALS_MS = {0.23: 3.0, 2.0: 15.0}


def _median_ms(fn: object, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def bench(quick: bool) -> list[BenchRow]:
    card = read_card(LOCALIZER_ONNX)
    geo = ArrayGeometry(mic_positions=np.asarray(card["mic_positions_m"]), fs=int(card["fs"]),
                        array_id="bench")
    loc = OnnxLocalizer(LOCALIZER_ONNX, geo, intra_op_threads=1)
    model = MambaLocalizer(LocalizerConfig.from_json_dict(card["architecture"])).eval()
    reps = 5 if quick else 30
    rows = []
    rng = np.random.default_rng(0)
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for W, goal in GOALS_MS.items():
            x = (0.01 * rng.standard_normal((geo.n_mics, int(W * geo.fs)))).astype(np.float32)
            loc.localize(x, 1.0)  # warm-up
            ort_ms = _median_ms(lambda x=x: loc.localize(x, 1.0), reps)
            xt = torch.from_numpy(x)[None]
            al = torch.tensor([1.0])
            with torch.no_grad():
                model(xt, al)
                pt_ms = _median_ms(lambda xt=xt, al=al: model(xt, al), max(3, reps // 3))
            rows.append(BenchRow(suite="models",
                                 name=f"localizer onnxruntime W={W:g} s, 1 thread",
                                 value=ort_ms, unit="ms",
                                 baseline_name="same network, PyTorch 1 thread",
                                 baseline_value=pt_ms, goal=f"< {goal:g} ms", met=ort_ms < goal))
    finally:
        torch.set_num_threads(prev)
    return rows


def bench_ppo(quick: bool) -> list[BenchRow]:
    """`cuas bench --suite ppo`: per-step cost of the window policy at run time.

    Rows: median latency of one decision (state -> Action) of the shipped actor through
    gcs_plugin.loop.policies.OnnxActorPolicy (onnxruntime, 1 thread), baseline the same
    actor in torch (1 thread); and of the HeuristicPolicy (numpy), same baseline. If
    models/artifacts/actor.onnx is missing, a freshly initialised actor of the same
    architecture is timed (the row name says so).
    """
    torch.set_num_threads(1)
    obs = spaces.Box(0.0, 1.0, (4,), np.float32)
    act = spaces.Box(0.0, 1.0, (2,), np.float32)
    torch.manual_seed(0)
    fresh = SigmoidGaussianActorCriticPolicy(obs, act, ConstantSchedule(3e-4))
    torch_actor = DeterministicActor(fresh)
    tmp = None
    path = ACTOR_ONNX
    label = "shipped actor.onnx"
    if not path.is_file():
        tmp = tempfile.TemporaryDirectory()
        path = export_actor(fresh, Path(tmp.name) / "actor.onnx", n_parity=64).path
        label = "fresh actor (no shipped actor.onnx)"
    pol = OnnxActorPolicy(path)
    heur = HeuristicPolicy()
    rng = np.random.default_rng(0)
    states = [AcousticState(*rng.random(4).tolist()) for _ in range(64)]
    reps = 300 if quick else 3000

    def median_us(fn: Any) -> float:
        for s in states[:8]:
            fn(s)
        ts = []
        for i in range(reps):
            s = states[i % len(states)]
            t0 = time.perf_counter()
            fn(s)
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts) * 1e6)

    def torch_step(s: AcousticState) -> Any:
        with torch.no_grad():
            return torch_actor(torch.from_numpy(s.as_vector()[None]))

    t_torch = median_us(torch_step)
    t_onnx = median_us(pol.act)
    t_heur = median_us(heur.act)
    if tmp is not None:
        tmp.cleanup()
    return [
        BenchRow("ppo", f"policy decision, {label}, onnxruntime 1 thread", t_onnx, "us",
                 "same actor in torch, 1 thread", t_torch, "< 100 us", t_onnx < 100.0),
        BenchRow("ppo", "policy decision, heuristic (numpy)", t_heur, "us",
                 "actor in torch, 1 thread", t_torch, "< 100 us", t_heur < 100.0),
    ]
