"""`cuas eval`: replay every session of a benchmark with every (policy, localizer) cell.

Glossary: S sessions, K steps of one session (10 Hz), C cells.

A *cell* is one way of localizing: a window policy (`--policy` spec of
gcs_plugin.loop.policies.make_policy), a localizer (one of
gcs_plugin.acoustic.registry.LOCALIZER_NAMES: `classical`, `classical+refl`, `onnx`) and a
window anchor (`centre`, the paper's, or `causal`: the window ends at t_k).
The default plan (the rows of the report's tables):

- our model (`onnx`): adaptive, fixed 0.1/0.23/0.5/1.0/2.0 s, grid, heuristic,
  imitation, oracle, every state-ablation actor found in models/artifacts
  (`actor*.onnx` whose card has `state_mask` or `feature_control`), and, once
  the adaptive cell is done, *Ours-Fixed*: a fixed window at the adaptive
  cell's mean window (rounded to 0.01 s);
- the classical localizer at the same fixed windows and with the heuristic policy
  (the only adaptive policy that needs no learned artifact);
- the classical localizer with range from the ground reflection (`classical+refl`) at the
  same fixed windows and with its own PPO controller (`models/artifacts/refl_actor.onnx`);
- causal windows at 0.23, 1.0 and 2.0 s (rooftop benchmarks only, as in the paper);
- the constant predictor (sim_harness.eval.baselines: the mean rooftop-train position).

`--policies` / `--localizers` replace the plan by their cross product.

Outputs under OUT/BENCH (BENCH-quick with --quick):

    runs/CELL_ID/SESSION/result.json   metrics of one (session, cell) and its fingerprint
    runs/CELL_ID/SESSION/steps.npz     per step: t_k, est, truth, present, W, alpha, L_i, state,
                                       localized, and what is sent: confirmed, track (confirmed
                                       track at t_k), t_out, cue (track predicted to t_out),
                                       truth_out, present_out (truth at t_out)
    runs/CELL_ID/SESSION/tracks.csv    the replay's tracks file
    sessions.csv                       one row per (cell, session): Table I columns, then
                                       E_track, E_cue, detect, false_cue_s, cue_steps
    metrics.csv, metrics.json          one row per cell, pooled over ALL steps of ALL
                                       sessions (not a mean of per-session means)
    manifest.json                      commit, command, model cards, cells, missing cells

`--out` is new, empty or an earlier `cuas eval`'s output (resumed, see below);
another non-empty directory needs `--force`; a session directory is refused even
with it (adapters.output_dir).

Resumable: a (session, cell) whose result.json exists with the same
fingerprint (cell spec + sha256 of every artifact file it uses) is not
recomputed. A cell whose artifact is missing (e.g. actor.onnx before the PPO
run lands) is recorded as `missing` with the reason, never filled in.
Replays run in `--jobs` processes (spawned; one BLAS thread each), so the L_i
they measure is per-core compute on a shared machine.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from adapters.output_dir import OUTPUT_MARKER, prepare_output_dir
from adapters.session import TRUTH_FILE, SessionError, read_session, read_truth
from gcs_plugin.acoustic.registry import CLASSICAL_NAMES, LOCALIZER_NAMES, REFLECTION_LOCALIZER
from gcs_plugin.artifacts import (
    ACTOR_ONNX,
    ARTIFACTS_DIR,
    CLASSICAL_JSON,
    GRID_JSON,
    IMITATION_ONNX,
    LOCALIZER_ONNX,
    REFL_ACTOR_ONNX,
)
from gcs_plugin.loop.policy import STEP_RATE_HZ
from sim_harness.eval.baselines import constant_prediction, mean_training_position
from sim_harness.eval.metrics import (
    CUE_METRIC_KEYS,
    METRIC_KEYS,
    CueMetrics,
    Metrics,
    compute_cue_metrics,
    compute_metrics,
    coverage,
)
from sim_harness.eval.replay import replay_session
from sim_harness.world.benchmarks import SITE_BENCHMARKS, get_benchmark, materialize_benchmark

REPO = Path(__file__).resolve().parents[2]
DEFAULT_CACHE = REPO / "data_cache"
EVAL_BENCHMARKS = ("rooftop-test", "carpark-test", "rooftop-val", "rooftop-test-alt")
"""Single-array benchmarks `cuas eval` scores (rooftop-test-alt: rooftop-test's flights
through the held-out second synthesis path, sim_harness.world.alt_synthesis; reported only)."""
MULTI_DRONE_BENCHMARKS = ("rooftop-test-pair", "rooftop-val-pair")
"""Single-array benchmarks of several drones: `cuas eval` scores them with
sim_harness.eval.multi_eval (every confirmed track vs every drone, direction per drone)."""
FIXED_WINDOWS = (0.1, 0.23, 0.5, 1.0, 2.0)
CAUSAL_WINDOWS = (0.23, 1.0, 2.0)
LEARNED_POLICIES = ("adaptive", "grid", "heuristic", "imitation", "oracle")
AGGREGATION = "pooled over all steps of all sessions (not a mean of per-session means)"
STEP_KEYS = ("t_k", "est", "truth", "present", "W", "alpha", "L_i", "state", "localized",
             "confirmed", "track", "t_out", "cue", "truth_out", "present_out")
ALL_METRIC_KEYS = METRIC_KEYS + CUE_METRIC_KEYS
"""The keys of every `metrics` dict of result.json / metrics.json and the metric columns of
the CSVs: the paper's Table I, then the cue metrics (sim_harness.eval.metrics)."""


