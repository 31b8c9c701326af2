"""Calibrated uncertainty of a localizer's direction and range, from what a step knows.

Each localizer (`classical`, `classical+refl`, `onnx`) has its own `UncertaintyModel`,
a log-linear model of its 1-sigma errors in a few per-step regressors:

    ln sigma_u         = sum_f b_u[f] x_f      (rad)
    ln sigma_log_range = sum_f b_r[f] x_f      (dimensionless)

over named features x_f from KNOWN_FEATURES: "1" (constant), "Q" and "C_clo" (the probe's
peak dominance and closure), "ln_W" (ln of the window, s) and "sin_el" (sin of the elevation
of the localizer's own estimate, its u_z: the array frame's z is the site's up); clipped to
[SIGMA_U_MIN, SIGMA_U_MAX] and [SIGMA_LOGR_MIN, SIGMA_LOGR_MAX]. Each card entry names the
features it was fitted on.

The shipped card uses DEFAULT_FEATURES = ("1", "ln_W", "sin_el"), not the cues, because
that is what transfers to drones the fit never saw (docs/fusion.md has the figures): the
direction error grows several-fold at low elevation, so elevation is in; Q and C_clo, fitted
on the validation flights, predict far smaller errors for the louder test drones than they
make, so they are out (`python -m models.fit_uncertainty --features ...` fits either).

Conventions (what "1 sigma" means, and so what coverage counts):

- Direction: sigma_u is the std *per axis* of the direction error in the 2-D plane
  perpendicular to the true direction (isotropic). The angle theta between the estimate and
  the truth then has theta^2 / sigma_u^2 ~ chi-square with 2 dof (theta is Rayleigh(sigma_u)).
  "Within k sigma" is the 2-dof region of the 1-D k-sigma probability: theta^2 / sigma_u^2 <=
  2.296 (68.27 %) and <= 6.180 (95.45 %), i.e. theta <= 1.515 sigma_u and <= 2.486 sigma_u.
- Range: e = ln(r_hat / r_true) ~ N(0, sigma_log_range^2); within k sigma is |e| <= k sigma.

The coefficients are maximum-likelihood fits under those models on validation sessions only
(`python -m models.fit_uncertainty`), stored in one JSON card (gcs_plugin.artifacts'
`UNCERTAINTY_JSON`, one entry per localizer, with the coverage measured on the fitting
steps); docs/fusion.md has the figures and the command.

Learned sigma: an ONNX localizer whose graph has the outputs `sigma_u` and
`sigma_log_range` (docs/models.md, ONNX contract) gives its own per-window sigmas;
`uncertainty_for(localizer, name, path)` then returns a `LearnedSigmaModel`, which answers
`sigma_u` / `sigma_log_range` with the graph's values for the window that localizer
localized last (the pipeline asks right after its step, one localizer per array), clipped
as above, and falls back to the card's (or the fallback) model when the localizer has no
sigma yet. Any other localizer gets the card model as before.

Fallback: a localizer without an entry in the card gets `fallback_model(name)`: constants
(sigma_u = FALLBACK_SIGMA_U_RAD, sigma_log_range = FALLBACK_SIGMA_LOG_RANGE) that are wider
than any fitted entry's median, flagged `calibrated = False`, so a fusion that uses it errs on
the side of trusting the array too little, never too much.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs_plugin.artifacts import UNCERTAINTY_JSON

KNOWN_FEATURES = ("1", "Q", "C_clo", "ln_W", "sin_el")
"""Every regressor a model may use (module docstring)."""
DEFAULT_FEATURES = ("1", "ln_W", "sin_el")
"""The regressors of the shipped card (module docstring: why not Q and C_clo)."""

CHI2_2DOF_1SIGMA = 2.2957
"""chi-square 2 dof quantile of 0.6827 (the 1-D 1-sigma probability)."""
CHI2_2DOF_2SIGMA = 6.1801
"""chi-square 2 dof quantile of 0.9545 (the 1-D 2-sigma probability)."""

SIGMA_U_MIN, SIGMA_U_MAX = 1e-3, 0.6
"""Clip of sigma_u, rad (0.06 deg .. 34 deg)."""
SIGMA_LOGR_MIN, SIGMA_LOGR_MAX = 0.02, 3.0
"""Clip of sigma_log_range."""

FALLBACK_SIGMA_U_RAD = 0.1
"""sigma_u of a localizer with no fitted entry, rad (5.7 deg)."""
FALLBACK_SIGMA_LOG_RANGE = 0.7
"""sigma_log_range of a localizer with no fitted entry (a factor of 2 at 1 sigma)."""


def features(Q: np.ndarray | float, C_clo: np.ndarray | float, W: np.ndarray | float,
             sin_el: np.ndarray | float,
             names: tuple[str, ...] = DEFAULT_FEATURES) -> np.ndarray:
    """(K, len(names)) float64 design matrix of the named KNOWN_FEATURES.

    Args:
        Q, C_clo: the probe cues. W: window, s (> 0). sin_el: the estimate's u_z in [-1, 1].
        Scalars broadcast against arrays.
    """
    Q, C, W, E = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=np.float64))
                                       for v in (Q, C_clo, W, sin_el)))
    if np.any(W <= 0):
        raise ValueError(f"W must be > 0 s, got {W[W <= 0][:3]}")
    cols = {"1": np.ones_like(Q), "Q": Q, "C_clo": C, "ln_W": np.log(W),
            "sin_el": np.clip(E, -1.0, 1.0)}
    unknown = [n for n in names if n not in cols]
    if unknown:
        raise ValueError(f"unknown uncertainty features {unknown}; known: "
                         f"{', '.join(KNOWN_FEATURES)}")
    return np.column_stack([cols[n] for n in names])


@dataclass(frozen=True)
class UncertaintyModel:
    """One localizer's error model (module docstring).

    Attributes:
        localizer: the localizer name.
        coef_u: coefficients of ln sigma_u on `features`.
        coef_logr: coefficients of ln sigma_log_range on `features`.
        features: the names of the regressors (KNOWN_FEATURES), in coefficient order.
        calibrated: False for the documented fallback (constants, nothing fitted).
        info: the card's other keys for this entry (coverage, n, sessions, command).
    """

    localizer: str
    coef_u: tuple[float, ...]
    coef_logr: tuple[float, ...]
    features: tuple[str, ...] = DEFAULT_FEATURES
    calibrated: bool = True
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.features)
        bad = [n for n in names if n not in KNOWN_FEATURES]
        if bad or not names:
            raise ValueError(f"uncertainty model {self.localizer!r}: features {list(names)} "
                             f"must be among {', '.join(KNOWN_FEATURES)}")
        object.__setattr__(self, "features", names)
        for name in ("coef_u", "coef_logr"):
            c = tuple(float(v) for v in getattr(self, name))
            if len(c) != len(names) or not all(math.isfinite(v) for v in c):
                raise ValueError(f"uncertainty model {self.localizer!r}: {name} = {c} must be "
                                 f"{len(names)} finite numbers ({', '.join(names)})")
            object.__setattr__(self, name, c)

    def design(self, Q: np.ndarray | float, C_clo: np.ndarray | float, W: np.ndarray | float,
               sin_el: np.ndarray | float) -> np.ndarray:
        """(K, F) this model's design matrix (`features` with its names)."""
        return features(Q, C_clo, W, sin_el, self.features)

    def sigma_u(self, Q: float, C_clo: float, W: float, sin_el: float) -> float:
        """1-sigma direction error per tangent axis, rad."""
        return float(self.sigmas_u(Q, C_clo, W, sin_el)[0])

    def sigma_log_range(self, Q: float, C_clo: float, W: float, sin_el: float) -> float:
        """1-sigma of ln(range)."""
        return float(self.sigmas_log_range(Q, C_clo, W, sin_el)[0])

    def sigmas_u(self, Q: np.ndarray | float, C_clo: np.ndarray | float,
                 W: np.ndarray | float, sin_el: np.ndarray | float) -> np.ndarray:
        """(K,) sigma_u of K steps, rad."""
        x = self.design(Q, C_clo, W, sin_el)
        return np.clip(np.exp(x @ np.array(self.coef_u)), SIGMA_U_MIN, SIGMA_U_MAX)

    def sigmas_log_range(self, Q: np.ndarray | float, C_clo: np.ndarray | float,
                         W: np.ndarray | float, sin_el: np.ndarray | float) -> np.ndarray:
        """(K,) sigma_log_range of K steps."""
        x = self.design(Q, C_clo, W, sin_el)
        return np.clip(np.exp(x @ np.array(self.coef_logr)), SIGMA_LOGR_MIN, SIGMA_LOGR_MAX)

    def to_dict(self) -> dict[str, Any]:
        """The card entry of this model (JSON-ready)."""
        return {**self.info, "features": list(self.features), "coef_u": list(self.coef_u),
                "coef_logr": list(self.coef_logr)}


