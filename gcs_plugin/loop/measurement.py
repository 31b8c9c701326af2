"""One array's pipeline step -> a `Measurement` in the site frame (the fusion tracker's input).

The localizer's raw estimate p (array frame, m) gives the direction u = p / |p| and the
range |p|; `ArrayPlacement.dir_to_site` rotates u into the site ENU frame and the placement's
origin is where u starts. The uncertainties come from the localizer's calibrated
`UncertaintyModel` evaluated on the step's cues (Q, C_clo), window W and the estimate's
elevation.

`measurements_from_step` gives every bearing of a step. Without a multi-source front-end
(`StepResult.sources` empty) that is the one measurement above. With one, the bearings are the
front-end's detections (gcs_plugin.acoustic.multi_source), each with its own sigma_u, and not
the localizer's direction: with two drones in the window, the localizer's one plane-wave fit
mixes the pairs' delays of both. Measured on rooftop-val-tri3-pair (fixed:0.23@classical,
every step of the 3 arrays x 2 sessions): the localizer's direction was within 3 deg of a
drone in 51-85 % of the steps per array (P90 error 4-28 deg), the front-end's further
detections in 83-100 %. The detection within `DOMINANT_SEPARATION_DEG` of the localizer's
direction (else the strongest) is the dominant measurement (source_index 0) and carries the
localizer's range; the others are bearing-only (range NaN, sigma_log_range inf,
`source_index` 1, 2, ...). Each carries its `detection_score`: the front-end's detection test
stands for the presence test of the step's cues, which a second drone in the window fails
(the probe's Q and C_clo measure one coherent source: on rooftop-val-tri3-pair, 6-29 % of
the arrays' steps passed them).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from adapters.placement import ArrayPlacement
from gcs_plugin.acoustic.multi_source import DOMINANT_SEPARATION_DEG, angle_deg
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
    """Every site-frame measurement of one step (module docstring), the dominant one first
    (source_index 0); [] when the step did not localize.

    Without detections (`step.sources` empty) this is [`measurement_from_step`]. With them:
    the detection nearest the localizer's direction, if within DOMINANT_SEPARATION_DEG, else
    the strongest, is the dominant measurement (its direction and sigma_u, the localizer's
    range and sigma_log_range when use_range); every other detection, in order, one
    bearing-only measurement (source_index 1, 2, ...).

    Args: as `measurement_from_step`; use_range applies to the dominant one only.
    """
    first = measurement_from_step(step, placement, uncertainty, use_range)
    if first is None:
        return []
    if not step.sources:
        return [first]
    p = np.asarray(step.estimate.p, dtype=np.float64).reshape(3)
    seps = [angle_deg(d.u, p) for d in step.sources]
    j = int(np.argmin(seps)) if min(seps) <= DOMINANT_SEPARATION_DEG else 0
    ordered = [step.sources[j], *(d for i, d in enumerate(step.sources) if i != j)]
    out = []
    for i, det in enumerate(ordered):
        u = placement.dir_to_site(np.asarray(det.u, dtype=np.float64).reshape(3))
        bearing_only = {} if i == 0 else {"range_m": math.nan, "sigma_log_range": math.inf,
                                          "source_index": i}
        out.append(replace(first, u=u / np.linalg.norm(u), sigma_u_rad=det.sigma_u_rad,
                           detection_score=det.score, **bearing_only))
    return out