@dataclass(frozen=True)
class Cell:
    """One way of localizing: a row of the tables.

    Attributes:
        policy: `--policy` spec ("constant" = the constant predictor, no audio).
        localizer: one of LOCALIZER_NAMES ("" for the constant predictor).
        anchor: "centre" or "causal".
        label: short policy name in tables (default: the spec).
        role: why the cell is there: "plan", "ours-fixed", "ablation", "causal", "constant".
    """

    policy: str
    localizer: str
    anchor: str = "centre"
    label: str = ""
    role: str = "plan"

    @property
    def name(self) -> str:
        """The row key in metrics.json: LABEL@LOCALIZER[+causal], or "constant"."""
        if self.policy == "constant":
            return "constant"
        lab = self.label or self.policy
        return f"{lab}@{self.localizer}" + ("+causal" if self.anchor == "causal" else "")

    @property
    def cell_id(self) -> str:
        """Filesystem-safe directory name of the cell."""
        safe = "".join(ch if ch.isalnum() or ch in "._-" else "-" for ch in self.name)
        return safe + "_" + hashlib.sha256(self.name.encode()).hexdigest()[:6]


REFLECTION_ACTOR = REFL_ACTOR_ONNX.name
"""The PPO window controller trained for the classical+refl localizer (docs/ppo.md)."""


def fixed_spec(W: float) -> str:
    """Canonical `fixed:W` spec (W in s, shortest decimal)."""
    return f"fixed:{float(W):g}"


# -- artifacts -----------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cell_artifacts(cell: Cell, localizer_model: Path) -> dict[str, Path]:
    """Files a cell needs: name -> path (whether or not they exist)."""
    out: dict[str, Path] = {}
    if cell.localizer == "onnx":
        out["localizer"] = localizer_model
    elif cell.localizer in CLASSICAL_NAMES and \
            CLASSICAL_JSON.is_file():
        out["classical_calibration"] = CLASSICAL_JSON
    name, _, arg = cell.policy.partition(":")
    if name in ("adaptive", "imitation"):
        default = ACTOR_ONNX if name == "adaptive" else IMITATION_ONNX
        out["policy"] = Path(arg) if arg else default
    elif name == "grid":
        out["policy"] = Path(arg) if arg else GRID_JSON
    return out


def missing_reason(cell: Cell, localizer_model: Path) -> str | None:
    """Why a cell cannot run yet (a missing artifact), or None."""
    for what, path in cell_artifacts(cell, localizer_model).items():
        if not path.is_file():
            shown = path.resolve().relative_to(REPO) if path.resolve().is_relative_to(REPO) \
                else path
            return f"{what} artifact {shown} does not exist"
    if cell.localizer == "onnx":
        try:
            # deliberately function-local: probes whether onnxruntime imports here
            import gcs_plugin.acoustic.onnx_localizer  # noqa: F401
        except ModuleNotFoundError as exc:
            return f"ONNX localizer runtime not available ({exc})"
    return None


SOURCES_LAYOUT = "every-detection"
"""What a multi-source replay's StepResult.sources holds (part of the fingerprint, so a
change makes older multi-source results stale): every detection of the front-end, strongest
first (earlier: only those away from the localizer's direction)."""


def fingerprint(cell: Cell, localizer_model: Path, sources: str = "single") -> str:
    """sha256 of the cell spec and of every artifact it uses (what makes a result stale);
    sources "multi" (a multi-source replay) is part of it, "single" leaves it as it was."""
    arts = {k: _sha256(p) for k, p in sorted(cell_artifacts(cell, localizer_model).items())
            if p.is_file()}
    spec: dict[str, Any] = {"policy": cell.policy, "localizer": cell.localizer,
                            "anchor": cell.anchor, "artifacts": arts}
    if sources != "single":
        spec["sources"] = f"{sources}/{SOURCES_LAYOUT}"
    desc = json.dumps(spec, sort_keys=True)
    return hashlib.sha256(desc.encode()).hexdigest()


def ablation_actors(artifacts: Path = ARTIFACTS_DIR) -> list[tuple[Path, dict[str, Any]]]:
    """State/feature-control ablation actors: (onnx path, card) for every `actor*.onnx`
    other than actor.onnx whose card names `state_mask` or `feature_control`."""
    out = []
    for p in sorted(artifacts.glob("actor*.onnx")):
        card_path = p.with_suffix(".json")
        if p.name == "actor.onnx" or not card_path.is_file():
            continue
        try:
            card = json.loads(card_path.read_text())
        except json.JSONDecodeError:
            continue
        if isinstance(card, dict) and ("state_mask" in card or "feature_control" in card):
            out.append((p, card))
    return out


