"""The learned window policy and the baselines of the paper's Table V (no torch here).

`make_policy(spec, context)` parses the `--policy` argument. Specs are
`name` or `name:arg` (e.g. `fixed:1.0`). The registry `POLICY_FACTORIES`
maps a name to a factory `(arg: str | None, context: PolicyContext) -> Policy`;
other modules add names with `register_policy(name, factory)`. `PolicyContext` is what a
factory may use besides its argument (the loop's localizer, geometry and extractor, and
what a command knows: alpha, a default model, the session).

Names registered here (`fixed:W` is gcs_plugin.loop.policy.FixedPolicy):

- `adaptive[:PATH]`  OnnxActorPolicy: the PPO actor `models/artifacts/actor.onnx`
  (onnxruntime, one thread). state (1, 4) -> unit action (1, 2) -> h(.).
- `adaptive-site[:PATH]` OnnxActorPolicy with the site actor `models/artifacts/site_actor.onnx`
  (`SITE_ACTOR_ONNX`): trained with the bearing-error reward for arrays that feed a site's
  fusion (docs/window_site.md); `grid-site` the best fixed window of the same training
  cache, `models/artifacts/site_grid.json` (`SITE_GRID_JSON`).
- `grid[:PATH]`      GridSearchPolicy: the best fixed (W, alpha) of a grid on
  rooftop-train, read from `models/artifacts/grid.json` (models.imitation).
- `heuristic`        HeuristicPolicy: hand rules on the four cues (below).
- `imitation[:PATH]` ImitationPolicy: an MLP trained to imitate the oracle's
  actions on rooftop-train, `models/artifacts/imitation.onnx` (same contract).
- `oracle`           registered by sim_harness.eval.oracle (evaluation only: it needs
  the session's truth).

Cards: an ONNX actor's `.json` beside it may carry `state_mask` (which cues the
policy was trained to see; the others are fed `mask_value`, exactly as in
training) and `feature_control` (False: alpha is 1 whatever the actor says).

Glossary: B batch (1 at run time), S = 4 state entries, A = 2 action entries,
M mics, N samples.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adapters.session import Session, Truth
from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.localizer import Localizer
from gcs_plugin.artifacts import (
    ACTOR_ONNX,
    ARTIFACTS_DIR,
    GRID_JSON,
    IMITATION_ONNX,
    onnx_session,
    read_card,
)
from gcs_plugin.loop.policy import (
    W_MAX,
    W_MIN,
    FixedPolicy,
    Policy,
    StateControl,
    unit_to_action,
)
from gcs_plugin.types import AcousticState, Action


class OnnxActorPolicy(Policy):
    """A deterministic actor in ONNX: `state` float32 [B, 4] -> `action` float32 [B, 2].

    Args:
        model_path: the .onnx file (its card `.json` beside it is read if present).
        intra_op_threads: onnxruntime threads (1: the step is tiny).
        name: the policy's name in tables.

    Raises:
        FileNotFoundError: no model at model_path.
        ValueError: the graph does not have the `state` / `action` contract.
    """

    def __init__(self, model_path: str | Path = ACTOR_ONNX, intra_op_threads: int = 1,
                 name: str = "adaptive") -> None:
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"actor model {path} does not exist (train it: cuas train policy --seed N, "
                f"then --finalize)")
        self._sess = onnx_session(path, intra_op_threads)
        ins = [i.name for i in self._sess.get_inputs()]
        outs = [o.name for o in self._sess.get_outputs()]
        if ins != ["state"] or outs != ["action"]:
            raise ValueError(f"{path}: expected input ['state'] and output ['action'], "
                             f"got {ins} -> {outs}")
        self.control = StateControl.from_card(read_card(path, missing_ok=True),
                                              where=str(path.with_suffix(".json")))
        self.model_path = path
        self.name = name

    def unit_action(self, states: np.ndarray) -> np.ndarray:
        """states (B, 4) in [0, 1] -> unit actions (B, 2) float32 in [0, 1]."""
        s = np.asarray(states, dtype=np.float32)
        if s.ndim != 2 or s.shape[1] != 4:
            raise ValueError(f"states must have shape (B, 4), got {s.shape}")
        s = self.control.apply(s)
        out = self._sess.run(["action"], {"state": np.ascontiguousarray(s)})[0]
        return np.asarray(out, dtype=np.float32)

    def act(self, state: AcousticState) -> Action:
        a = self.unit_action(state.as_vector()[None, :])[0].astype(np.float64)
        a[1] = self.control.alpha(a[1])
        return unit_to_action(a)


class ImitationPolicy(OnnxActorPolicy):
    """The MLP trained by models.imitation to imitate the oracle (same ONNX contract)."""

    def __init__(self, model_path: str | Path = IMITATION_ONNX,
                 intra_op_threads: int = 1) -> None:
        super().__init__(model_path, intra_op_threads, name="imitation")


class GridSearchPolicy(Policy):
    """The best fixed (W, alpha) of a grid on rooftop-train (models/artifacts/grid.json).

    grid.json holds {"best": {"W": s, "alpha": a}, "criterion": ..., "table": [...]}.
    """

    def __init__(self, path: str | Path = GRID_JSON) -> None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(
                f"grid search result {p} does not exist (cuas train policy --baselines)")
        data = json.loads(p.read_text())
        try:
            W, alpha = float(data["best"]["W"]), float(data["best"]["alpha"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{p}: expected a 'best' entry with W and alpha ({exc})") from None
        if not (W_MIN <= W <= W_MAX and 0.0 <= alpha <= 1.0):
            raise ValueError(f"{p}: best W={W} s / alpha={alpha} outside the action range")
        self._action = Action(W=W, alpha=alpha)
        self.name = "grid"

    def act(self, state: AcousticState) -> Action:
        return self._action


class HeuristicPolicy(Policy):
    """Hand rules on the four cues: a clean, consistent probe needs little audio.

    Rules (each cue in [0, 1], 1 = good):
      confidence c = min(Q / q_good, 1) * C_clo * (1 - D) * (0.5 + 0.5 xi_bar)
        - Q (peak dominance) below q_good means a weak or smeared source: wait longer;
        - C_clo low means the delays disagree (reverberation, two sources): wait longer;
        - D high means the source moved within the probe or the peak is unstable;
        - xi_bar low means recent estimates jumped: halve the confidence at most.
      W = W_min + (1 - c)^gamma (W_max - W_min)   (c = 1 -> W_min, c = 0 -> W_max)
      alpha = 1 if xi_bar >= xi_trust else 0.5    (trust the temporal features when
                                                   the track is consistent)

    Args:
        q_good: peak dominance regarded as fully clean.
        gamma: how quickly W grows as confidence falls (< 1: grows fast).
        xi_trust: xi_bar above which alpha = 1.
    """

    def __init__(self, q_good: float = 0.6, gamma: float = 0.5, xi_trust: float = 0.3) -> None:
        if not 0.0 < q_good <= 1.0:
            raise ValueError(f"q_good must be in (0, 1], got {q_good}")
        if gamma <= 0.0:
            raise ValueError(f"gamma must be > 0, got {gamma}")
        if not 0.0 <= xi_trust <= 1.0:
            raise ValueError(f"xi_trust must be in [0, 1], got {xi_trust}")
        self.q_good, self.gamma, self.xi_trust = q_good, gamma, xi_trust
        self.name = "heuristic"

    def act(self, state: AcousticState) -> Action:
        s = np.clip(state.as_vector().astype(np.float64), 0.0, 1.0)
        Q, D, C, xi_bar = s
        c = min(Q / self.q_good, 1.0) * C * (1.0 - D) * (0.5 + 0.5 * xi_bar)
        a_W = (1.0 - float(np.clip(c, 0.0, 1.0))) ** self.gamma
        alpha = 1.0 if xi_bar >= self.xi_trust else 0.5
        return unit_to_action(np.array([a_W, alpha]))


@dataclass(frozen=True)
class PolicyContext:
    """What a policy factory may use besides the spec's argument (all optional).

    Attributes:
        alpha: alpha of a fixed policy (None: 1.0).
        policy_model: the model of a learned policy whose spec names none (site.toml's
            `[models] actor_path`; None: the shipped default).
        localizer: the loop's localizer (make_pipeline sets it; the oracle runs it).
        geometry: the loop's array (make_pipeline sets it).
        extractor: the loop's AcousticStateExtractor (make_pipeline sets it).
        session: evaluation only: the replayed session (the oracle reads its audio and fs).
        truth: evaluation only: the session's truth (None: `session.truth`).
    """

    alpha: float | None = None
    policy_model: Path | None = None
    localizer: Localizer | None = None
    geometry: ArrayGeometry | None = None
    extractor: AcousticStateExtractor | None = None
    session: Session | None = None
    truth: Truth | None = None

    @property
    def fs(self) -> int | None:
        """Sample rate, Hz: the session's, else the geometry's (None: neither is known)."""
        if self.session is not None:
            return int(self.session.fs)
        return None if self.geometry is None else int(self.geometry.fs)


PolicyFactory = Callable[[str | None, PolicyContext], Policy]


def _fixed_factory(arg: str | None, context: PolicyContext) -> Policy:
    if arg is None:
        raise ValueError("policy 'fixed' needs a window: fixed:W with W in seconds, e.g. fixed:1.0")
    try:
        W = float(arg)
    except ValueError:
        raise ValueError(f"policy fixed:{arg}: {arg!r} is not a number of seconds") from None
    return FixedPolicy(W, 1.0 if context.alpha is None else float(context.alpha))


POLICY_FACTORIES: dict[str, PolicyFactory] = {"fixed": _fixed_factory}


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Add (or replace) a policy name for `make_policy` / `--policy`."""
    if not name or ":" in name:
        raise ValueError(f"policy name must be non-empty without ':', got {name!r}")
    POLICY_FACTORIES[name] = factory


