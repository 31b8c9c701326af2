"""`cuas replay SESSION`: run the closed loop on a session, write tracks.csv, print metrics.

The audio is fed to `gcs_plugin.loop.pipeline.Pipeline` in 20 ms chunks, as the live
runner would, as fast as the CPU allows (L_i is still the measured compute).
Outputs go to `--out` (default SESSION/replay), never over the session's files:

    tracks.csv     one row per step (header TRACKS_HEADER; raw estimate columns are
                   `nan` for a step that was not localized, tracked columns `nan`
                   while there is no track, truth columns empty without truth;
                   columns appended after z_gt: x_cue, y_cue, z_cue = the cue as
                   emitted, the confirmed track predicted with its velocity to the
                   step's t_out, `nan` while no track is confirmed)
    metrics.json   only with --metrics-json PATH (keys METRIC_KEYS then CUE_METRIC_KEYS
                   of sim_harness.eval.metrics)

`--out` must be new or empty; an earlier replay's output (its marker file) or any other
non-empty directory needs `--force`; a session directory is refused even with it
(adapters.output_dir).

`replay_session(...)` is the library form (used by `cuas eval` and the e2e test);
`build_sinks(...)` is the one place where the cue sinks of a replay are made.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

import sim_harness.eval.oracle  # noqa: F401 - registers --policy oracle (needs truth)
from adapters.output_dir import is_session_dir, prepare_output_dir
from adapters.session import META_FILE, Session, read_session
from adapters.types import AudioChunk
from gcs_plugin.acoustic.reflection_ranging import ReflectorSite, site_from_scene, speed_of_sound
from gcs_plugin.acoustic.registry import (
    CLASSICAL_NAMES,
    LOCALIZER_NAMES,
    REFLECTION_LOCALIZER,
    LocalizerSpec,
)
from gcs_plugin.cues.cue_sink import CueSink, LoggingCueSink
from gcs_plugin.cues.mavlink.config import CameraConfig, MavlinkConfig
from gcs_plugin.cues.mavlink.link import NullTransport
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.tracks_csv import cue_positions, write_tracks_csv
from gcs_plugin.loop.pipeline import StepResult, make_pipeline
from gcs_plugin.loop.policies import PolicyContext
from gcs_plugin.loop.policy import STEP_RATE_HZ
from gcs_plugin.types import TrackStatus
from sim_harness.eval.drone_truth import single_target_truth
from sim_harness.eval.metrics import (
    CueMetrics,
    Metrics,
    compute_cue_metrics,
    compute_metrics,
    format_table,
)

# TRACKS_HEADER and the writer live in gcs_plugin.cues.tracks_csv (`cuas run --tracks-csv`
# writes the same file); their columns keep their order, new ones are only appended.
CHUNK_S = 0.02


@dataclass(frozen=True)
class ReplayResult:
    """What a replay produced.

    Attributes:
        out_dir: where the files went. tracks_csv: the tracks file.
        steps: every StepResult, in order (K of them).
        truth: (K, 3) truth at t_k, or None without truth. present: (K,) bool or None.
        metrics: Table I over the steps, or None without truth.
        cue_metrics: E_track, E_cue, detect, false_cue_s of the confirmed track, or None
            without truth. truth_out: (K, 3) truth at each step's t_out, or None.
        present_out: (K,) bool, drone present at t_out, or None.
    """

    out_dir: Path
    tracks_csv: Path
    steps: list[StepResult]
    truth: np.ndarray | None
    present: np.ndarray | None
    metrics: Metrics | None
    cue_metrics: CueMetrics | None = None
    truth_out: np.ndarray | None = None
    present_out: np.ndarray | None = None

    @property
    def confirmed(self) -> np.ndarray:
        """(K,) bool: the step's track is confirmed (what the cue sinks send)."""
        return confirmed_mask(self.steps)

    @property
    def cues(self) -> np.ndarray:
        """(K, 3) emitted cue positions (NaN where no confirmed track), see cue_positions."""
        return cue_positions(self.steps)

    @property
    def estimates(self) -> np.ndarray:
        """(K, 3) raw estimates (NaN where not localized)."""
        return np.array([s.estimate.p for s in self.steps]).reshape(-1, 3)

    def first_confirmed_t(self) -> float | None:
        """t_k of the first confirmed step, or None."""
        for s in self.steps:
            if s.track.status == TrackStatus.CONFIRMED:
                return s.t_k
        return None