def model_cards(artifacts: Path = ARTIFACTS_DIR) -> dict[str, Any]:
    """Every model card (`*.json`) in models/artifacts, with the sha256 of its artifact."""
    cards: dict[str, Any] = {}
    for card in sorted(artifacts.glob("*.json")):
        try:
            data: Any = json.loads(card.read_text())
        except json.JSONDecodeError as exc:
            data = {"error": f"not valid JSON: {exc}"}
        art = card.with_suffix(".onnx")
        cards[card.name] = {"card": data,
                            "artifact": art.name if art.is_file() else None,
                            "artifact_sha256": _sha256(art) if art.is_file() else None}
    return cards


def git_commit(repo: Path = REPO) -> str:
    """HEAD commit (+ "-dirty" when tracked files differ), or "unknown"."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True,
                              text=True, check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=repo, capture_output=True, text=True, check=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


# -- plan ----------------------------------------------------------------------------------
def default_plan(benchmark: str, localizers: Sequence[str],
                 causal_windows: Sequence[float] | None,
                 artifacts: Path = ARTIFACTS_DIR) -> list[Cell]:
    """The cells of the report's tables (module docstring), before Ours-Fixed."""
    cells: list[Cell] = []
    for loc in localizers:
        if loc == "onnx":
            cells += [Cell("adaptive", loc)]
            cells += [Cell(fixed_spec(w), loc) for w in FIXED_WINDOWS]
            cells += [Cell(p, loc) for p in LEARNED_POLICIES if p != "adaptive"]
            cells += [Cell(f"adaptive:{p}", loc, label=p.stem, role="ablation")
                      for p, _ in ablation_actors(artifacts)]
        elif loc == REFLECTION_LOCALIZER:
            cells += [Cell(fixed_spec(w), loc) for w in FIXED_WINDOWS]
            if (artifacts / REFLECTION_ACTOR).is_file():
                cells += [Cell(f"adaptive:{artifacts / REFLECTION_ACTOR}", loc,
                               label="adaptive-refl")]
        else:
            cells += [Cell(fixed_spec(w), loc) for w in FIXED_WINDOWS]
            cells += [Cell("heuristic", loc)]
    cw = (CAUSAL_WINDOWS if benchmark.startswith("rooftop") else ()) \
        if causal_windows is None else tuple(causal_windows)
    for loc in [v for v in localizers if v != REFLECTION_LOCALIZER]:
        cells += [Cell(fixed_spec(w), loc, anchor="causal", role="causal") for w in cw]
    cells.append(Cell("constant", "", role="constant"))
    return cells


def exclude_cells(cells: Sequence[Cell], exclude: Sequence[str]) -> list[Cell]:
    """The cells whose policy name (before ':') is not in `exclude`; 'ablation' in it also
    drops the Table IV ablation actors (role "ablation")."""
    return [c for c in cells if c.policy.partition(":")[0] not in exclude
            and not (c.role == "ablation" and "ablation" in exclude)]


def explicit_plan(policies: Sequence[str], localizers: Sequence[str],
                  causal_windows: Sequence[float] | None) -> list[Cell]:
    """Cross product of --policies and --localizers (+ causal cells, + constant)."""
    cells = []
    for loc in localizers:
        for pol in policies:
            if pol == "constant":
                continue
            name, _, arg = pol.partition(":")
            spec = fixed_spec(float(arg)) if name == "fixed" and arg else pol
            cells.append(Cell(spec, loc))
    for loc in localizers:
        cells += [Cell(fixed_spec(w), loc, anchor="causal", role="causal")
                  for w in (causal_windows or ())]
    if "constant" in policies:
        cells.append(Cell("constant", "", role="constant"))
    return _dedupe(cells)


def _dedupe(cells: list[Cell]) -> list[Cell]:
    seen: dict[str, Cell] = {}
    for c in cells:
        seen.setdefault(c.name, c)
    return list(seen.values())


# -- one (session, cell) ---------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """One replay: a cell on a session; results go to out_dir."""

    cell: Cell
    session_dir: Path
    out_dir: Path
    fingerprint: str
    localizer_model: Path
    sources: str = "single"


def _atomic_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, allow_nan=True) + "\n")
    tmp.replace(path)


def result_path(task: Task) -> Path:
    """result.json of a task (its existence with the task's fingerprint = done)."""
    return task.out_dir / "result.json"


def is_done(task: Task) -> bool:
    """Whether the task's result exists with the same fingerprint."""
    p = result_path(task)
    if not p.is_file() or not (task.out_dir / "steps.npz").is_file():
        return False
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError:
        return False
    return bool(data.get("fingerprint") == task.fingerprint and data.get("status") == "ok"
                and data.get("step_keys") == list(STEP_KEYS))


