"""Policy baselines: adaptive (ONNX actor), grid, heuristic, imitation, oracle; `--policy NAME`."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from adapters.session import read_session, write_session
from gcs_plugin.acoustic.registry import make_localizer
from gcs_plugin.loop.policies import (
    SITE_ACTOR_ONNX,
    GridSearchPolicy,
    HeuristicPolicy,
    OnnxActorPolicy,
    PolicyContext,
    make_policy,
)
from gcs_plugin.loop.policy import W_MAX, W_MIN, unit_to_action
from gcs_plugin.types import AcousticState
from sim_harness.eval.oracle import ORACLE_ALPHA, ORACLE_W, OraclePolicy
from sim_harness.eval.replay import replay_session
from sim_harness.world.simulate import SimConfig, simulate_session

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("sess") / "rooftop"
    cfg = SimConfig(scene="rooftop", array="mmaud-rig", drone="mavic2",
                    trajectory="mmaud:Mavic2", start_s=40.0, duration_s=3.2, seed=3)
    write_session(simulate_session(cfg), d)
    return d


class NumpyActor:
    """A 4-64-64-2 ReLU MLP with a sigmoid output, in numpy (the reference)."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        sizes = [(4, 64), (64, 64), (64, 2)]
        self.W = [rng.normal(0, 1.5 / np.sqrt(i), (i, o)).astype(np.float32) for i, o in sizes]
        self.b = [rng.normal(0, 0.3, o).astype(np.float32) for _, o in sizes]

    def __call__(self, s: np.ndarray) -> np.ndarray:
        h = np.maximum(s @ self.W[0] + self.b[0], 0)
        h = np.maximum(h @ self.W[1] + self.b[1], 0)
        return 1 / (1 + np.exp(-(h @ self.W[2] + self.b[2])))

    def to_onnx(self, path: Path) -> Path:
        inits = []
        nodes = []
        x = "state"
        for i, (w, b) in enumerate(zip(self.W, self.b, strict=True)):
            inits += [numpy_helper.from_array(w, f"W{i}"), numpy_helper.from_array(b, f"b{i}")]
            nodes.append(helper.make_node("Gemm", [x, f"W{i}", f"b{i}"], [f"g{i}"]))
            x = f"g{i}"
            if i < 2:
                nodes.append(helper.make_node("Relu", [x], [f"r{i}"]))
                x = f"r{i}"
        nodes.append(helper.make_node("Sigmoid", [x], ["action"]))
        graph = helper.make_graph(
            nodes, "actor", [helper.make_tensor_value_info("state", TensorProto.FLOAT, ["B", 4])],
            [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["B", 2])], inits)
        onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
        return path


@pytest.fixture(scope="module")
def actor_path(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, NumpyActor]:
    ref = NumpyActor(0)
    return ref.to_onnx(tmp_path_factory.mktemp("actor") / "actor.onnx"), ref


def test_onnx_actor_policy_matches_reference_and_applies_card_mask(actor_path) -> None:
    path, ref_actor = actor_path
    pol = OnnxActorPolicy(path)
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = AcousticState(*rng.random(4).tolist())
        ref = ref_actor(s.as_vector()[None])[0]
        a = pol.act(s)
        expect = unit_to_action(ref)
        assert abs(a.W - expect.W) < 1e-5 and abs(a.alpha - expect.alpha) < 1e-6
        assert W_MIN <= a.W <= W_MAX and 0 <= a.alpha <= 1
    # a card that masks Q and D and turns feature control off
    masked = path.parent / "masked.onnx"
    masked.write_bytes(path.read_bytes())
    masked.with_suffix(".json").write_text(json.dumps(
        {"state_mask": [False, False, True, True], "mask_value": 0.0, "feature_control": False}))
    mp = OnnxActorPolicy(masked)
    s1, s2 = AcousticState(0.9, 0.1, 0.5, 0.5), AcousticState(0.1, 0.9, 0.5, 0.5)
    assert mp.act(s1) == mp.act(s2)
    assert mp.act(s1).alpha == 1.0
    ref = ref_actor(np.array([[0.0, 0.0, 0.5, 0.5]], np.float32))[0]
    assert abs(mp.act(s1).W - unit_to_action(ref).W) < 1e-5


def test_registry_names_and_errors(tmp_path: Path, actor_path) -> None:
    path, _ = actor_path
    assert make_policy(f"adaptive:{path}").name == "adaptive"
    assert make_policy(f"imitation:{path}").name == "imitation"
    assert isinstance(make_policy("heuristic"), HeuristicPolicy)
    with pytest.raises(FileNotFoundError, match="nothere.onnx"):
        make_policy(f"adaptive:{tmp_path / 'nothere.onnx'}")
    with pytest.raises(FileNotFoundError, match="grid.json"):
        make_policy(f"grid:{tmp_path / 'grid.json'}")
    (tmp_path / "grid.json").write_text(json.dumps({"best": {"W": 0.3, "alpha": 0.5}}))
    g = make_policy(f"grid:{tmp_path / 'grid.json'}")
    assert isinstance(g, GridSearchPolicy)
    assert g.act(AcousticState(0, 0, 0, 0)) == g.act(AcousticState(1, 1, 1, 1))
    assert g.act(AcousticState(0, 0, 0, 0)).W == 0.3
    (tmp_path / "bad.json").write_text(json.dumps({"best": {"W": 9.0, "alpha": 0.5}}))
    with pytest.raises(ValueError, match="W=9.0"):
        GridSearchPolicy(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="no argument"):
        make_policy("heuristic:3")