def make_policy(spec: str, context: PolicyContext | None = None) -> Policy:
    """Build a policy from a `--policy` spec `name[:arg]`.

    Args:
        spec: e.g. "fixed:1.0", "adaptive", "grid:0.5".
        context: what factories may need (PolicyContext; None: nothing).

    Raises:
        ValueError: unknown name (the message lists the known ones) or bad argument.
    """
    name, _, arg = spec.strip().partition(":")
    if name not in POLICY_FACTORIES:
        raise ValueError(f"unknown policy {spec!r} (known: {', '.join(sorted(POLICY_FACTORIES))})")
    return POLICY_FACTORIES[name](arg or None, context or PolicyContext())


def _path_arg(arg: str | None, context: PolicyContext, default: Path) -> Path:
    if arg:
        return Path(arg)
    return Path(context.policy_model) if context.policy_model else default


def _adaptive(arg: str | None, context: PolicyContext) -> Policy:
    return OnnxActorPolicy(_path_arg(arg, context, ACTOR_ONNX))


def _imitation(arg: str | None, context: PolicyContext) -> Policy:
    return ImitationPolicy(_path_arg(arg, context, IMITATION_ONNX))


def _grid(arg: str | None, context: PolicyContext) -> Policy:
    return GridSearchPolicy(Path(arg) if arg else GRID_JSON)


def _heuristic(arg: str | None, context: PolicyContext) -> Policy:
    if arg:
        raise ValueError(f"policy 'heuristic' takes no argument, got {arg!r}")
    return HeuristicPolicy()


SITE_ACTOR_ONNX = ARTIFACTS_DIR / "site_actor.onnx"
"""The site actor (`adaptive-site`): the bearing-error reward on rooftop-train-tri3."""
SITE_GRID_JSON = ARTIFACTS_DIR / "site_grid.json"
"""The best fixed window of the site actor's training cache (`grid-site`)."""


def _adaptive_site(arg: str | None, context: PolicyContext) -> Policy:
    return OnnxActorPolicy(Path(arg) if arg else SITE_ACTOR_ONNX, name="adaptive-site")


def _grid_site(arg: str | None, context: PolicyContext) -> Policy:
    return GridSearchPolicy(Path(arg) if arg else SITE_GRID_JSON)


register_policy("adaptive", _adaptive)
register_policy("adaptive-site", _adaptive_site)
register_policy("grid-site", _grid_site)
register_policy("imitation", _imitation)
register_policy("grid", _grid)
register_policy("heuristic", _heuristic)