def _save_steps(out_dir: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = out_dir / f"steps.tmp{os.getpid()}.npz"
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(out_dir / "steps.npz")


STEP_DTYPES: dict[str, Any] = {
    "t_k": np.float64, "est": np.float32, "truth": np.float32, "present": bool,
    "W": np.float64, "alpha": np.float32, "L_i": np.float64, "state": np.float32,
    "localized": bool, "confirmed": bool, "track": np.float32, "t_out": np.float64,
    "cue": np.float32, "truth_out": np.float32, "present_out": bool}
"""How steps.npz stores each of STEP_KEYS."""
SOURCE_KEYS = ("src_u", "src_sigma", "src_score")
"""The further sources of a multi-source replay in steps.npz (Task.sources == "multi"):
src_u (K, J, 3) float32 unit vectors (array frame), src_sigma (K, J) float32 sigma_u, rad,
src_score (K, J) float32 detection scores; J the most sources of any step, rows NaN-padded
(StepResult.sources, strongest first). Absent from single-source steps.npz."""


def benchmark_sources(benchmark: str) -> str:
    """The front-end a benchmark's replays run with: "multi" (make_pipeline's multi-source
    front-end, StepResult.sources stored as SOURCE_KEYS) for a set of several drones (a
    config with extra drones: the -pair and -trio sets), else "single" (the localizer's
    one bearing per step, every one-drone set as before)."""
    several = any(c.extra_drones for c in get_benchmark(benchmark, quick=True))
    return "multi" if several else "single"


def source_arrays(steps: Sequence[Any]) -> dict[str, np.ndarray]:
    """SOURCE_KEYS arrays of StepResults' `sources` (NaN-padded to the most of any step)."""
    J = max([len(s.sources) for s in steps] + [0])
    u = np.full((len(steps), J, 3), np.nan, dtype=np.float32)
    sig = np.full((len(steps), J), np.nan, dtype=np.float32)
    score = np.full((len(steps), J), np.nan, dtype=np.float32)
    for k, s in enumerate(steps):
        for j, d in enumerate(s.sources):
            u[k, j], sig[k, j], score[k, j] = d.u, d.sigma_u_rad, d.score
    return {"src_u": u, "src_sigma": sig, "src_score": score}


def replay_steps(session_dir: Path, policy_spec: str, localizer_name: str, out_dir: Path,
                 model_path: Path | None = None, alpha: float = 1.0,
                 window_anchor: str = "centre", progress: bool = False,
                 sources: str = "single") -> dict[str, np.ndarray]:
    """Replay one session (`cuas replay`, no cue sinks) and collect what it did per step.

    The one replay-and-collect of `cuas eval` (`run_task`) and of models.finalize_policy.

    Args:
        session_dir: a session with truth.csv.
        policy_spec: a `--policy` spec (gcs_plugin.loop.policies.make_policy).
        localizer_name: one of gcs_plugin.acoustic.registry.LOCALIZER_NAMES.
        out_dir: where the replay writes its tracks file.
        model_path: the ONNX localizer for localizer_name "onnx" (None: the default).
        alpha: the feature mix of policies that do not choose it.
        window_anchor: "centre" (the paper's) or "causal" (the window ends at t_k).
        sources: "single" or "multi" (the pipeline's multi-source front-end on).

    Returns:
        K steps: the STEP_KEYS arrays at full precision (est, truth, track, cue (K, 3) m;
        t_k, t_out s; W, L_i s; alpha; state (K, 4); present, localized, confirmed bool;
        truth_out (K, 3) m and present_out the truth at t_out), plus "xi" (K,) the tracker's
        temporal consistency (NaN where it had no prediction) and "W_policy" (K,) s, the W
        the policy chose (the W used, "W", can be shorter at the stream edges); with
        sources "multi" also SOURCE_KEYS.

    Raises:
        FileNotFoundError: an artifact the cell needs is missing.
        ValueError: the session has no truth.csv.
    """
    res = replay_session(session_dir, policy_spec=policy_spec, alpha=alpha,
                         localizer_name=localizer_name, out_dir=out_dir, sinks=[],
                         model_path=model_path if localizer_name == "onnx" else None,
                         window_anchor=window_anchor, progress=progress, sources=sources)
    if res.truth is None or res.present is None:
        raise ValueError(f"session {session_dir} has no truth.csv: cannot evaluate it")
    st = res.steps
    extra = source_arrays(st) if sources == "multi" else {}
    return extra | {
        "t_k": np.array([s.t_k for s in st], dtype=np.float64),
        "est": np.asarray(res.estimates, dtype=np.float64).reshape(-1, 3),
        "truth": np.asarray(res.truth, dtype=np.float64).reshape(-1, 3),
        "present": np.asarray(res.present, dtype=bool),
        "W": np.array([s.estimate.W for s in st], dtype=np.float64),
        "alpha": np.array([s.estimate.alpha for s in st], dtype=np.float64),
        "L_i": np.array([s.estimate.L_i for s in st], dtype=np.float64),
        "state": np.array([s.state.as_vector() for s in st], dtype=np.float64).reshape(-1, 4),
        "localized": np.array([s.localized for s in st], dtype=bool),
        "confirmed": np.asarray(res.confirmed, dtype=bool),
        "track": np.array([s.track.x[:3] for s in st], dtype=np.float64).reshape(-1, 3),
        "t_out": np.array([s.estimate.t_out for s in st], dtype=np.float64),
        "cue": np.asarray(res.cues, dtype=np.float64).reshape(-1, 3),
        "truth_out": np.asarray(res.truth_out, dtype=np.float64).reshape(-1, 3),
        "present_out": np.asarray(res.present_out, dtype=bool).reshape(-1),
        "xi": np.array([s.track.xi for s in st], dtype=np.float64),
        "W_policy": np.array([s.action.W for s in st], dtype=np.float64),
    }


def run_task(task: Task) -> dict[str, Any]:
    """Replay one session with one cell; write steps.npz + result.json; return the result.

    A missing artifact gives {"status": "missing", "reason": ...}; nothing is written then.
    """
    cell = task.cell
    task.out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        steps = replay_steps(task.session_dir, cell.policy, cell.localizer, task.out_dir,
                             model_path=task.localizer_model, window_anchor=cell.anchor,
                             sources=task.sources)
    except FileNotFoundError as exc:
        return {"status": "missing", "reason": str(exc), "cell": cell.name,
                "session": task.session_dir.name}
    wall = time.perf_counter() - t0
    arrays = {k: steps[k].astype(STEP_DTYPES[k]) for k in STEP_KEYS}
    _save_steps(task.out_dir, arrays | {k: steps[k] for k in SOURCE_KEYS if k in steps})
    m = all_metrics_of(arrays, cell.anchor)
    out = {"status": "ok", "cell": cell.name, "session": task.session_dir.name,
           "fingerprint": task.fingerprint, "metrics": m, "step_keys": list(STEP_KEYS),
           "coverage": coverage(arrays["est"], arrays["present"]), "wall_s": wall,
           "steps_total": len(arrays["t_k"])}
    _atomic_json(result_path(task), out)
    return out


def metrics_of(arrays: dict[str, np.ndarray], anchor: str = "centre") -> Metrics:
    """Table I of one steps.npz (or of several concatenated)."""
    return compute_metrics(arrays["est"], arrays["truth"], arrays["W"], arrays["L_i"],
                           arrays["present"], window_anchor=anchor)


def cue_metrics_of(arrays: dict[str, np.ndarray]) -> CueMetrics:
    """E_track, E_cue, detect, false_cue_s of one steps.npz (or of several concatenated);
    each step lasts 1 / STEP_RATE_HZ (the replay's and the truth's 10 Hz)."""
    return compute_cue_metrics(arrays["track"], arrays["cue"], arrays["confirmed"],
                               arrays["truth"], arrays["present"], arrays["truth_out"],
                               arrays["present_out"], step_s=1.0 / STEP_RATE_HZ)


def all_metrics_of(arrays: dict[str, np.ndarray], anchor: str = "centre"
                   ) -> dict[str, float | int]:
    """Table I then the cue metrics of one steps.npz, as one dict (keys ALL_METRIC_KEYS)."""
    return metrics_of(arrays, anchor).as_dict() | cue_metrics_of(arrays).as_dict()


def load_steps(out_dir: Path) -> dict[str, np.ndarray]:
    """The arrays of a finished task's steps.npz (keys STEP_KEYS)."""
    with np.load(out_dir / "steps.npz") as z:
        return {k: z[k] for k in z.files}


def concat_steps(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate per-session step arrays (sessions in order); SOURCE_KEYS, whose width
    J differs between sessions, are NaN-padded to the widest."""
    out: dict[str, np.ndarray] = {}
    for k in parts[0]:
        arrs = [p[k] for p in parts]
        if k in SOURCE_KEYS:
            J = max(a.shape[1] for a in arrs)
            arrs = [np.concatenate([a, np.full((a.shape[0], J - a.shape[1], *a.shape[2:]),
                                               np.nan, dtype=a.dtype)], axis=1)
                    for a in arrs]
        out[k] = np.concatenate(arrs, axis=0)
    return out


def run_constant(cell: Cell, sessions: list[Path], runs: Path, position: np.ndarray) -> None:
    """The constant predictor on every session: steps = truth rows (10 Hz), W = L_i = 0.

    Its cue is its prediction: confirmed at every step, zero velocity, sent at t_out = t_k
    (so E_track = E_cue = E, detect = 1, and false_cue_s counts the steps > 15 m off)."""
    for sdir in sessions:
        out = runs / cell.cell_id / sdir.name
        out.mkdir(parents=True, exist_ok=True)
        truth = read_truth(sdir / TRUTH_FILE)
        K = truth.t.shape[0]
        arrays: dict[str, np.ndarray] = {"t_k": truth.t.astype(np.float64),
                  "est": constant_prediction(truth.t, position).astype(np.float32),
                  "truth": truth.pos.astype(np.float32), "present": truth.present.astype(bool),
                  "W": np.zeros(K), "alpha": np.zeros(K, dtype=np.float32), "L_i": np.zeros(K),
                  "state": np.full((K, 4), np.nan, dtype=np.float32),
                  "localized": np.ones(K, dtype=bool)}
        arrays |= {"confirmed": np.ones(K, dtype=bool), "track": arrays["est"],
                   "t_out": arrays["t_k"], "cue": arrays["est"], "truth_out": arrays["truth"],
                   "present_out": arrays["present"]}
        _save_steps(out, arrays)
        m = all_metrics_of(arrays)
        _atomic_json(out / "result.json", {
            "status": "ok", "cell": cell.name, "session": sdir.name, "fingerprint": "constant",
            "metrics": m, "step_keys": list(STEP_KEYS),
            "coverage": coverage(arrays["est"], arrays["present"]),
            "wall_s": 0.0, "steps_total": K, "position_m": [float(v) for v in position]})


# -- a whole benchmark -----------------------------------------------------------------------
def check_scorable(session_dir: Path) -> None:
    """Refuse a session that cannot be replayed and scored, before any cell runs on it.

    Raises:
        SessionError: a part is missing or malformed (adapters.session.read_session, audio
            header and length included), or it has no truth.csv; the message names the file.
    """
    if read_session(session_dir, load_audio=False).truth is None:
        raise SessionError(f"{session_dir / TRUTH_FILE}: missing (cuas eval scores against "
                           "the truth)")


@dataclass(frozen=True)
class EvalConfig:
    """Arguments of one `cuas eval` run (see add_arguments)."""

    benchmark: str
    out: Path
    cache_dir: Path = DEFAULT_CACHE
    quick: bool = False
    jobs: int = 2
    localizers: tuple[str, ...] = LOCALIZER_NAMES
    policies: tuple[str, ...] | None = None
    causal_windows: tuple[float, ...] | None = None
    localizer_model: Path = LOCALIZER_ONNX
    force: bool = False
    progress: bool = True
    command: str = ""
    exclude: tuple[str, ...] = ()


def is_eval_output(out: Path) -> bool:
    """True if every entry of `out` is a benchmark directory of an earlier `cuas eval`
    (BENCH or BENCH-quick holding manifest.json or runs/): eval's own output from before
    adapters.output_dir's marker file, which it resumes."""
    entries = [p for p in Path(out).iterdir() if p.name != OUTPUT_MARKER]
    known = (*EVAL_BENCHMARKS, *MULTI_DRONE_BENCHMARKS, *SITE_BENCHMARKS)
    names = set(known) | {f"{b}-quick" for b in known}
    return bool(entries) and all(
        p.is_dir() and p.name in names
        and ((p / "manifest.json").is_file() or (p / "runs").is_dir()) for p in entries)


def bench_dir(out: Path, benchmark: str, quick: bool) -> Path:
    """OUT/BENCH or OUT/BENCH-quick."""
    return Path(out) / (f"{benchmark}-quick" if quick else benchmark)


def _run_tasks(tasks: list[Task], jobs: int, progress: bool, desc: str) -> list[dict[str, Any]]:
    todo = [t for t in tasks if not is_done(t)]
    results = [json.loads(result_path(t).read_text()) for t in tasks if is_done(t)]
    if not todo:
        return results
    # big sessions first so that the pool ends together
    todo.sort(key=lambda t: -(t.session_dir / "audio.wav").stat().st_size)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc, unit="replay",
               disable=not progress, file=sys.stderr)
    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=get_context("spawn")) as ex:
        futs: list[tuple[Task, Future[dict[str, Any]]]] = [(t, ex.submit(run_task, t))
                                                         for t in todo]
        for task, fut in futs:
            try:
                results.append(fut.result())
            except Exception as exc:  # noqa: BLE001 - recorded per cell, the run goes on
                results.append({"status": "error", "cell": task.cell.name,
                                "session": task.session_dir.name,
                                "reason": f"{type(exc).__name__}: {exc}"})
            bar.update(1)
    bar.close()
    return results


