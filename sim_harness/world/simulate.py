"""`simulate_session`: one simulated session from a `SimConfig`.

Steps: trajectory -> rotor speed from thrust -> source signal (sources.py) ->
propagation over the direct and reflected paths (acoustics.py) -> scene noise
and microphone mismatch (scenes.py) -> digital full scale -> `Session` with
truth at 10 Hz. Every random draw comes from a stream of `numpy.random.SeedSequence([seed, k])`
with a fixed k per part, so the same config gives the same bytes.

Session time t (s) runs from 0 at the first sample; the trajectory is read at
flight time start_s + t. truth.csv holds the source position at time t (not
retarded) and present = 1 while the drone is emitting.

An array of a site (sim_harness.world.site_sim) is simulated with `placement`: the
trajectory, the machinery and the scene's ground plane are then in the SITE frame and are
moved into the array's frame by its `adapters.placement.ArrayPlacement` (the ground plane's
height, `ground_z_m`, is the site's minus the array's up_m), and `array_index` gives the
array its own ambient, wind and microphone draws while the drone's and the machinery's
signals (seed streams "source", "machinery") stay those of `cfg.seed`: every array hears the
same drone. Without `placement` the session is the array at the origin of its own frame,
as before, byte for byte.

Several drones: `SimConfig.extra_drones` (`DroneSpec`, one per drone after the first, whose
profile, flight and start are the config's own fields) are each synthesised, propagated and
summed into the same audio; drone i >= 1 draws its source from its own stream
(SeedSequence([seed, 1, 2000 + i])), its synthetic flight from seed + 1000 i, and shares the
config's range_scale and placement. truth.csv then holds one row per drone per 10 Hz time
with a `drone` column (adapters.session.Truth.drone); meta.toml [scene] gains a `drones`
list (profile, trajectory, start_s, rotate_deg, source level, ...; drone 0 first). With
`duration_s` None the session runs to the end of the first flight to end. A config without
extra drones is the one-drone session, byte for byte.

Glossary: M microphones, N samples, K truth rows, Tc control-rate samples.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from types import MappingProxyType
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d
from tqdm import tqdm

from adapters.arrays import get_array
from adapters.clock import DEFAULT_SESSION_UTC_START
from adapters.placement import ArrayPlacement
from adapters.session import SAMPLE_FORMATS, Session, Truth
from adapters.types import ArrayGeometry
from sim_harness.world.acoustics import PathSpec, propagate, speed_of_sound
from sim_harness.world.scenes import (
    Scene,
    apply_mic_mismatch,
    db_to_pa,
    diffuse_noise,
    get_scene,
    machinery_signal,
    wind_noise,
)
from sim_harness.world.sources import (
    CTRL_FS,
    DroneProfile,
    get_profile,
    rotor_speed_factor,
    synthesize_source,
)
from sim_harness.world.trajectories import Trajectory, load_trajectory

SIM_VERSION = "sim-1"
TRUTH_RATE_HZ = 10.0
BLOCK = 48000
PRE_ROLL_S = 1.0  # s of source synthesised before session time 0 (max delay 343 m)
_STREAMS = {"source": 1, "ambient": 2, "wind": 3, "mics": 4, "machinery": 5}


def _tool_version() -> str:
    try:
        return metadata.version("cuas")
    except metadata.PackageNotFoundError:
        return "0+unknown"


@dataclass(frozen=True)
class DroneSpec:
    """One more drone of a session of several (`SimConfig.extra_drones`).

    Attributes:
        drone: drone profile (`mavic2`, `mavic3`, `phantom4`, `avata`, `m300`).
        trajectory: `mmaud:NAME`, `csv:PATH` or `synthetic:KIND` (not `none`).
        start_s: flight time at session time 0, s.
        level_db: hover source level at 1 m, dB SPL (the profile's per-session jitter
            still applies); None = the profile's.
        rotate_deg: rotate its flight counter-clockwise about the array's z axis, deg.
        absent: (start, end) session-time intervals in which it is silent, s.
        drone_overrides: DroneProfile fields to replace.
    """

    drone: str
    trajectory: str
    start_s: float = 0.0
    level_db: float | None = None
    rotate_deg: float = 0.0
    absent: tuple[tuple[float, float], ...] = ()
    drone_overrides: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "drone_overrides", MappingProxyType(dict(self.drone_overrides)))
        object.__setattr__(self, "absent", tuple((float(a), float(b)) for a, b in self.absent))
        if self.trajectory == "none":
            raise ValueError(f"drone {self.drone!r}: trajectory 'none' is for a session "
                             "without a drone, not for one of several drones")
        if self.start_s < 0:
            raise ValueError(f"drone {self.drone!r}: start must be >= 0 s, got {self.start_s}")
        if self.level_db is not None and not 0.0 < self.level_db < 140.0:
            raise ValueError(f"drone {self.drone!r}: level_db {self.level_db} is not a source "
                             "level in dB SPL at 1 m (0-140)")
        for a, b in self.absent:
            if not b > a:
                raise ValueError(f"absent interval ({a}, {b}) must have end > start")

    def resolved_drone(self) -> DroneProfile:
        """The drone profile with `drone_overrides` and `level_db` applied."""
        over = dict(self.drone_overrides)
        if self.level_db is not None:
            over["source_level_db"] = float(self.level_db)
        return _replace(get_profile(self.drone), over, "drone")

    def to_dict(self) -> dict[str, Any]:
        """Its fields as plain values (None left out), for names and meta.toml."""
        out: dict[str, Any] = {"drone": self.drone, "trajectory": self.trajectory,
                               "start_s": float(self.start_s),
                               "rotate_deg": float(self.rotate_deg),
                               "absent": [list(a) for a in self.absent],
                               "drone_overrides": dict(self.drone_overrides)}
        if self.level_db is not None:
            out["level_db"] = float(self.level_db)
        return out


@dataclass(frozen=True)
class SimConfig:
    """Everything that makes one simulated session.

    Attributes:
        scene: scene preset (`anechoic`, `rooftop`, `carpark`).
        array: array preset (`mmaud-rig`, `compact-4`, `distributed-4`).
        drone: drone profile (`mavic2`, `mavic3`, `phantom4`, `avata`, `m300`).
        trajectory: `mmaud:NAME`, `csv:PATH`, `synthetic:KIND` or `none`.
        start_s: flight time of the session's first sample, s.
        duration_s: session length, s; None = to the end of the flight (60 s for
            synthetic and none).
        seed: seed of every random draw.
        fs: sample rate, Hz.
        sample_format: how audio.wav stores samples (`int16`, `float32`, `int32`).
        range_scale: scale the trajectory's positions about the array origin.
        rotate_deg: rotate the trajectory counter-clockwise about the array's z axis, deg
            (after scaling); used for training augmentation.
        absent: (start, end) session-time intervals in which the drone is silent
            (present = 0 in truth.csv on the closed interval), s.
        scene_overrides: Scene fields to replace (e.g. {"reflection_coeff": 0.9}).
        drone_overrides: DroneProfile fields to replace (e.g. {"fm_pct": 0.0}).
        array_id: the array's id in meta.toml (default: the preset name).
        extra_drones: the other drones of a session of several (the first is `drone`,
            `trajectory`, `start_s`, ...); () = one drone.
        clock_offset_ppm: the array's sample clock runs this many ppm fast against the
            clock of the truth (a real ADC's crystal: a few ppm): sample k is heard at true
            time k / (fs (1 + 1e-6 ppm)) while truth.csv stays on true time, so audio and
            truth drift apart by ppm x 1e-6 x t (the frequencies' shift of the same size is
            not modelled); 0 = one clock, byte for byte as before.
    """

    scene: str = "rooftop"
    array: str = "mmaud-rig"
    drone: str = "mavic2"
    trajectory: str = "mmaud:Mavic2"
    start_s: float = 0.0
    duration_s: float | None = None
    seed: int = 0
    fs: int = 48000
    sample_format: str = "int16"
    range_scale: float = 1.0
    rotate_deg: float = 0.0
    absent: tuple[tuple[float, float], ...] = ()
    scene_overrides: Mapping[str, Any] = field(default_factory=dict)
    drone_overrides: Mapping[str, Any] = field(default_factory=dict)
    array_id: str = ""
    extra_drones: tuple[DroneSpec, ...] = ()
    clock_offset_ppm: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "extra_drones", tuple(self.extra_drones))
        if not abs(self.clock_offset_ppm) <= 1000.0:
            raise ValueError(f"clock_offset_ppm must be within +-1000 ppm, got "
                             f"{self.clock_offset_ppm}")
        if self.extra_drones and self.trajectory == "none":
            raise ValueError("a session of several drones needs a first drone: trajectory "
                             "'none' with extra_drones")
        object.__setattr__(self, "scene_overrides", MappingProxyType(dict(self.scene_overrides)))
        object.__setattr__(self, "drone_overrides", MappingProxyType(dict(self.drone_overrides)))
        object.__setattr__(self, "absent", tuple((float(a), float(b)) for a, b in self.absent))
        if self.sample_format not in SAMPLE_FORMATS:
            raise ValueError(f"sample_format {self.sample_format!r} not one of "
                             f"{sorted(SAMPLE_FORMATS)}")
        if self.fs < 8000:
            raise ValueError(f"fs must be >= 8000 Hz, got {self.fs}")
        if self.start_s < 0:
            raise ValueError(f"start must be >= 0 s, got {self.start_s}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        for a, b in self.absent:
            if not b > a:
                raise ValueError(f"absent interval ({a}, {b}) must have end > start")

    def resolved_scene(self) -> Scene:
        """The scene preset with `scene_overrides` applied."""
        return _replace(get_scene(self.scene), self.scene_overrides, "scene")

    def resolved_drone(self) -> DroneProfile:
        """The drone profile with `drone_overrides` applied."""
        return _replace(get_profile(self.drone), self.drone_overrides, "drone")


def _replace(obj: Any, overrides: Mapping[str, Any], what: str) -> Any:
    names = {f.name for f in dataclasses.fields(obj)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ValueError(f"unknown {what} override(s) {bad}; known: {sorted(names)}")
    return dataclasses.replace(obj, **dict(overrides))


def _rng(seed: int, part: str, array_index: int | None = None) -> np.random.Generator:
    """The random stream of one part; `array_index` (a site's array) gives that array its
    own stream of the per-array parts (ambient, wind, mics)."""
    key = [int(seed), _STREAMS[part]] + ([] if array_index is None else [1000 + array_index])
    return np.random.default_rng(np.random.SeedSequence(key))


def _session_duration(cfg: SimConfig, traj: Trajectory | None) -> float:
    if traj is None or cfg.trajectory.startswith("synthetic:"):
        return 60.0 if cfg.duration_s is None else float(cfg.duration_s)
    if cfg.duration_s is not None:
        if cfg.start_s + cfg.duration_s > traj.duration_s + 0.5:
            raise ValueError(f"start {cfg.start_s} s + duration {cfg.duration_s} s runs past the "
                             f"end of {cfg.trajectory} ({traj.duration_s:.1f} s)")
        return float(cfg.duration_s)
    rest = traj.duration_s - cfg.start_s
    if rest <= 0:
        raise ValueError(f"start {cfg.start_s} s is past the end of {cfg.trajectory} "
                         f"({traj.duration_s:.1f} s)")
    return rest


def _extra_duration(cfg: SimConfig, dur: float, trajs: list[Trajectory]) -> float:
    """The session length with every extra drone's flight (`trajs`, the same order) in it."""
    for spec, tr in zip(cfg.extra_drones, trajs, strict=True):
        if spec.trajectory.startswith("synthetic:"):
            continue
        rest = tr.duration_s - spec.start_s
        if rest <= 0:
            raise ValueError(f"drone {spec.drone!r}: start {spec.start_s} s is past the end "
                             f"of {spec.trajectory} ({tr.duration_s:.1f} s)")
        if cfg.duration_s is None:
            dur = min(dur, rest)
        elif cfg.duration_s > rest + 0.5:
            raise ValueError(f"drone {spec.drone!r}: start {spec.start_s} s + duration "
                             f"{cfg.duration_s} s runs past the end of {spec.trajectory} "
                             f"({tr.duration_s:.1f} s)")
    return dur


def _presence(cfg: SimConfig | DroneSpec, t: np.ndarray) -> np.ndarray:
    """(T,) emission gain in [0, 1]: 0 inside `absent` intervals, 50 ms ramps."""
    g = np.ones_like(t)
    for a, b in cfg.absent:
        g = np.minimum(g, np.clip(np.maximum(a - t, t - b) / 0.05 + 0.5, 0.0, 1.0))
    return g


def simulate_session(cfg: SimConfig, progress: bool = False, *,
                     placement: ArrayPlacement | None = None,
                     array_index: int | None = None) -> Session:
    """Simulate one session.

    Args:
        cfg: the configuration (recorded in meta.toml [scene]).
        progress: show a tqdm progress bar on stderr.
        placement: the array's placement in a site frame (see the module docstring);
            None: the array frame is the trajectory's frame.
        array_index: the array's index in its site (its own noise and mismatch draws);
            None: the single-array streams.

    Returns:
        The session: audio (M, N) float32 in full-scale units, truth at 10 Hz.

    Raises:
        ValueError / FileNotFoundError naming a bad preset, spec or value.
    """
    scene = cfg.resolved_scene()
    profile = cfg.resolved_drone()
    mics = get_array(cfg.array)
    M = mics.shape[0]
    fs = cfg.fs
    c = speed_of_sound(scene.temp_c)
    clock = 1.0 + 1e-6 * float(cfg.clock_offset_ppm)

    def flight(spec: str, seed: int, rotate_deg: float) -> Trajectory | None:
        tr = load_trajectory(spec, seed, cfg.duration_s, scene.max_range_m)
        if tr is not None and cfg.range_scale != 1.0:
            tr = tr.scaled(cfg.range_scale)
        if tr is not None and rotate_deg != 0.0:
            tr = tr.rotated(rotate_deg)
        if tr is not None and placement is not None:
            tr = Trajectory(t=tr.t, pos=placement.to_array(tr.pos), name=tr.name)
        return tr

    traj = flight(cfg.trajectory, cfg.seed, cfg.rotate_deg)
    extra_trajs = [flight(d.trajectory, cfg.seed + 1000 * (i + 1), d.rotate_deg)
                   for i, d in enumerate(cfg.extra_drones)]
    ground_z = scene.ground_z_m if placement is None else scene.ground_z_m - placement.up_m
    dur = _session_duration(cfg, traj)
    if cfg.extra_drones:
        dur = _extra_duration(cfg, dur, [t for t in extra_trajs if t is not None])
    n = int(round(dur * fs))
    absorption = ((scene.temp_c, scene.humidity_pct, scene.pressure_kpa)
                  if scene.air_absorption else None)
    n_blocks = -(-n // BLOCK)
    total = n_blocks * ((traj is not None) + len(extra_trajs)
                        + (scene.machinery_db is not None)) + 1
    bar = tqdm(total=total, desc="sim", unit="block", disable=not progress, leave=False)
    audio = np.zeros((M, n), dtype=np.float32)
    meta: dict[str, Any] = {}
    tk = np.arange(int(np.ceil(dur * TRUTH_RATE_HZ - 1e-9))) / TRUTH_RATE_HZ

    def fly(tr: Trajectory, prof: DroneProfile, start: float, how: SimConfig | DroneSpec,
            rng: np.random.Generator) -> tuple[Truth, dict[str, Any]]:
        """Add one drone's propagated sound to `audio`; its truth and meta."""
        nonlocal audio

        def direct(t: np.ndarray) -> np.ndarray:
            return np.asarray(tr.position(start + t))

        def heard(t: np.ndarray) -> np.ndarray:  # where sample time t was heard (clock offset)
            return direct(t / clock) if clock != 1.0 else direct(t)

        def image(t: np.ndarray) -> np.ndarray:
            p = heard(t).copy()
            p[..., 2] = 2 * ground_z - p[..., 2]
            return p

        paths = [PathSpec("direct", heard, 1.0)]
        if scene.reflection_coeff > 0:
            paths.append(PathSpec("reflection", image, scene.reflection_coeff))
        span = tr.position(np.clip(start + np.arange(-1.0, dur + 1.0, 0.05), 0, None))
        r_max = max(float(np.max(np.linalg.norm(span, axis=-1))), 1.0)
        r_max = r_max + 2 * abs(ground_z) + float(np.max(np.linalg.norm(mics, axis=1)))
        if r_max / c + 0.05 > PRE_ROLL_S:
            raise ValueError(f"source up to {r_max:.0f} m away: delays exceed the "
                             f"{PRE_ROLL_S} s pre-roll (range_scale {cfg.range_scale})")
        pre = PRE_ROLL_S  # fixed, so the source waveform does not depend on the range
        t0 = -pre
        n_src = int(np.ceil((dur + pre + 0.05) * fs))
        ctrl_t = np.arange(t0 - 0.2, dur + 0.3, 1.0 / CTRL_FS)
        vel = np.asarray(tr.velocity(start + ctrl_t))
        acc = gaussian_filter1d(np.asarray(tr.acceleration(start + ctrl_t)), 0.3 * CTRL_FS,
                                axis=0, mode="nearest")
        speed = rotor_speed_factor(vel, acc, prof.drag_per_m)
        src = synthesize_source(prof, ctrl_t, speed, t0, n_src, fs, rng,
                                gain=_presence(how, ctrl_t))
        audio += propagate(src.signal, t0, fs, paths, mics, n, c, absorption, BLOCK,
                           on_block=lambda: bar.update(1))
        truth = Truth(t=tk, pos=direct(tk), present=_presence(how, tk) > 0.5)
        return truth, {"source_level_db": round(src.level_db, 3),
                       "hover_bpf_hz": prof.hover_bpf_hz,
                       "mean_speed_factor": round(float(np.mean(speed)), 5)}

    if traj is not None:
        truth, meta = fly(traj, profile, cfg.start_s, cfg, _rng(cfg.seed, "source"))
        meta = dict(meta)
        if cfg.extra_drones:
            truths = [truth]
            rows = [{"drone": cfg.drone, "trajectory": cfg.trajectory,
                     "start_s": float(cfg.start_s), "rotate_deg": float(cfg.rotate_deg),
                     "absent": [list(x) for x in cfg.absent],
                     "drone_overrides": dict(cfg.drone_overrides)} | meta]
            for i, (spec, tr_i) in enumerate(zip(cfg.extra_drones, extra_trajs, strict=True)):
                assert tr_i is not None  # DroneSpec refuses 'none'
                rng_i = np.random.default_rng(np.random.SeedSequence(
                    [int(cfg.seed), _STREAMS["source"], 2000 + i + 1]))
                tr_truth, m_i = fly(tr_i, spec.resolved_drone(), spec.start_s, spec, rng_i)
                truths.append(tr_truth)
                rows.append(spec.to_dict() | m_i)
            truth = Truth.of_drones(truths)
            meta["drones"] = rows
    else:
        truth = Truth(t=tk, pos=np.zeros((tk.size, 3)), present=np.zeros(tk.size, dtype=bool))
    if scene.machinery_db is not None:
        rng = _rng(cfg.seed, "machinery")
        dist = rng.uniform(*scene.machinery_range_m)
        az = rng.uniform(0, 2 * np.pi)
        mpos = np.array([dist * np.cos(az), dist * np.sin(az), 2.0 + scene.ground_z_m])
        pre = (dist + 5.0) / c + 0.05
        if placement is not None:  # the same machine and signal, where it is in the array frame
            mpos = placement.to_array(mpos)
            pre = PRE_ROLL_S  # one length for every array of the site: the same signal
            if (float(np.linalg.norm(mpos)) + 5.0) / c + 0.05 > pre:
                raise ValueError(f"machinery {np.linalg.norm(mpos):.0f} m from array "
                                 f"{placement.array_id!r}: beyond the {PRE_ROLL_S} s pre-roll")
        n_src = int(np.ceil((dur + pre + 0.05) * fs))
        q = machinery_signal(n_src, fs, rng) * db_to_pa(scene.machinery_db) * dist

        def still(t: np.ndarray, p: np.ndarray = mpos) -> np.ndarray:
            return np.broadcast_to(p, (*np.shape(t), 3))

        def still_img(t: np.ndarray, p: np.ndarray = mpos) -> np.ndarray:
            return np.broadcast_to(p * [1, 1, -1] + [0, 0, 2 * ground_z], (*np.shape(t), 3))

        mpaths: list[PathSpec] = [PathSpec("direct", still, 1.0)]
        if scene.reflection_coeff > 0:
            mpaths.append(PathSpec("reflection", still_img, scene.reflection_coeff))
        audio += propagate(q, -pre, fs, mpaths, mics, n, c, absorption, BLOCK,
                           on_block=lambda: bar.update(1))
        meta["machinery_pos_m"] = [round(float(v), 3) for v in mpos]
    if scene.ambient_db is not None:
        audio += diffuse_noise(mics, n, fs, c, scene.ambient_db, scene.ambient_tilt_db_per_oct,
                               _rng(cfg.seed, "ambient", array_index))
    if scene.wind_db is not None:
        audio += wind_noise(M, n, fs, scene.wind_db, scene.wind_corner_hz, scene.gust_depth,
                            _rng(cfg.seed, "wind", array_index))
    rng_m = _rng(cfg.seed, "mics", array_index)
    gains_db: np.ndarray = np.asarray(rng_m.standard_normal(M)) * scene.mic_gain_std_db
    hp: np.ndarray | None = (None if scene.mic_highpass_hz is None
                             else np.asarray(rng_m.uniform(*scene.mic_highpass_hz, size=M)))
    if scene.mic_gain_std_db > 0 or hp is not None:
        audio = apply_mic_mismatch(audio, fs, gains_db, hp)
    bar.update(1)
    bar.close()
    audio /= np.float32(scene.full_scale_pa)
    clipped = float(np.mean(np.abs(audio) >= 1.0))
    scene_meta = _scene_meta(cfg, scene, profile, dur, c, traj)
    scene_meta |= meta | {
        "mic_gain_db": [round(float(v), 4) for v in gains_db],
        "mic_highpass_hz": [] if hp is None else [round(float(v), 3) for v in hp],
        "clipped_fraction": clipped,
    }
    if placement is not None:  # the plane as this array sees it (what its localizer is told)
        scene_meta["scene_params"]["ground_z_m"] = float(ground_z)
        scene_meta["site_ground_z_m"] = float(scene.ground_z_m)
        scene_meta["placement"] = placement.to_dict()
    geometry = ArrayGeometry(mic_positions=mics, fs=fs, array_id=cfg.array_id or cfg.array)
    return Session(geometry=geometry, audio=audio, sample_format=cfg.sample_format,
                   full_scale_pa=scene.full_scale_pa, site=scene.site, scene=scene_meta,
                   truth=truth, utc_start=DEFAULT_SESSION_UTC_START, simulated=True)


def _toml_value(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_toml_value(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _toml_value(x) for k, x in v.items() if x is not None}
    if isinstance(v, np.generic):
        return v.item()
    return v


def _scene_meta(cfg: SimConfig, scene: Scene, profile: DroneProfile, dur: float, c: float,
                traj: Trajectory | None) -> dict[str, Any]:
    """The [scene] table: everything that made the session (None values left out)."""
    sc = {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene) if f.name != "site"}
    dr = {f.name: getattr(profile, f.name) for f in dataclasses.fields(profile)}
    out: dict[str, Any] = {
        "name": cfg.scene,
        "drone": cfg.drone if traj is not None else "none",
        "trajectory": cfg.trajectory,
        "seed": int(cfg.seed),
        "start_s": float(cfg.start_s),
        "duration_s": float(dur),
        "range_scale": float(cfg.range_scale),
        "absent": [list(a) for a in cfg.absent],
        "array_preset": cfg.array,
        "speed_of_sound_m_s": round(c, 4),
        "tool_version": _tool_version(),
        "sim_version": SIM_VERSION,
        "scene_overrides": dict(cfg.scene_overrides),
        "drone_overrides": dict(cfg.drone_overrides),
        "scene_params": sc,
        "drone_profile": dr,
    }
    if cfg.rotate_deg != 0.0:
        out["rotate_deg"] = float(cfg.rotate_deg)
    if cfg.clock_offset_ppm != 0.0:
        out["clock_offset_ppm"] = float(cfg.clock_offset_ppm)
    return dict(_toml_value(out))