def build_sinks(out_dir: Path, session: Session, mavlink: MavlinkConfig | None = None,
                cameras: Sequence[CameraConfig] = ()) -> list[CueSink]:
    """The cue sinks of a replay (the one place they are made): a LoggingCueSink and the
    MAVLink cues written to out_dir/cues.tlog (nothing sent on the network), told whether
    the session is simulated (`on_stream`), as a live runner tells them from the mic
    node's `info` reply. `mavlink`/`cameras`: a site's [mavlink] table (ids, rates,
    interceptor; its url is not used) and cameras, so that a replay sends what `cuas run`
    with that site.toml sends (default: MavlinkConfig() and no camera)."""
    mav = MavlinkCueSink(mavlink or MavlinkConfig(), session.site, cameras=cameras,
                         tlog_path=out_dir / "cues.tlog", transport=NullTransport())
    sinks: list[CueSink] = [LoggingCueSink(), mav]
    for s in sinks:
        s.on_stream(session.geometry.array_id, session.simulated)
    return sinks


def confirmed_mask(steps: list[StepResult]) -> np.ndarray:
    """(K,) bool: which steps have a CONFIRMED track."""
    return np.array([s.track.status == TrackStatus.CONFIRMED for s in steps], dtype=bool)


def default_out_dir(session_dir: Path) -> Path:
    """Where `cuas replay SESSION` writes without --out: SESSION/replay."""
    return Path(session_dir) / "replay"