def _tasks(cells: list[Cell], sessions: list[Path], runs: Path, model: Path) -> list[Task]:
    out = []
    for c in cells:
        fp = fingerprint(c, model)
        out += [Task(c, s, runs / c.cell_id / s.name, fp, model) for s in sessions]
    return out


def _aggregate(cell: Cell, sessions: list[Path], runs: Path,
               results: dict[tuple[str, str], dict[str, Any]]) -> dict[str, Any]:
    per = [results.get((cell.name, s.name)) for s in sessions]
    statuses = {r["status"] if r else "not run" for r in per}
    entry: dict[str, Any] = {"policy": cell.policy, "localizer": cell.localizer,
                             "anchor": cell.anchor, "label": cell.label or cell.policy,
                             "role": cell.role, "cell_id": cell.cell_id}
    if statuses != {"ok"}:
        reasons = sorted({r.get("reason", "") for r in per if r and r["status"] != "ok"})
        entry |= {"status": "missing" if statuses == {"missing"} else "error",
                  "reason": "; ".join(x for x in reasons if x) or "not run", "metrics": None,
                  "sessions": {}}
        return entry
    parts = [load_steps(runs / cell.cell_id / s.name) for s in sessions]
    allsteps = concat_steps(parts)
    entry |= {"status": "ok", "metrics": all_metrics_of(allsteps, cell.anchor),
              "coverage": coverage(allsteps["est"], allsteps["present"]),
              "replay_wall_s": float(sum(r["wall_s"] for r in per if r)),
              "sessions": {s.name: r["metrics"] for s, r in zip(sessions, per, strict=True)
                           if r}}
    return entry