def test_site_policies_take_the_site_artifacts_or_a_path(tmp_path: Path, actor_path) -> None:
    path, _ = actor_path
    site = make_policy(f"adaptive-site:{path}")
    assert isinstance(site, OnnxActorPolicy) and site.name == "adaptive-site"
    if not SITE_ACTOR_ONNX.is_file():
        with pytest.raises(FileNotFoundError, match="site_actor.onnx"):
            make_policy("adaptive-site")
    (tmp_path / "site_grid.json").write_text(json.dumps({"best": {"W": 0.88, "alpha": 1.0}}))
    g = make_policy(f"grid-site:{tmp_path / 'site_grid.json'}")
    assert g.act(AcousticState(0, 0, 0, 0)).W == 0.88


def test_heuristic_rules() -> None:
    h = HeuristicPolicy()
    clean = h.act(AcousticState(Q=0.9, D=0.0, C_clo=1.0, xi_bar=1.0))
    poor = h.act(AcousticState(Q=0.1, D=0.5, C_clo=0.3, xi_bar=0.1))
    assert abs(clean.W - W_MIN) < 1e-12 and clean.alpha == 1.0
    assert poor.W > 1.5 and poor.alpha == 0.5
    # W never falls when any cue gets worse
    rng = np.random.default_rng(1)
    for _ in range(200):
        s = rng.random(4)
        worse = s.copy()
        i = rng.integers(4)
        worse[i] = worse[i] + (1 - worse[i]) * 0.5 if i == 1 else worse[i] * 0.5
        w_worse = h.act(AcousticState(*worse.tolist())).W
        assert w_worse >= h.act(AcousticState(*s.tolist())).W - 1e-12
    with pytest.raises(ValueError, match="gamma"):
        HeuristicPolicy(gamma=0.0)


def test_oracle_refuses_sessions_without_truth(session_dir: Path, tmp_path: Path) -> None:
    s = read_session(session_dir)
    loc = make_localizer("classical", s.geometry, full_scale_pa=s.full_scale_pa)
    no_truth = dataclasses.replace(s, truth=None)
    with pytest.raises(ValueError, match="ground truth"):
        make_policy("oracle", PolicyContext(localizer=loc, session=no_truth))
    d = tmp_path / "notruth"
    write_session(no_truth, d)
    assert not (d / "truth.csv").exists()
    with pytest.raises(ValueError, match="ground truth"):
        replay_session(d, policy_spec="oracle", out_dir=tmp_path / "out")
    # and through the CLI: exit 2 and one line naming the problem
    proc = subprocess.run([sys.executable, "-m", "cuas.cli", "replay", str(d), "--policy",
                           "oracle", "--out", str(tmp_path / "cli")], capture_output=True,
                          text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 2
    assert "ground truth" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_oracle_picks_the_minimum_error_candidate(session_dir: Path, tmp_path: Path) -> None:
    s = read_session(session_dir)
    loc = make_localizer("classical", s.geometry, full_scale_pa=s.full_scale_pa)
    oracle = OraclePolicy(s.truth, loc, s.audio, s.fs)
    with pytest.raises(RuntimeError, match="begin_step"):
        oracle.act(AcousticState(0.5, 0.5, 0.5, 0.5))
    res = replay_session(session_dir, policy_spec="oracle", out_dir=tmp_path / "o")
    w_fix = ORACLE_W[5]
    fixed = replay_session(session_dir, policy_spec=f"fixed:{w_fix}", alpha=ORACLE_ALPHA[-1],
                           out_dir=tmp_path / "f")
    assert [r.t_k for r in res.steps] == [r.t_k for r in fixed.steps]
    assert res.truth is not None
    checked = 0
    for r, f, gt in zip(res.steps, fixed.steps, res.truth, strict=True):
        w_used = f.estimate.W
        if w_used < w_fix - 1.5 / s.fs:  # the fixed window was shrunk at an edge
            continue
        e_o = np.linalg.norm(r.estimate.p - gt)
        e_f = np.linalg.norm(f.estimate.p - gt)
        assert e_o <= e_f + 1e-9
        checked += 1
        # the chosen candidate is the argmin over all candidates that fit
        assert (r.action.W, r.action.alpha) in {(w, a) for w in ORACLE_W for a in ORACLE_ALPHA}
    assert checked >= 5
    assert res.metrics is not None and fixed.metrics is not None
    assert res.metrics.E < fixed.metrics.E
