"""`cuas replay SITE_SESSION`: every array's loop, then the site fusion, on a site session.

Each array of the site session (SITE/arrays/<id>, a complete single-array session) is
replayed by `sim_harness.eval.replay.replay_session`, the single-array path, unchanged
(its tracks.csv to OUT/arrays/<id>/). The arrays' steps are then fed to
`gcs_plugin.loop.site_fusion.SiteFusion` in the order a live fusion node would receive
them: by each step's output time utc_out (t_k + W/2 + L_i in UTC), ties by utc_k and array id
(`fuse_arrays`). Every released scan is one row of the fused outputs, on the site clock
(t = s since the site's utc_start):

    OUT/tracks.csv       the fused track, site frame, the single-array header (TRACKS_HEADER):
                         t_k the scan's centre, W and alpha the mean of the scan's
                         measurements, Q/D/C_clo their mean cues, x_hat..z_hat the fused
                         estimate (the primary track's position when it took a measurement
                         in the scan, else nan), x..vz the primary track, t_out the
                         release time (the output time of the array step that completed the
                         scan), L_i = t_out - t_k - W/2 (compute plus the wait for the last
                         array), x_gt.. the site truth. The primary track of a scan: the
                         confirmed one, else coasting, else tentative (ties: the one
                         updated in the scan, then the lowest id).
    OUT/arrays/<id>/     each array's replay (tracks.csv in its frame)
    OUT/cues.tlog        the MAVLink cues of every fused track (none of the arrays' own),
                         driven at the release times on the site's UTC
    --metrics-json PATH  the fused metrics (METRIC_KEYS, CUE_METRIC_KEYS against the site
                         truth), NEES_mean and NEES_in95 of the confirmed primary track
                         (3-dof position NEES; ideal 3 and 0.95), confirmed_tracks (distinct
                         track ids ever confirmed), "arrays": {id: that array's own
                         metrics against its own truth}, and with several drones "mot":
                         every confirmed fused track against every drone
                         (sim_harness.eval.mot_eval; the single-target metrics then score
                         each scan against the drone nearest its track,
                         sim_harness.eval.drone_truth)

`--arrays a,b` replays and fuses only those arrays (`--arrays a`: one array, the fusion's
single-array behaviour).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from adapters.clock import Utc
from adapters.output_dir import prepare_output_dir
from adapters.placement import ArrayPlacement
from adapters.site_session import (
    SiteSession,
    is_site_session,
    read_site_session,
    site_array_dir,
)
from gcs_plugin.acoustic.uncertainty import UncertaintyModel, load_uncertainty
from gcs_plugin.cues.cue_sink import CueSink, LoggingCueSink
from gcs_plugin.cues.mavlink.config import MavlinkConfig
from gcs_plugin.cues.mavlink.link import NullTransport
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.tracks_csv import cue_positions, write_tracks_csv
from gcs_plugin.loop.fusion import FusionStep
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.loop.policy import STEP_RATE_HZ
from gcs_plugin.loop.site_fusion import DEFAULT_FUSION, FusionOptions, SiteFusion
from gcs_plugin.types import Action, Estimate, Measurement, ProbeCues, Track, TrackStatus
from sim_harness.eval import replay as single_replay
from sim_harness.eval.drone_truth import single_target_truth
from sim_harness.eval.metrics import (
    CueMetrics,
    Metrics,
    compute_cue_metrics,
    compute_metrics,
    format_table,
)
from sim_harness.eval.mot_eval import mot_of_scans
from sim_harness.eval.replay import confirmed_mask, replay_session

NEES_P = 0.95
"""The probability of the per-step NEES band reported (chi-square, 3 dof)."""
FUSED_STREAM = "fused"
"""The stream id the cue sinks see for fused tracks."""
_STATUS_RANK = {TrackStatus.CONFIRMED: 0, TrackStatus.COASTING: 1, TrackStatus.TENTATIVE: 2}



@dataclass
class FusedScan:
    """One released scan and what the replay knows about it.

    Attributes:
        scan: the tracker's FusionStep. released_by: the array step whose arrival released
            it (its utc_out is the scan's output time), or None (released by flush).
        measurements: the scan's measurements (arrays that localized).
    """

    scan: FusionStep
    released_by: StepResult | None
    measurements: list[Measurement] = field(default_factory=list)


def arrival_order(steps: Mapping[str, Sequence[StepResult]]) -> list[tuple[str, StepResult]]:
    """Every (array id, step) in the order a fusion node receives them: utc_out, then
    utc_k, then array id."""
    allsteps = [(aid, s) for aid, ss in steps.items() for s in ss]
    return sorted(allsteps, key=lambda x: (x[1].utc_out.ns, x[1].utc_k.ns, x[0]))


def fuse_arrays(steps: Mapping[str, Sequence[StepResult]],
                placements: Mapping[str, ArrayPlacement], uncertainty: UncertaintyModel,
                epoch: Utc, options: FusionOptions = DEFAULT_FUSION) -> list[FusedScan]:
    """Feed every array's steps to one SiteFusion in arrival order; every scan, in order.

    Args:
        steps: array id -> its steps (each array's in its own order).
        placements: array id -> placement (at least the arrays of `steps`).
        uncertainty: the localizer's error model.
        epoch: UTC of t = 0 (the site's utc_start).
    """
    fusion = SiteFusion.from_options({a: placements[a] for a in steps}, uncertainty, options,
                                     epoch=epoch)
    out: list[FusedScan] = []
    meas: list[Measurement] = []
    for aid, s in arrival_order(steps):
        released = fusion.push_step(aid, s)
        if fusion.last_measurement is not None:
            meas.append(fusion.last_measurement)
        out += [FusedScan(r, s) for r in released]
    out += [FusedScan(r, None) for r in fusion.flush()]
    if out:
        grid0, dt = out[0].scan.utc, fusion.tracker.dt
        by_scan: dict[int, list[Measurement]] = {}
        for m in meas:
            by_scan.setdefault(int(math.floor(m.utc.seconds_since(grid0) / dt + 0.5)),
                               []).append(m)
        for fs in out:
            n = int(round(fs.scan.utc.seconds_since(grid0) / dt))
            fs.measurements = by_scan.get(n, [])
    return out


def primary_track(scan: FusionStep) -> Track | None:
    """The scan's primary track (module docstring), or None without a live one."""
    live = [t for t in scan.tracks if t.status in _STATUS_RANK]
    if not live:
        return None
    return min(live, key=lambda t: (_STATUS_RANK[t.status], t.track_id not in scan.updated,
                                    t.track_id))


def fused_steps(scans: Sequence[FusedScan], epoch: Utc) -> list[StepResult]:
    """One StepResult per scan (the rows of the fused tracks.csv, module docstring)."""
    out = []
    nan3 = np.full(3, np.nan)
    for fs in scans:
        sc, ms = fs.scan, fs.measurements
        tr = primary_track(sc)
        W = float(np.mean([m.W for m in ms])) if ms else 0.0
        alpha = float(np.mean([m.alpha for m in ms])) if ms else float("nan")
        utc_out = fs.released_by.utc_out if fs.released_by is not None else sc.utc + W / 2
        t_out = utc_out.seconds_since(epoch)
        p = tr.x[:3].copy() if tr is not None and tr.track_id in sc.updated else nan3
        if tr is None:
            tr = Track(track_id=0, t=sc.t, x=np.full(6, np.nan), P=np.full((6, 6), np.nan),
                       xi=float("nan"), xi_bar=0.0, status=TrackStatus.NONE, utc=sc.utc)
        Q, D, C = ([float(np.mean([getattr(m.cues, k) for m in ms])) for k in ("Q", "D", "C_clo")]
                   if ms else [float("nan")] * 3)
        cues = ProbeCues(Q=Q, D=D, C_clo=C, tau=np.zeros(0), q=np.zeros(0))
        est = Estimate(t_k=sc.t, W=W, alpha=alpha, p=p, t_out=t_out,
                       L_i=t_out - sc.t - W / 2)
        out.append(StepResult(t_k=sc.t, cues=cues, state=None,  # type: ignore[arg-type]
                              action=Action(W=W, alpha=alpha), estimate=est, track=tr,
                              localized=bool(np.all(np.isfinite(p))), gap=False,
                              utc_k=sc.utc, utc_out=utc_out))
    return out


def nees(steps: Sequence[StepResult], truth: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(K,) position NEES (p - truth)^T P_pos^-1 (p - truth) of each confirmed step's track
    (NaN where not confirmed or no drone)."""
    out = np.full(len(steps), np.nan)
    for k, s in enumerate(steps):
        if s.track.status != TrackStatus.CONFIRMED or not present[k]:
            continue
        e = s.track.x[:3] - truth[k]
        P = s.track.P[:3, :3]
        if np.all(np.isfinite(e)) and np.all(np.isfinite(P)):
            out[k] = float(e @ np.linalg.solve(P, e))
    return out


def nees_summary(values: np.ndarray) -> dict[str, float]:
    """NEES_mean and NEES_in95 (fraction within the 3-dof two-sided 95 % band)."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"NEES_mean": float("nan"), "NEES_in95": float("nan")}
    lo, hi = chi2.ppf((1 - NEES_P) / 2, 3), chi2.ppf(1 - (1 - NEES_P) / 2, 3)
    return {"NEES_mean": float(v.mean()), "NEES_in95": float(np.mean((v >= lo) & (v <= hi)))}


def confirmed_track_ids(scans: Sequence[FusedScan]) -> set[int]:
    """Every track id that was confirmed in some scan."""
    return {t.track_id for fs in scans for t in fs.scan.tracks
            if t.status == TrackStatus.CONFIRMED}


@dataclass(frozen=True)
class SiteReplayResult:
    """What a site replay produced.

    Attributes:
        out_dir: where the files went. tracks_csv: the fused tracks file.
        scans: every released scan. steps: their fused rows.
        metrics, cue_metrics: fused, against the site truth (None without truth).
        extra: NEES_mean, NEES_in95, confirmed_tracks.
        arrays: id -> that array's ReplayResult.
    """

    out_dir: Path
    tracks_csv: Path
    scans: list[FusedScan]
    steps: list[StepResult]
    metrics: Metrics | None
    cue_metrics: CueMetrics | None
    extra: dict[str, float]
    arrays: dict[str, Any]
    mot: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        """The metrics JSON (module docstring)."""
        doc: dict[str, Any] = {}
        if self.metrics is not None:
            doc |= self.metrics.as_dict()
        if self.cue_metrics is not None:
            doc |= self.cue_metrics.as_dict()
        doc |= self.extra
        doc["arrays"] = {a: (r.metrics.as_dict() if r.metrics else {})
                         | (r.cue_metrics.as_dict() if r.cue_metrics else {})
                         for a, r in self.arrays.items()}
        if self.mot is not None:
            doc["mot"] = self.mot
        return doc


def score_fused(steps: Sequence[StepResult], site: SiteSession
                ) -> tuple[Metrics | None, CueMetrics | None, np.ndarray | None, dict[str, float]]:
    """(metrics, cue metrics, truth (K, 3) at t_k, NEES summary) of fused rows vs the site
    truth; Nones (and NaN NEES) without truth or rows."""
    if site.truth is None or not steps:
        return None, None, None, nees_summary(np.zeros(0))
    tk = np.array([s.t_k for s in steps])
    est = np.array([s.estimate.p for s in steps]).reshape(-1, 3)
    track = np.array([s.track.x[:3] for s in steps]).reshape(-1, 3)
    truth, present = single_target_truth(site.truth, tk, np.where(np.isfinite(track), track,
                                                                  est))
    metrics = compute_metrics(est, truth, np.array([s.estimate.W for s in steps]),
                              np.array([s.estimate.L_i for s in steps]), present)
    t_out = np.array([s.estimate.t_out for s in steps])
    truth_out, present_out = single_target_truth(site.truth, t_out, cue_positions(list(steps)))
    cue = compute_cue_metrics(track, cue_positions(list(steps)), confirmed_mask(list(steps)),
                              truth,
                              present, truth_out, present_out, step_s=1.0 / STEP_RATE_HZ)
    return metrics, cue, truth, nees_summary(nees(steps, truth, present))


def fused_sinks(out_dir: Path, site: SiteSession,
                mavlink: MavlinkConfig | None = None) -> list[CueSink]:
    """The cue sinks of a site replay: what `build_sinks` makes for one array (a
    LoggingCueSink and MAVLink cues to out_dir/cues.tlog, nothing on the network), on the
    site's own geodetic origin, for the one fused stream."""
    mav = MavlinkCueSink(mavlink or MavlinkConfig(), site.site, tlog_path=out_dir / "cues.tlog",
                         transport=NullTransport())
    sinks: list[CueSink] = [LoggingCueSink(), mav]
    for s in sinks:
        s.on_stream(FUSED_STREAM, True)
    return sinks


def drive_sinks(sinks: Sequence[CueSink], scans: Sequence[FusedScan],
                steps: Sequence[StepResult]) -> None:
    """Every fused track of every scan to every sink, at the scan's release time."""
    for fs, st in zip(scans, steps, strict=True):
        for tr in fs.scan.tracks:
            for sink in sinks:
                sink.on_track(FUSED_STREAM, tr, st.utc_out)
        for sink in sinks:
            sink.tick(st.utc_out)


def replay_site(site_dir: str | Path, policy_spec: str = "fixed:0.23",
                localizer_name: str = "classical", arrays: Sequence[str] | None = None,
                out_dir: str | Path | None = None, alpha: float = 1.0,
                model_path: str | Path | None = None, progress: bool = False,
                options: FusionOptions = DEFAULT_FUSION,
                sinks: list[CueSink] | None = None, sources: str = "single"
                ) -> SiteReplayResult:
    """Replay every array (or `arrays`) of a site session and fuse them (module docstring).

    Args:
        site_dir: the site session. policy_spec, alpha, localizer_name, model_path: as
            replay_session (one choice for every array). arrays: which arrays (default all).
        out_dir: output directory (default SITE/replay). options: the fusion's.
        sinks: the fused cue sinks (default `fused_sinks`); closed at the end.
        sources: every array's front-end, "single" or "multi" (replay_session's; the
            further bearings go to the fusion too).

    Raises:
        ValueError: an array id the site does not have. SessionError: bad site session.
    """
    sdir = Path(site_dir)
    site = read_site_session(sdir, load_audio=False)
    ids = tuple(site.array_ids) if arrays is None else tuple(arrays)
    unknown = [a for a in ids if a not in site.array_ids]
    if unknown or not ids:
        raise ValueError(f"--arrays {','.join(ids)}: the site has arrays "
                         f"{', '.join(site.array_ids)}")
    out = sdir / "replay" if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    per: dict[str, Any] = {}
    for a in ids:
        per[a] = replay_session(site_array_dir(sdir, a), policy_spec=policy_spec, alpha=alpha,
                                localizer_name=localizer_name, out_dir=out / "arrays" / a,
                                sinks=[], model_path=model_path, progress=progress,
                                sources=sources)
    epoch = site.utc_start
    scans = fuse_arrays({a: r.steps for a, r in per.items()},
                        {a: site.placement(a) for a in ids}, load_uncertainty(localizer_name),
                        epoch, options)
    steps = fused_steps(scans, epoch)
    sink_list = fused_sinks(out, site) if sinks is None else sinks
    try:
        drive_sinks(sink_list, scans, steps)
    finally:
        for s in sink_list:
            s.close()
    metrics, cue, truth, extra = score_fused(steps, site)
    extra = extra | {"confirmed_tracks": len(confirmed_track_ids(scans))}
    tracks = write_tracks_csv(out / "tracks.csv", steps, truth)
    mot = (mot_of_scans(scans, site.truth)[0].as_dict()
           if site.truth is not None and len(site.truth.drones) > 1 else None)
    return SiteReplayResult(out_dir=out, tracks_csv=tracks, scans=scans, steps=steps,
                            metrics=metrics, cue_metrics=cue, extra=extra, arrays=per,
                            mot=mot)


def run_site(args: argparse.Namespace) -> int:
    """`cuas replay SITE_SESSION ...` (the replay command's arguments, plus --arrays)."""
    if args.reflector_z is not None or args.air_temp is not None:
        raise ValueError("--reflector-z/--air-temp: a site replay uses each array's own "
                         "session plane")
    if args.calibration is not None:
        raise ValueError("--calibration: a site replay uses the shipped classical calibration")
    arrays = None if not args.arrays else [a for a in args.arrays.split(",") if a]
    out = Path(args.session) / "replay" if args.out is None else Path(args.out)
    prepare_output_dir(out, "replay", args.force)
    res = replay_site(args.session, policy_spec=args.policy, localizer_name=args.localizer,
                      arrays=arrays, out_dir=out, alpha=args.alpha, model_path=args.model,
                      progress=True, sources=args.sources)
    print(f"wrote {res.tracks_csv} ({len(res.steps)} fused scans from "
          f"{', '.join(res.arrays)})")
    if res.metrics is None:
        print("site session has no truth: metrics not computed")
        return 0
    rows = {"fused": res.metrics} | {f"array {a}": r.metrics for a, r in res.arrays.items()
                                     if r.metrics is not None}
    cues = {"fused": res.cue_metrics} | {f"array {a}": r.cue_metrics
                                         for a, r in res.arrays.items() if r.cue_metrics}
    print(format_table(rows, cues))  # type: ignore[arg-type]
    print(f"NEES {res.extra['NEES_mean']:.2f} (in 95 % band {res.extra['NEES_in95']:.2f}), "
          f"confirmed tracks {res.extra['confirmed_tracks']}")
    if res.mot is not None:
        m = res.mot
        print(f"every confirmed track vs every drone: GOSPA {m['gospa_mean']} m (c = 5 m), "
              f"E per drone {m['E']} m, detect {m['detect']}, ghost tracks "
              f"{m['false_tracks']}, id switches {m['id_switches']}")
    if args.metrics_json is not None:
        Path(args.metrics_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.metrics_json).write_text(json.dumps(res.as_dict(), indent=2) + "\n")
        print(f"wrote {args.metrics_json}")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`cuas replay`'s arguments: the single-array replay's, plus --arrays."""
    single_replay.add_arguments(parser)
    parser.add_argument("--arrays", default=None, metavar="A,B",
                        help="a site session only: replay and fuse only these arrays "
                             "(default all)")
    parser.add_argument("--sources", default="single", choices=("single", "multi"),
                        help="single: the localizer's one bearing per step (default); "
                             "multi: also the multi-source front-end's further bearings "
                             "(several drones; on a site they go to the fusion)")


def run(args: argparse.Namespace) -> int:
    """`cuas replay PATH`: a site session through `run_site`, any other through the
    single-array replay (sim_harness.eval.replay.run)."""
    if Path(args.session).is_dir() and is_site_session(args.session):
        return run_site(args)
    if args.arrays:
        raise ValueError(f"--arrays {args.arrays}: {args.session} is a single-array session, "
                         "not a site session")
    return single_replay.run(args)