def _write_tables(bdir: Path, cells: dict[str, dict[str, Any]]) -> None:
    cols = list(ALL_METRIC_KEYS)
    with open(bdir / "metrics.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["cell", "policy", "localizer", "anchor", "status", *METRIC_KEYS, "coverage",
                    *CUE_METRIC_KEYS])
        for name, e in cells.items():
            m = e.get("metrics") or {}
            w.writerow([name, e["policy"], e["localizer"], e["anchor"], e["status"],
                        *[m.get(k, "") for k in METRIC_KEYS], e.get("coverage", ""),
                        *[m.get(k, "") for k in CUE_METRIC_KEYS]])
    with open(bdir / "sessions.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["cell", "session", *cols])
        for name, e in cells.items():
            for sname, m in e.get("sessions", {}).items():
                w.writerow([name, sname, *[m.get(k, "") for k in cols]])


def evaluate_benchmark(cfg: EvalConfig) -> dict[str, Any]:
    """Run (or resume) a benchmark; write the outputs; return metrics.json's content."""
    t0 = time.perf_counter()
    sessions = materialize_benchmark(cfg.benchmark, cfg.cache_dir, quick=cfg.quick,
                                     progress=cfg.progress)
    for s in sessions:
        check_scorable(s)
    bdir = bench_dir(cfg.out, cfg.benchmark, cfg.quick)
    runs = bdir / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    if cfg.policies is None:
        cells = default_plan(cfg.benchmark, cfg.localizers, cfg.causal_windows)
    else:
        cells = explicit_plan(cfg.policies, cfg.localizers, cfg.causal_windows)
    cells = exclude_cells(cells, cfg.exclude)
    if cfg.force:
        for c in cells:
            shutil.rmtree(runs / c.cell_id, ignore_errors=True)
    missing = {c.name: why for c in cells if c.policy != "constant"
               and (why := missing_reason(c, cfg.localizer_model)) is not None}
    results: dict[tuple[str, str], dict[str, Any]] = {}
    for c in cells:
        for s in sessions:
            if c.name in missing:
                results[(c.name, s.name)] = {"status": "missing", "reason": missing[c.name]}
    position = mean_training_position()
    for c in cells:
        if c.policy == "constant":
            run_constant(c, sessions, runs, position)
            for s in sessions:
                results[(c.name, s.name)] = json.loads((runs / c.cell_id / s.name /
                                                        "result.json").read_text())
    runnable = [c for c in cells if c.policy != "constant" and c.name not in missing]
    for r in _run_tasks(_tasks(runnable, sessions, runs, cfg.localizer_model), cfg.jobs,
                        cfg.progress, f"eval {bdir.name}"):
        results[(r["cell"], r["session"])] = r
    entries = {c.name: _aggregate(c, sessions, runs, results) for c in cells}
    # Ours-Fixed: our model at the adaptive cell's mean window
    ours_fixed: dict[str, Any] = {"W": None, "cell": None, "reason": ""}
    ad = entries.get("adaptive@onnx")
    if ad is None:
        ours_fixed["reason"] = "no adaptive@onnx cell in this plan"
    elif ad["status"] != "ok":
        ours_fixed["reason"] = f"needs the adaptive cell ({ad['reason']})"
    else:
        W = round(float(ad["metrics"]["Lw"]), 2)
        cell = Cell(fixed_spec(W), "onnx", role="ours-fixed")
        ours_fixed |= {"W": W, "cell": cell.name}
        if cell.name not in entries:
            for r in _run_tasks(_tasks([cell], sessions, runs, cfg.localizer_model), cfg.jobs,
                                cfg.progress, f"eval {bdir.name} ours-fixed"):
                results[(r["cell"], r["session"])] = r
            entries[cell.name] = _aggregate(cell, sessions, runs, results)
    doc = {"benchmark": cfg.benchmark, "quick": cfg.quick, "aggregation": AGGREGATION,
           "metric_keys": list(ALL_METRIC_KEYS), "sessions": [s.name for s in sessions],
           "cells": entries, "ours_fixed": ours_fixed,
           "constant_position_m": [float(v) for v in position]}
    _atomic_json(bdir / "metrics.json", doc)
    _write_tables(bdir, entries)
    manifest = {"benchmark": cfg.benchmark, "quick": cfg.quick, "commit": git_commit(),
                "command": cfg.command, "created_utc": datetime.now(UTC).isoformat(
                    timespec="seconds"), "jobs": cfg.jobs, "wall_s": time.perf_counter() - t0,
                "sessions": [s.name for s in sessions],
                "session_dirs": [str(s) for s in sessions],
                "cells": [asdict(replace(c)) | {"name": c.name, "cell_id": c.cell_id}
                          for c in cells],
                "missing": {n: e["reason"] for n, e in entries.items()
                            if e["status"] == "missing"},
                "errors": {n: e["reason"] for n, e in entries.items() if e["status"] == "error"},
                "model_cards": model_cards(), "localizer_model": str(cfg.localizer_model),
                "cpu_count": os.cpu_count()}
    _atomic_json(bdir / "manifest.json", manifest)
    return doc


# -- CLI -------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--benchmark", action="append", required=True,
                        choices=EVAL_BENCHMARKS + MULTI_DRONE_BENCHMARKS
                        + tuple(SITE_BENCHMARKS),
                        help="benchmark to evaluate (repeatable); a site benchmark "
                             "(rooftop-test-tri3, ...) runs every array and the fusion "
                             "(sim_harness.eval.site_eval; default policies fixed:0.23 "
                             "adaptive); a single-array set of several drones "
                             "(rooftop-test-pair, rooftop-val-pair) its tracks vs every "
                             "drone (sim_harness.eval.multi_eval; the same policies)")
    parser.add_argument("--policies", nargs="+", default=None,
                        help="policy specs (e.g. adaptive fixed:0.5 constant); default: the plan "
                             "of the report's tables")
    parser.add_argument("--exclude", nargs="+", default=[], metavar="POLICY",
                        help="policy names to drop from the plan (e.g. oracle: it localizes "
                             "36 candidate windows per step); 'ablation' drops the Table IV "
                             "ablation actors")
    parser.add_argument("--localizers", nargs="+",
                        choices=LOCALIZER_NAMES, default=list(LOCALIZER_NAMES),
                        help="localizers (default: all three; classical+refl = classical with "
                             "range from the ground reflection)")
    parser.add_argument("--causal-windows", nargs="*", type=float, default=None,
                        help="causal fixed windows, s (default 0.23 1.0 2.0 on rooftop "
                             "benchmarks; give none to skip)")
    parser.add_argument("--quick", action="store_true", help="2 short sessions per benchmark")
    parser.add_argument("--jobs", type=int, default=2, help="parallel replay processes")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE,
                        help="where benchmark sessions are simulated/cached (default data_cache/)")
    parser.add_argument("--localizer-model", type=Path, default=LOCALIZER_ONNX,
                        help="ONNX localizer (default models/artifacts/localizer.onnx)")
    parser.add_argument("--force", action="store_true",
                        help="recompute finished cells; also lets --out be a non-empty "
                             "directory that is not an earlier cuas eval's output (never a "
                             "session directory)")