def replay_session(session_dir: str | Path, policy_spec: str = "fixed:1.0", alpha: float = 1.0,
                   localizer_name: str = "classical", out_dir: str | Path | None = None,
                   sinks: list[CueSink] | None = None, model_path: str | Path | None = None,
                   calibration_path: str | Path | None = None, progress: bool = False,
                   chunk_s: float = CHUNK_S, window_anchor: str = "centre",
                   reflector: ReflectorSite | None = None,
                   allow_short: bool = False, sources: str = "single") -> ReplayResult:
    """Run the loop over a session and write tracks.csv.

    Args:
        session_dir: the session directory.
        policy_spec: `--policy` spec (e.g. "fixed:1.0"). alpha: alpha of a fixed policy.
        localizer_name: one of LOCALIZER_NAMES: "classical" (never the reflection),
            "classical+refl" (REFLECTION_LOCALIZER: range from the ground reflection too,
            the plane and air temperature of the session's meta.toml unless `reflector`
            overrides them; ValueError when there is neither) or "onnx".
            model_path: ONNX model (onnx only).
        calibration_path: classical calibration JSON (default models/artifacts/classical.json).
        out_dir: output directory (default SESSION/replay; must not be SESSION itself).
        sinks: cue sinks (default `build_sinks(out_dir, session)`); closed at the end.
        progress: tqdm bar on stderr. chunk_s: chunk length fed to the pipeline, s.
        window_anchor: "centre" (default) or "causal" windows (gcs_plugin.loop.pipeline).
        reflector: classical+refl only: the reflecting plane and speed of sound to use
            instead of the session's (gcs_plugin.acoustic.reflection_ranging); None: the session's.
        allow_short: replay an audio.wav shorter than meta.toml says (a recording cut
            short) with a warning giving its real length, instead of the SessionError.
        sources: "single" (default) or "multi": the pipeline's multi-source front-end
            (make_pipeline's `sources`; the further bearings in StepResult.sources).

    Raises:
        ValueError: an unknown localizer name, out_dir is the session directory or another
            session directory,
            classical+refl on a session that records no reflecting plane (and no
            `reflector`), or a `reflector` with classical or onnx. SessionError: bad
            session.
    """
    sdir = Path(session_dir)
    LocalizerSpec.check_choice(localizer_name, reflector)  # before reading the session
    session = read_session(sdir, allow_short=allow_short)
    spec = LocalizerSpec.parse(
        localizer_name, calibration_path if localizer_name in CLASSICAL_NAMES else model_path,
        reflector=reflector,
        site_reflector=session_reflector(session, sdir)
        if localizer_name == REFLECTION_LOCALIZER and reflector is None else None)
    out = default_out_dir(sdir) if out_dir is None else Path(out_dir)
    if out.resolve() == sdir.resolve():
        raise ValueError(f"--out {out} is the session directory; outputs go beside it")
    if is_session_dir(out):
        raise ValueError(f"--out {out} is a session directory (holds meta.toml or audio.wav); "
                       "replay outputs never go into one")
    out.mkdir(parents=True, exist_ok=True)
    geom = session.geometry
    pipe = make_pipeline(geom, spec, policy_spec, full_scale_pa=session.full_scale_pa,
                         policy_context=PolicyContext(alpha=alpha, truth=session.truth,
                                                      session=session),
                         step_rate_hz=STEP_RATE_HZ, window_anchor=window_anchor,
                         sources=sources)
    sink_list = build_sinks(out, session) if sinks is None else sinks
    steps: list[StepResult] = []

    def deliver(new: list[StepResult]) -> None:
        for s in new:
            for sink in sink_list:
                sink.on_track(geom.array_id, s.track, s.utc_out)
                sink.tick(s.utc_out)
        steps.extend(new)

    utc0_ns = session.utc0.ns

    n = int(round(chunk_s * geom.fs))
    total = session.audio.shape[1]
    try:
        for seq, a in enumerate(tqdm(range(0, total, n), desc=f"replay {sdir.name}",
                                     unit="chunk", disable=not progress, file=sys.stderr)):
            chunk = AudioChunk(array_id=geom.array_id, seq=seq & 0xFFFFFFFF, first_sample=a,
                               capture_time_ns=utc0_ns + a * 1_000_000_000 // geom.fs,
                               fs=geom.fs,
                               data=session.audio[:, a:a + n])
            deliver(pipe.push(chunk))
        deliver(pipe.flush())
    finally:
        for sink in sink_list:
            sink.close()
    truth = present = truth_out = present_out = None
    metrics = None
    cue_metrics = None
    if session.truth is not None and steps:
        tk = np.array([s.t_k for s in steps])
        est = np.array([s.estimate.p for s in steps]).reshape(-1, 3)
        # several drones: the one nearest the estimate (sim_harness.eval.drone_truth)
        truth, present = single_target_truth(session.truth, tk, est)
        metrics = compute_metrics(est, truth, np.array([s.estimate.W for s in steps]),
                                  np.array([s.estimate.L_i for s in steps]), present,
                                  window_anchor=window_anchor)
        t_out = np.array([s.estimate.t_out for s in steps])
        truth_out, present_out = single_target_truth(session.truth, t_out,
                                                     cue_positions(steps))
        cue_metrics = compute_cue_metrics(
            np.array([s.track.x[:3] for s in steps], dtype=np.float64).reshape(-1, 3),
            cue_positions(steps), confirmed_mask(steps), truth, present, truth_out,
            present_out, step_s=1.0 / STEP_RATE_HZ)
    tracks = write_tracks_csv(out / "tracks.csv", steps, truth)
    return ReplayResult(out_dir=out, tracks_csv=tracks, steps=steps, truth=truth,
                        present=present, metrics=metrics, cue_metrics=cue_metrics,
                        truth_out=truth_out, present_out=present_out)