def fallback_model(localizer: str) -> UncertaintyModel:
    """The documented constants for a localizer the card has no entry for."""
    return UncertaintyModel(localizer=localizer, coef_u=(math.log(FALLBACK_SIGMA_U_RAD),),
                            coef_logr=(math.log(FALLBACK_SIGMA_LOG_RANGE),), features=("1",),
                            calibrated=False, info={"fallback": True})


class SigmaSource:
    """What `LearnedSigmaModel` reads: a localizer with `has_sigma` and `last_sigma`
    ((sigma_u rad, sigma_log_range) of its last window, or None); OnnxLocalizer is one."""

    has_sigma: bool
    last_sigma: tuple[float, float] | None


@dataclass(frozen=True)
class LearnedSigmaModel(UncertaintyModel):
    """The card model (`coef_*`, `features`) with the localizer's own sigmas preferred.

    Attributes:
        source: the localizer whose `last_sigma` is read (not compared, not serialised).
    """

    source: Any = field(default=None, compare=False, repr=False)

    def _learned(self) -> tuple[float, float] | None:
        src = self.source
        sig = getattr(src, "last_sigma", None) if src is not None else None
        if sig is None:
            return None
        su, sr = float(sig[0]), float(sig[1])
        if not (math.isfinite(su) and math.isfinite(sr)):
            return None
        return (min(max(su, SIGMA_U_MIN), SIGMA_U_MAX),
                min(max(sr, SIGMA_LOGR_MIN), SIGMA_LOGR_MAX))

    def sigma_u(self, Q: float, C_clo: float, W: float, sin_el: float) -> float:
        """The localizer's sigma_u of its last window, rad (the card model's without one)."""
        sig = self._learned()
        return sig[0] if sig is not None else super().sigma_u(Q, C_clo, W, sin_el)

    def sigma_log_range(self, Q: float, C_clo: float, W: float, sin_el: float) -> float:
        """The localizer's sigma_log_range of its last window (the card model's without one)."""
        sig = self._learned()
        return sig[1] if sig is not None else super().sigma_log_range(Q, C_clo, W, sin_el)


