"""measurement_from_step: a pipeline step of a placed array -> a site-frame Measurement."""

from __future__ import annotations

import math

import numpy as np

from adapters.clock import Utc
from adapters.placement import ArrayPlacement
from gcs_plugin.acoustic.uncertainty import UncertaintyModel
from gcs_plugin.loop.measurement import measurement_from_step
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.types import AcousticState, Action, Estimate, ProbeCues, Track, TrackStatus

UTC0 = Utc.parse("2025-01-01T00:00:00Z")
MODEL = UncertaintyModel("classical", coef_u=(-5.0, -1.0, 0.0, -0.5, -1.0),
                         coef_logr=(-1.5, -0.5, 0.0, 0.0, 0.3),
                         features=("1", "Q", "C_clo", "ln_W", "sin_el"))


def step(p: np.ndarray, localized: bool = True, t_k: float = 1.2, W: float = 0.5) -> StepResult:
    cues = ProbeCues(Q=0.6, D=0.1, C_clo=0.97, tau=np.zeros(6), q=np.ones(6))
    track = Track(track_id=0, t=t_k, x=np.full(6, np.nan), P=np.full((6, 6), np.nan),
                  xi=math.nan, xi_bar=0.0, status=TrackStatus.NONE, utc=UTC0 + t_k)
    est = Estimate(t_k=t_k, W=W, alpha=0.7, p=p, t_out=t_k + W / 2, L_i=0.0)
    return StepResult(t_k=t_k, cues=cues, state=AcousticState(0.6, 0.1, 0.97, 0.0),
                      action=Action(W=W, alpha=0.7), estimate=est, track=track,
                      localized=localized, gap=False, utc_k=UTC0 + t_k,
                      utc_out=UTC0 + (t_k + W / 2))


def test_a_localized_step_becomes_a_site_frame_measurement() -> None:
    placement = ArrayPlacement("east", east_m=20.0, north_m=-3.0, up_m=1.5, yaw_deg=90.0)
    p = np.array([3.0, 4.0, 12.0])  # array frame
    m = measurement_from_step(step(p), placement, MODEL)
    assert m is not None
    assert m.array_id == "east" and m.t_k == 1.2 and m.utc == UTC0 + 1.2
    np.testing.assert_allclose(m.origin, [20.0, -3.0, 1.5])
    # yaw 90: the array's +y points east, so its +x points south
    np.testing.assert_allclose(m.u, np.array([4.0, -3.0, 12.0]) / 13.0, atol=1e-12)
    np.testing.assert_allclose(m.position, placement.to_site(p), atol=1e-9)
    assert m.range_m == 13.0
    assert m.sigma_u_rad == MODEL.sigma_u(0.6, 0.97, 0.5, 12.0 / 13.0)  # elevation: p_z / |p|
    assert m.sigma_log_range == MODEL.sigma_log_range(0.6, 0.97, 0.5, 12.0 / 13.0)
    assert m.W == 0.5 and m.alpha == 0.7 and m.cues.Q == 0.6


def test_bearing_only_drops_the_range() -> None:
    m = measurement_from_step(step(np.array([1.0, 2.0, 3.0])), ArrayPlacement("a"), MODEL,
                              use_range=False)
    assert m is not None and math.isnan(m.range_m) and m.sigma_log_range == math.inf
    assert not m.has_range


def test_a_step_that_did_not_localize_gives_none() -> None:
    assert measurement_from_step(step(np.full(3, np.nan), localized=False),
                                 ArrayPlacement("a"), MODEL) is None
    assert measurement_from_step(step(np.zeros(3)), ArrayPlacement("a"), MODEL) is None