def session_reflector(session: Session, session_dir: Path) -> ReflectorSite:
    """The reflecting plane and speed of sound the session's meta.toml records.

    Raises:
        ValueError: it records none (the one line names meta.toml and the way out).
    """
    site = site_from_scene(session.scene)
    if site is None:
        raise ValueError(f"{session_dir / META_FILE}: records no reflecting plane, which "
                       f"{REFLECTION_LOCALIZER} needs (give --reflector-z Z --air-temp DEGC, "
                       "or use --localizer classical)")
    return site


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", type=Path, help="session directory")
    parser.add_argument("--policy", default="fixed:1.0",
                        help="window policy: fixed:W (s), or a registered name (default fixed:1.0)")
    parser.add_argument("--alpha", type=float, default=1.0, help="alpha of a fixed policy")
    parser.add_argument("--localizer", choices=LOCALIZER_NAMES, default="classical",
                        help="classical: range from the level, never the reflection; "
                             "classical+refl: range from the ground reflection too (the plane "
                             "and air temperature of the session's meta.toml, or "
                             "--reflector-z/--air-temp); onnx: the learned model "
                             "(default %(default)s)")
    parser.add_argument("--model", type=Path, default=None, help="ONNX localizer model path")
    parser.add_argument("--calibration", type=Path, default=None,
                        help="classical calibration JSON (default models/artifacts/classical.json)")
    parser.add_argument("--reflector-z", type=float, default=None, metavar="Z",
                        help="classical+refl: height of the reflecting plane in the array "
                             "frame, m (e.g. -1.5 for an array 1.5 m above the roof), instead "
                             "of the session's; needs --air-temp")
    parser.add_argument("--air-temp", type=float, default=None, metavar="DEGC",
                        help="classical+refl: air temperature at the site, degC (speed of "
                             "sound), instead of the session's")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default SESSION/replay); must be new, empty "
                             "or, with --force, an earlier output; never a session directory")
    parser.add_argument("--force", action="store_true",
                        help="overwrite the tracks.csv/cues.tlog of an earlier replay in --out "
                             "(or write into another non-empty directory)")
    parser.add_argument("--metrics-json", type=Path, default=None,
                        help="also write the metrics as JSON here")
    parser.add_argument("--allow-short", action="store_true",
                        help="replay an audio.wav shorter than meta.toml says (e.g. a "
                             "recording killed mid-write) with a warning giving its real "
                             "length, instead of the error naming both lengths")


def run(args: argparse.Namespace) -> int:
    if not Path(args.session).is_dir():
        raise FileNotFoundError(f"session directory {args.session} does not exist")
    reflector: ReflectorSite | None = None
    if (args.reflector_z is None) != (args.air_temp is None):
        raise ValueError("--reflector-z and --air-temp go together")
    if args.reflector_z is not None:
        try:
            reflector = ReflectorSite(args.reflector_z, speed_of_sound(args.air_temp))
        except ValueError as exc:
            raise ValueError(f"--reflector-z {args.reflector_z} --air-temp {args.air_temp}: "
                           f"{exc}") from exc
    LocalizerSpec.check_choice(args.localizer, reflector)  # before --out is touched
    prepare_output_dir(default_out_dir(args.session) if args.out is None else args.out,
                       "replay", args.force)
    res = replay_session(args.session, policy_spec=args.policy, alpha=args.alpha,
                         localizer_name=args.localizer, out_dir=args.out, model_path=args.model,
                         calibration_path=args.calibration, progress=True,
                         reflector=reflector, allow_short=args.allow_short,
                         sources=getattr(args, "sources", "single"))
    print(f"wrote {res.tracks_csv} ({len(res.steps)} steps)")
    if res.metrics is None:
        print("session has no truth: metrics not computed")
        if args.metrics_json is not None:
            raise ValueError(f"--metrics-json {args.metrics_json}: session has no truth")
        return 0
    name = Path(args.session).name
    print(format_table({name: res.metrics},
                       None if res.cue_metrics is None else {name: res.cue_metrics}))
    if args.metrics_json is not None:
        Path(args.metrics_json).parent.mkdir(parents=True, exist_ok=True)
        doc = res.metrics.as_dict() | (res.cue_metrics.as_dict() if res.cue_metrics else {})
        Path(args.metrics_json).write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.metrics_json}")
    return 0