def uncertainty_for(localizer: Any, name: str,
                    path: str | Path | None = UNCERTAINTY_JSON) -> UncertaintyModel:
    """The error model a pipeline should use for `localizer` (registered as `name`): a
    `LearnedSigmaModel` over the card model when the localizer gives its own sigmas
    (`has_sigma`), the card model (`load_uncertainty`) otherwise."""
    base = load_uncertainty(name, path)
    if not getattr(localizer, "has_sigma", False):
        return base
    return LearnedSigmaModel(localizer=base.localizer, coef_u=base.coef_u,
                             coef_logr=base.coef_logr, features=base.features,
                             calibrated=base.calibrated,
                             info={**base.info, "learned_sigma": True}, source=localizer)


def read_uncertainty_card(path: str | Path = UNCERTAINTY_JSON) -> dict[str, UncertaintyModel]:
    """Every model of a card, by localizer name.

    Raises:
        OSError: the file cannot be read. ValueError: not a card (named key or value).
    """
    p = Path(path)
    try:
        card = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not JSON ({e})") from None
    if not isinstance(card, dict) or not isinstance(card.get("localizers"), dict):
        raise ValueError(f"{p}: an uncertainty card needs a 'localizers' table")
    out: dict[str, UncertaintyModel] = {}
    for name, entry in card["localizers"].items():
        if not isinstance(entry, dict) or "coef_u" not in entry or "coef_logr" not in entry:
            raise ValueError(f"{p}: localizer {name!r} needs coef_u and coef_logr")
        info = {k: v for k, v in entry.items() if k not in ("coef_u", "coef_logr", "features")}
        try:
            out[name] = UncertaintyModel(localizer=name, coef_u=tuple(entry["coef_u"]),
                                         coef_logr=tuple(entry["coef_logr"]),
                                         features=tuple(entry.get("features", ())), info=info)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{p}: {e}") from None
    return out


def load_uncertainty(localizer: str,
                     path: str | Path | None = UNCERTAINTY_JSON) -> UncertaintyModel:
    """The fitted model of `localizer` from the card, or `fallback_model` when the card has
    no entry for it (or `path` is None)."""
    if path is None:
        return fallback_model(localizer)
    models = read_uncertainty_card(path)
    return models.get(localizer) or fallback_model(localizer)


def write_uncertainty_card(models: list[UncertaintyModel], path: str | Path,
                           meta: dict[str, Any] | None = None) -> Path:
    """Write a card holding `models` (and `meta` at the top level)."""
    p = Path(path)
    card = {**(meta or {}), "localizers": {m.localizer: m.to_dict() for m in models}}
    p.write_text(json.dumps(card, indent=2, sort_keys=False) + "\n")
    return p


def direction_coverage(theta_rad: np.ndarray, sigma_u: np.ndarray) -> tuple[float, float]:
    """Fractions of angles within 1 and 2 sigma (2-dof convention, module docstring)."""
    d2 = (np.asarray(theta_rad) / np.asarray(sigma_u)) ** 2
    return float(np.mean(d2 <= CHI2_2DOF_1SIGMA)), float(np.mean(d2 <= CHI2_2DOF_2SIGMA))


def range_coverage(log_ratio: np.ndarray, sigma_logr: np.ndarray) -> tuple[float, float]:
    """Fractions of |ln(r_hat / r_true)| within 1 and 2 sigma."""
    z = np.abs(np.asarray(log_ratio)) / np.asarray(sigma_logr)
    return float(np.mean(z <= 1.0)), float(np.mean(z <= 2.0))
