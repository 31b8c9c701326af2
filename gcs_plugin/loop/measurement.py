"""One array's pipeline step -> a `Measurement` in the site frame (the fusion tracker's input).

The localizer's raw estimate p (array frame, m) gives the direction u = p / |p| and the
range |p|; `ArrayPlacement.dir_to_site` rotates u into the site ENU frame and the placement's
origin is where u starts. The uncertainties come from the localizer's calibrated
`UncertaintyModel` evaluated on the step's cues (Q, C_clo), window W and the estimate's
elevation.

`measurements_from_step` adds one bearing-only measurement (range NaN, sigma_log_range inf,
`source_index` 1, 2, ...) per further source a multi-source front-end found in the step
(`StepResult.sources`, gcs_plugin.acoustic.multi_source), each with its own sigma_u.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from adapters.placement import ArrayPlacement
from gcs_plugin.acoustic.uncertainty import UncertaintyModel
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.types import Measurement

MIN_RANGE_M = 1e-6
"""An estimate nearer the array origin than this has no direction (not a measurement)."""


def measurement_from_step(step: StepResult, placement: ArrayPlacement,
                          uncertainty: UncertaintyModel,
                          use_range: bool = True) -> Measurement | None:
    """The site-frame measurement of one step, or None when the step did not localize.

    Args:
        step: a pipeline step of the array `placement` names.
        placement: where that array stands in the site.
        uncertainty: its localizer's error model.
        use_range: False drops the range (NaN, sigma inf): bearings only.
    """
    p = np.asarray(step.estimate.p, dtype=np.float64).reshape(3)
    if not step.localized or not np.all(np.isfinite(p)):
        return None
    r = float(np.linalg.norm(p))
    if r < MIN_RANGE_M:
        return None
    Q, C, W = float(step.cues.Q), float(step.cues.C_clo), float(step.estimate.W)
    sin_el = float(p[2] / r)  # the array frame's z is the site's up
    u = placement.dir_to_site(p / r)
    u = u / np.linalg.norm(u)
    if use_range:
        range_m, s_logr = r, uncertainty.sigma_log_range(Q, C, W, sin_el)
    else:
        range_m, s_logr = math.nan, math.inf
    return Measurement(array_id=placement.array_id, t_k=step.t_k, utc=step.utc_k, u=u,
                       origin=placement.origin, sigma_u_rad=uncertainty.sigma_u(Q, C, W, sin_el),
                       range_m=range_m, sigma_log_range=s_logr, W=W,
                       alpha=step.estimate.alpha, cues=step.cues)


def measurements_from_step(step: StepResult, placement: ArrayPlacement,
                           uncertainty: UncertaintyModel,
                           use_range: bool = True) -> list[Measurement]:
    """Every site-frame measurement of one step: the dominant one first
    (`measurement_from_step`, source_index 0), then one bearing-only measurement per
    further source (`step.sources`, source_index 1, 2, ... in their order, sigma_u their
    own); [] when the step did not localize.

    Args: as `measurement_from_step`; use_range applies to the dominant one only.
    """
    first = measurement_from_step(step, placement, uncertainty, use_range)
    if first is None:
        return []
    out = [first]
    for i, det in enumerate(step.sources, start=1):
        u = placement.dir_to_site(np.asarray(det.u, dtype=np.float64).reshape(3))
        u = u / np.linalg.norm(u)
        out.append(replace(first, u=u, sigma_u_rad=det.sigma_u_rad, range_m=math.nan,
                           sigma_log_range=math.inf, source_index=i))
    return out
