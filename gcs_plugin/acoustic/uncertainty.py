"""Calibrated uncertainty of a localizer's direction and range, from the step's cues.

Each localizer (`classical`, `classical+refl`, `onnx`) has its own `UncertaintyModel`,
a log-linear model of its 1-sigma errors in the step's label-free cues:

    ln sigma_u         = a_u + b_u Q + c_u C_clo + d_u ln W      (rad)
    ln sigma_log_range = a_r + b_r Q + c_r C_clo + d_r ln W      (dimensionless)

clipped to [SIGMA_U_MIN, SIGMA_U_MAX] and [SIGMA_LOGR_MIN, SIGMA_LOGR_MAX].

Conventions (what "1 sigma" means, and so what coverage counts):

- Direction: sigma_u is the std *per axis* of the direction error in the 2-D plane
  perpendicular to the true direction (isotropic). The angle theta between the estimate and
  the truth then has theta^2 / sigma_u^2 ~ chi-square with 2 dof (theta is Rayleigh(sigma_u)).
  "Within k sigma" is the 2-dof region of the 1-D k-sigma probability: theta^2 / sigma_u^2 <=
  2.296 (68.27 %) and <= 6.180 (95.45 %), i.e. theta <= 1.515 sigma_u and <= 2.486 sigma_u.
- Range: e = ln(r_hat / r_true) ~ N(0, sigma_log_range^2); within k sigma is |e| <= k sigma.

The coefficients are maximum-likelihood fits under those models on validation sessions only
(`models/fit_uncertainty.py`, `cuas`-less: `python -m models.fit_uncertainty`), stored in one
JSON card (`UNCERTAINTY_JSON`, one entry per localizer, with the coverage measured on the
fitting steps); docs/fusion.md has the figures and the command.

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

UNCERTAINTY_JSON = Path(__file__).resolve().parents[2] / "models" / "artifacts" / \
    "uncertainty.json"
"""The shipped card: one fitted `UncertaintyModel` per localizer name."""

FEATURES = ("1", "Q", "C_clo", "ln_W")
"""The regressors of both log-linear models, in coefficient order."""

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


def features(Q: np.ndarray | float, C_clo: np.ndarray | float,
             W: np.ndarray | float) -> np.ndarray:
    """(K, 4) float64 design matrix [1, Q, C_clo, ln W] (W in s, > 0)."""
    Q = np.atleast_1d(np.asarray(Q, dtype=np.float64))
    C = np.atleast_1d(np.asarray(C_clo, dtype=np.float64))
    W = np.atleast_1d(np.asarray(W, dtype=np.float64))
    if np.any(W <= 0):
        raise ValueError(f"W must be > 0 s, got {W[W <= 0][:3]}")
    return np.column_stack([np.ones_like(Q), Q, C, np.log(W)])


@dataclass(frozen=True)
class UncertaintyModel:
    """One localizer's error model (module docstring).

    Attributes:
        localizer: the localizer name.
        coef_u: (4,) coefficients of ln sigma_u on FEATURES.
        coef_logr: (4,) coefficients of ln sigma_log_range on FEATURES.
        calibrated: False for the documented fallback (constants, nothing fitted).
        info: the card's other keys for this entry (coverage, n, sessions, command).
    """

    localizer: str
    coef_u: tuple[float, ...]
    coef_logr: tuple[float, ...]
    calibrated: bool = True
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for name in ("coef_u", "coef_logr"):
            c = tuple(float(v) for v in getattr(self, name))
            if len(c) != len(FEATURES) or not all(math.isfinite(v) for v in c):
                raise ValueError(f"uncertainty model {self.localizer!r}: {name} = {c} must be "
                                 f"{len(FEATURES)} finite numbers ({', '.join(FEATURES)})")
            object.__setattr__(self, name, c)

    def sigma_u(self, Q: float, C_clo: float, W: float) -> float:
        """1-sigma direction error per tangent axis, rad."""
        x = features(Q, C_clo, W)[0]
        return float(np.clip(np.exp(x @ np.array(self.coef_u)), SIGMA_U_MIN, SIGMA_U_MAX))

    def sigma_log_range(self, Q: float, C_clo: float, W: float) -> float:
        """1-sigma of ln(range)."""
        x = features(Q, C_clo, W)[0]
        return float(np.clip(np.exp(x @ np.array(self.coef_logr)), SIGMA_LOGR_MIN,
                             SIGMA_LOGR_MAX))

    def to_dict(self) -> dict[str, Any]:
        """The card entry of this model (JSON-ready)."""
        return {**self.info, "coef_u": list(self.coef_u), "coef_logr": list(self.coef_logr)}


def fallback_model(localizer: str) -> UncertaintyModel:
    """The documented constants for a localizer the card has no entry for."""
    return UncertaintyModel(localizer=localizer,
                            coef_u=(math.log(FALLBACK_SIGMA_U_RAD), 0.0, 0.0, 0.0),
                            coef_logr=(math.log(FALLBACK_SIGMA_LOG_RANGE), 0.0, 0.0, 0.0),
                            calibrated=False, info={"fallback": True})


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
    if list(card.get("features", [])) != list(FEATURES):
        raise ValueError(f"{p}: features {card.get('features')!r}, expected {list(FEATURES)}")
    out: dict[str, UncertaintyModel] = {}
    for name, entry in card["localizers"].items():
        if not isinstance(entry, dict) or "coef_u" not in entry or "coef_logr" not in entry:
            raise ValueError(f"{p}: localizer {name!r} needs coef_u and coef_logr")
        info = {k: v for k, v in entry.items() if k not in ("coef_u", "coef_logr")}
        out[name] = UncertaintyModel(localizer=name, coef_u=tuple(entry["coef_u"]),
                                     coef_logr=tuple(entry["coef_logr"]), info=info)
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
    card = {**(meta or {}), "features": list(FEATURES),
            "localizers": {m.localizer: m.to_dict() for m in models}}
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