def _command(args: argparse.Namespace) -> str:
    parts = ["cuas", "eval"]
    for b in args.benchmark:
        parts += ["--benchmark", b]
    if args.policies is not None:
        parts += ["--policies", *args.policies]
    parts += ["--localizers", *args.localizers]
    if args.exclude:
        parts += ["--exclude", *args.exclude]
    if args.causal_windows is not None:
        parts += ["--causal-windows", *[f"{w:g}" for w in args.causal_windows]]
    if args.quick:
        parts.append("--quick")
    parts += ["--jobs", str(args.jobs), "--out", str(args.out)]
    return " ".join(shlex.quote(p) for p in parts)


def run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    for w in args.causal_windows or ():
        if not math.isfinite(w) or not 0.1 <= w <= 2.0:
            raise ValueError(f"--causal-windows {w}: windows must lie in [0.1, 2.0] s")
    prepare_output_dir(args.out, "eval", args.force, resumable=True, is_own=is_eval_output)
    failed = False
    for b in dict.fromkeys(args.benchmark):
        cfg = EvalConfig(benchmark=b, out=args.out, cache_dir=args.cache_dir, quick=args.quick,
                         jobs=args.jobs, localizers=tuple(args.localizers),
                         policies=None if args.policies is None else tuple(args.policies),
                         causal_windows=None if args.causal_windows is None
                         else tuple(args.causal_windows),
                         localizer_model=args.localizer_model, force=args.force,
                         command=_command(args), exclude=tuple(args.exclude))
        doc = evaluate_benchmark(cfg)
        print(summary_table(doc))
        bdir = bench_dir(args.out, b, args.quick)
        print(f"wrote {bdir / 'metrics.json'}, {bdir / 'metrics.csv'}, {bdir / 'sessions.csv'}")
        failed |= any(e["status"] == "error" for e in doc["cells"].values())
    return 1 if failed else 0


