"""From the steps of a site's arrays to fused tracks: the one path replay and a live node share.

`SiteFusion` owns a `FusionTracker` and what it needs to be fed from pipelines: each
array's `ArrayPlacement`, the localizer's `UncertaintyModel`, and the rule that decides when
a scan is complete. Every array's steps go in through `push_step` (a step that localized
gives its `Measurement`s by `measurements_from_step`: the dominant, then a bearing-only one
per extra source of a multi-source front-end; one that did not localize still moves that
array's clock forward), already-made measurements (a live fusion node receiving them from edge
nodes) through `push_measurements` (one array's step: all its measurements at once) or
`push_measurement`.

When a scan is released (processed by the tracker):

- Each array's steps arrive in its own UTC order, one every `step_s` (the pipelines' step
  period). An array whose latest step is at UTC w has therefore reported everything before
  w + step_s. The site has reported everything before `R = min over arrays (w_a + step_s)`,
  and a scan is released as soon as its end is at or before R: with every array on time, a
  scan goes out the moment its last array's step arrives (no added wait).
- An array that falls silent (a dead edge node) must not hold the site: a scan is also
  released once the newest UTC any array reported is `lag_s` past the scan's end. A step
  of that array arriving later than that is dropped (counted in `dropped_late`).
  Until every array has reported once, only this second rule applies.

The measurements are held here until they are before the release point, then handed to the
tracker in (UTC, array) order with the tracker's own lag at 0, so the tracker sees exactly
the in-order stream (its lag buffer is not needed behind this one).

Usage:

    fusion = SiteFusion(placements, load_uncertainty("classical"))
    for array_id, step in steps_in_arrival_order:
        for scan in fusion.push_step(array_id, step):   # FusionStep, in UTC order
            ...scan.tracks (site frame)
    fusion.flush()                                      # end of stream
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from adapters.clock import Utc
from adapters.placement import ArrayPlacement
from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER
from gcs_plugin.acoustic.uncertainty import UncertaintyModel
from gcs_plugin.loop.fusion import FusionStep, FusionTracker
from gcs_plugin.loop.measurement import measurements_from_step
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.loop.policy import STEP_RATE_HZ
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import Measurement, Track

__all__ = ["SiteFusion"]

LONE_BIRTH_SIGMA_LOG = 1.0
"""A single-array site with ranges: an extra source's bearing (no range of its own) starts
a track at its step's dominant range with this ln-range sigma (a factor e either way: the
track is placed in direction, its range is a guess that later bearings do not correct)."""

RELEASE_EPS_S = 1e-6
"""Slack on the release point, s (UTC arithmetic is exact to the nanosecond)."""


@dataclass(frozen=True)
class FusionOptions:
    """How a site's SiteFusion runs, in `cuas replay SITE`, `cuas eval` and `cuas run` alike
    (site.toml's [fusion] table gives these; defaults chosen on -val sets).

    Attributes:
        lag_s: release a scan this long past its end even if an array is silent, s.
        use_range: fuse the localizers' ranges (False: bearings only); None (default):
            bearings only with two or more arrays, ranges with one (a single array has no
            other way to place a track). Chosen on rooftop-val-tri3 (fixed:0.23@classical,
            pooled): fused E 0.35 m bearings only, 0.66 m with the loudness ranges, which
            are biased by a drone's unknown source level and pull the crossing bearings.
        min_crossing_deg: smallest crossing angle of a triangulated birth, deg.
        xi_min: the confirmation threshold on xi_bar (None: the Tracker's).
        sigma_u_scale: every bearing's sigma_u times this (the card's model scaled);
            None (default): SIGMA_U_SCALE of the localizer (1.0 for one it does not name).
    """

    lag_s: float = 0.5
    use_range: bool | None = None
    min_crossing_deg: float = 10.0
    xi_min: float | None = None
    sigma_u_scale: float | None = None

    def range_used(self, n_arrays: int) -> bool:
        """Whether the localizers' ranges are fused on a site of `n_arrays` arrays."""
        return n_arrays == 1 if self.use_range is None else bool(self.use_range)

    def site_uncertainty(self, model: UncertaintyModel) -> UncertaintyModel:
        """The localizer's card model with this site's sigma_u scale applied (SIGMA_U_SCALE
        of the localizer unless `sigma_u_scale` is set): what every array's measurements
        carry, at the edge as in a replay."""
        scale = (SIGMA_U_SCALE.get(model.localizer, 1.0) if self.sigma_u_scale is None
                 else self.sigma_u_scale)
        return scaled_uncertainty(model, scale)


SIGMA_U_SCALE: dict[str, float] = {"classical": 0.6, REFLECTION_LOCALIZER: 0.8, "onnx": 1.0}
"""The sigma_u scale of each localizer's card in a site's fusion, chosen on rooftop-val-tri3
(fixed:0.23). The card's ML fit of a heavy-tailed error (coverage 73 % / 85 % at 1 / 2 sigma
for classical on validation) gives a sigma too wide for the typical bearing and a fused
covariance too large. classical: scale 1.0 / 0.7 / 0.6 / 0.5 gave NEES mean 1.10 / 1.70 /
2.17 / 3.30, in the 95 % band 0.72 / 0.85 / 0.88 / 0.88, E 0.347 / 0.336 / 0.336 / 0.466 m.
onnx: scale 2.0 / 1.5 / 1.0 / 0.8 / 0.6 gave NEES mean 0.73 / 1.15 / 2.28 / 3.37 / 6.31, in
the band 0.82 / 0.89 / 0.93 / 0.91 / 0.76, E 0.187 / 0.184 / 0.181 / 0.181 / 0.191 m.
classical+refl: scale 1.0 / 0.8 / 0.6 / 0.5 gave NEES mean 0.92 / 1.33 / 2.25 / 3.19, in the
band 0.61 / 0.67 / 0.73 / 0.75, E 0.292 / 0.293 / 0.371 / 0.393 m (0.8: the same E as 1.0,
NEES nearer 3)."""

DEFAULT_FUSION = FusionOptions()
"""The fusion options of `cuas replay SITE`, `cuas eval` on site benchmarks and `cuas run`
on a site without a [fusion] table."""

def scaled_uncertainty(model: UncertaintyModel, sigma_u_scale: float) -> UncertaintyModel:
    """`model` with sigma_u times `sigma_u_scale` (its constant coefficient moved by the log;
    a model without the constant feature gets it appended)."""
    if not (math.isfinite(sigma_u_scale) and sigma_u_scale > 0):
        raise ValueError(f"sigma_u_scale must be > 0, got {sigma_u_scale}")
    if sigma_u_scale == 1.0:
        return model
    feats, cu, cr = list(model.features), list(model.coef_u), list(model.coef_logr)
    if "1" not in feats:
        feats, cu, cr = [*feats, "1"], [*cu, 0.0], [*cr, 0.0]
    cu[feats.index("1")] += math.log(sigma_u_scale)
    return UncertaintyModel(localizer=model.localizer, coef_u=tuple(cu), coef_logr=tuple(cr),
                            features=tuple(feats), calibrated=model.calibrated,
                            info=model.info)


class SiteFusion:
    """Per-array steps or measurements in, fused `FusionStep`s out (module docstring).

    Args:
        placements: array id -> where that array stands (the site's arrays; a step or
            measurement of any other id is refused).
        uncertainty: the localizer's error model (one for every array), or array id -> model.
        lifecycle: the Tracker whose thresholds the tracker uses (default Tracker()).
        lag_s: how long past a scan's end the newest UTC may run before the scan is released
            without a silent array, s (>= 0).
        min_crossing_deg: the tracker's smallest birth crossing angle, deg.
        use_range: False: bearings only (the localizers' ranges are dropped).
        step_s: the pipelines' step period, s (default 1 / STEP_RATE_HZ).
        epoch: UTC of t = 0 for the tracks' `t` (default: the tracker's, the first
            measurement's stream start).
        xi_min: the tracker's confirmation threshold on xi_bar (default the lifecycle's;
            FusionTracker says why a site sets its own).
    """

    def __init__(self, placements: Mapping[str, ArrayPlacement],
                 uncertainty: UncertaintyModel | Mapping[str, UncertaintyModel],
                 lifecycle: Tracker | None = None, lag_s: float = 0.5,
                 min_crossing_deg: float = 10.0, use_range: bool = True,
                 step_s: float = 1.0 / STEP_RATE_HZ, epoch: Utc | None = None,
                 xi_min: float | None = None) -> None:
        if not placements:
            raise ValueError("SiteFusion needs at least one array placement")
        for aid, p in placements.items():
            if not isinstance(p, ArrayPlacement) or p.array_id != aid:
                raise ValueError(f"placements[{aid!r}] must be the ArrayPlacement of {aid!r}, "
                                 f"got {p!r}")
        if isinstance(uncertainty, UncertaintyModel):
            models = {aid: uncertainty for aid in placements}
        else:
            missing = sorted(set(placements) - set(uncertainty))
            if missing:
                raise ValueError(f"no uncertainty model for arrays {missing}")
            models = dict(uncertainty)
        if not (math.isfinite(lag_s) and lag_s >= 0):
            raise ValueError(f"lag_s must be a finite number >= 0 s, got {lag_s}")
        if not (math.isfinite(step_s) and step_s > 0):
            raise ValueError(f"step_s must be > 0 s, got {step_s}")
        self.placements = dict(placements)
        self.uncertainty = models
        self.use_range = bool(use_range)
        self.lag_s = float(lag_s)
        self.step_s = float(step_s)
        lone = LONE_BIRTH_SIGMA_LOG if len(self.placements) == 1 and self.use_range else None
        self.tracker = FusionTracker(lifecycle=lifecycle, lag_s=0.0,
                                     min_crossing_deg=min_crossing_deg, epoch=epoch,
                                     xi_min=xi_min, lone_birth_sigma_log=lone)
        self._latest: dict[str, Utc] = {}
        self._held: list[tuple[int, str, int, Measurement]] = []
        self._seq = itertools.count()
        self._released: Utc | None = None
        self.n_measurements = 0
        self.last_measurement: Measurement | None = None
        """The dominant measurement the last push_step made (None: it did not localize)."""
        self.last_measurements: list[Measurement] = []
        """Every measurement the last push_step made (dominant first)."""

    @classmethod
    def from_options(cls, placements: Mapping[str, ArrayPlacement], model: UncertaintyModel,
                     options: FusionOptions = DEFAULT_FUSION, *, epoch: Utc | None = None,
                     step_s: float = 1.0 / STEP_RATE_HZ,
                     lifecycle: Tracker | None = None) -> SiteFusion:
        """The SiteFusion of a site from its options: the one way replay, eval and the live
        fusion node build it (range rule and sigma_u scale resolved by `options`)."""
        return cls(placements, options.site_uncertainty(model), lifecycle=lifecycle,
                   lag_s=options.lag_s, min_crossing_deg=options.min_crossing_deg,
                   use_range=options.range_used(len(placements)), step_s=step_s,
                   epoch=epoch, xi_min=options.xi_min)

    # -- input ---------------------------------------------------------------------------
    def push_step(self, array_id: str, step: StepResult) -> list[FusionStep]:
        """One pipeline step of `array_id` (localized or not): every measurement it gives
        (the dominant, then one per extra source); returns the scans released."""
        placement = self._placement(array_id)
        ms = measurements_from_step(step, placement, self.uncertainty[array_id],
                                    use_range=self.use_range)
        self.last_measurements = ms
        self.last_measurement = ms[0] if ms else None
        if ms:
            return self.push_measurements(ms)
        return self._advance(array_id, step.utc_k)

    def push_measurement(self, m: Measurement) -> list[FusionStep]:
        """One measurement (already in the site frame); returns the scans released."""
        if not isinstance(m, Measurement):
            raise TypeError(f"push_measurement takes a Measurement, got {type(m).__name__}")
        self._placement(m.array_id)
        self._hold(m)
        return self._advance(m.array_id, m.utc)

    def push_measurements(self, ms: Sequence[Measurement]) -> list[FusionStep]:
        """Every measurement of one array's step (the dominant, then the extra sources: one
        array, one UTC), held together before the release moves, so none of them arrives
        after its scan was released (pushing them one by one would drop the extras of the
        step that completes a scan); returns the scans released."""
        if not ms:
            raise ValueError("push_measurements needs at least one measurement")
        for m in ms:
            if not isinstance(m, Measurement):
                raise TypeError(f"push_measurements takes Measurements, got {type(m).__name__}")
            if (m.array_id, m.utc) != (ms[0].array_id, ms[0].utc):
                raise ValueError(f"push_measurements takes one step of one array: "
                                 f"{m.array_id!r} at {m.utc} after {ms[0].array_id!r} at "
                                 f"{ms[0].utc}")
            self._placement(m.array_id)
        for m in ms:
            self._hold(m)
        return self._advance(ms[0].array_id, ms[0].utc)

    def _hold(self, m: Measurement) -> None:
        self.n_measurements += 1
        heapq.heappush(self._held, (m.utc.ns, m.array_id, next(self._seq), m))

    def tick(self, array_id: str, utc: Utc) -> list[FusionStep]:
        """`array_id` has reported up to `utc` without a measurement (e.g. a status
        message of an edge node whose step did not localize)."""
        self._placement(array_id)
        return self._advance(array_id, utc)

    def flush(self) -> list[FusionStep]:
        """End of stream: every held measurement and every remaining scan up to the newest
        step any array reported (not the empty scan after it that the release point
        reaches into)."""
        out: list[FusionStep] = []
        while self._held:
            out.extend(self.tracker.push(heapq.heappop(self._held)[3]))
        out.extend(self.tracker.flush())
        if not self._latest:
            return out
        newest = max(self._latest.values()) + self.step_s / 2
        return [s for s in out if s.utc < newest]

    # -- output --------------------------------------------------------------------------
    def tracks_at(self, utc: Utc) -> list[Track]:
        """Every live fused track predicted to `utc` (site frame)."""
        return self.tracker.tracks_at(utc)

    @property
    def dropped_late(self) -> int:
        """Measurements that arrived after their scan was released (not applied)."""
        return self.tracker.dropped_late

    @property
    def arrays(self) -> tuple[str, ...]:
        """The site's array ids, sorted."""
        return tuple(sorted(self.placements))

    # -- release -------------------------------------------------------------------------
    def _placement(self, array_id: str) -> ArrayPlacement:
        try:
            return self.placements[array_id]
        except KeyError:
            raise ValueError(f"array {array_id!r} is not in this site (arrays: "
                             f"{', '.join(self.arrays)})") from None

    def release_point(self) -> Utc | None:
        """The UTC before which every scan is complete (module docstring), or None before
        any array reported."""
        if not self._latest:
            return None
        newest = max(self._latest.values())
        lagged = newest + (-self.lag_s)
        if len(self._latest) < len(self.placements):
            return lagged
        complete = min(self._latest.values()) + (self.step_s - RELEASE_EPS_S)
        return max(complete, lagged)

    def _advance(self, array_id: str, utc: Utc) -> list[FusionStep]:
        prev = self._latest.get(array_id)
        if prev is None or utc > prev:
            self._latest[array_id] = utc
        r = self.release_point()
        if r is None or (self._released is not None and r <= self._released):
            return []
        self._released = r
        out: list[FusionStep] = []
        while self._held and self._held[0][0] < r.ns:
            out.extend(self.tracker.push(heapq.heappop(self._held)[3]))
        out.extend(self.tracker.tick(r))
        return out