def summary_table(doc: dict[str, Any]) -> str:
    """Text table of a metrics.json (pooled rows; missing cells say why)."""
    nan = float("nan")
    lines = [f"{doc['benchmark']}{' (quick)' if doc['quick'] else ''}: {doc['aggregation']}",
             f"{'cell':<34} {'E':>6} {'P95':>6} {'SR0.5':>6} {'Lw':>6} {'Li':>7} {'Lt':>6} "
             f"{'steps':>6} {'E_trk':>6} {'E_cue':>6} {'detect':>6} {'false_s':>7}"]
    for name, e in doc["cells"].items():
        m = e.get("metrics")
        if e["status"] != "ok" or m is None:
            lines.append(f"{name:<34} {e['status'].upper()}: {e['reason'][:90]}")
            continue
        lines.append(f"{name:<34} {m['E']:6.2f} {m['P95']:6.2f} {m['SR05']:6.1f} {m['Lw']:6.3f} "
                     f"{m['Li']:7.4f} {m['Lt']:6.3f} {m['steps']:6d} "
                     f"{m.get('E_track', nan):6.2f} {m.get('E_cue', nan):6.2f} "
                     f"{m.get('detect', nan):6.3f} {m.get('false_cue_s', nan):7.1f}")
    return "\n".join(lines)
