"""Named, seeded benchmark sets of simulated sessions and site sessions.

Sets (physics defaults: `mmaud-rig` array, `rooftop` scene, int16 at 48 kHz):

- `rooftop-train`: the MMAUD Mavic2, Mavic3 and Phantom4 flights, each flown by
  its matching drone profile, from t = 0 to the start of the validation span
  (80 % of the flight), with 2 seeds (noise draws, source level, detuning, mics).
- `rooftop-val`: the last 20 % of the same three flights (from 80 % of the
  flight to its end), with other seeds (100, 101). Audio of train and val never
  overlaps in flight time; use it to choose hyper-parameters.
- `rooftop-train-aug`: rooftop-train plus the training spans rotated about z and
  six synthetic flights by the training drones (`_rooftop_train_aug`).
- `rooftop-train-lvl`, `rooftop-val-lvl`: rooftop-train-aug and rooftop-val with
  every drone's source level drawn in +-8 dB instead of +-3 dB (`_level_unknown`):
  for a localizer that must range drones of unknown loudness.
- `rooftop-train-levels`, `rooftop-val-levels`: rooftop-train and rooftop-val with
  every session also flown at source levels -8, -4, +4 and +8 dB from its drone's
  (`_level_sweep`, 5 copies): to fit and choose a localizer for drones of unknown
  loudness on the same flights.
- `rooftop-val-rot`: the rooftop-val spans flown rotated by 72, 144, 216 and 288 deg
  about z (24 sessions): whether a localizer's direction holds in sectors its
  training flights never crossed (rooftop-val continues the same flights, in the
  same sectors).
- `rooftop-train-lodo`, `rooftop-val-lodo`: a cross-drone validation split carved
  from the training flights (leave one drone out): rooftop-train without the
  phantom4 flight, and the phantom4 validation span only. For choosing between
  recipes by how well they transfer to a drone type never trained on, which
  rooftop-val (the same drones, later) cannot tell.
- `rooftop-train-no-D`, `rooftop-train-only-D`, `rooftop-val-only-D` for each
  training drone D: the leave-one-drone-out folds (rooftop-train-lodo is
  rooftop-train-no-phantom4). Used to cross-fit the PPO training cache: each
  training flight's localizer outputs come from a localizer that never heard
  that drone type (docs/ppo.md).
- `rooftop-train-types`, `rooftop-val-types`: the training spans (seed 0 copies) each
  flown by 6 drone types drawn from a generic prior of small multirotors
  (`sources.NOVEL_TYPE_PRIOR`: blade-pass 150-400 Hz, 2-3 blades, 70-80 dB at 1 m),
  and the validation spans each by 4 others: 18 and 12 types that no localizer was
  trained on. For the window controller: what the shipped localizer does on a drone
  it never heard, which is what it meets in the field (docs/ppo.md).
- `rooftop-train-dr`, `rooftop-val-dr`: domain-randomized (`randomization.randomized`:
  one draw per session of source model, level, roof, air, ambient, wind, microphone
  mismatch, clock offset and heading): the training spans in 45 s pieces, 4 draws each, plus
  four synthetic flights; the validation spans, 2 draws each (`_rooftop_train_dr`).
- `rooftop-test`: the Avata and M300 flights (avata / m300 profiles), whole,
  2 seeds each. Never used for training.
- `rooftop-test-alt`: rooftop-test's flights, drones and seeds through the alternate
  synthesis path (`alt_synthesis.simulate_alt`): a held-out style, never used for training
  or selection.
- `carpark-test`: the `carpark` scene (louder ambient, machinery, asphalt):
  the Avata and M300 flights scaled up in range (x4.5 and x3.5: up to ~90 m)
  plus 60 s synthetic approaches and passes by mavic2 and phantom4 (ranges
  up to 100 m). Cross-domain: no carpark audio is used for training.

Site sets (`SITE_BENCHMARKS`: each config simulated as a site session of a layout,
sim_harness.world.site_sim; materialize_benchmark returns the site session directories):

- `rooftop-test-tri3`, `carpark-test-quad4`: the flights and drones of rooftop-test and
  carpark-test heard by the `triangle-3` and `carpark-4` layouts.
- `rooftop-absent-tri3`: no drone (present = 0 throughout): 4 x 60 s of the rooftop
  ambient, wind and a rooftop machine (`ABSENT_MACHINERY`: 55 dB SPL at the site origin,
  15-40 m away, e.g. an air-handling unit), seeds 220-223, on `triangle-3`.
- `rooftop-val-tri3`: the rooftop-val spans (the training flights' last 20 %) on `triangle-3`.
- `carpark-val-quad4`: the same validation spans in the carpark scene, scaled x4 in range,
  one seed each (310-312), plus 60 s synthetic approach and pass by mavic3 (seeds 313,
  314), on `carpark-4`.
- `rooftop-absent-val-tri3`: 2 x 60 s drone-absent, seeds 120 and 121, on `triangle-3`.
- `rooftop-train-tri3`: the training spans of the training flights and drones (rooftop-train,
  seed 0 only) on `triangle-3`: the stage III site cache (`--reward-error bearing_m`).

Sets of several drones at once (`SimConfig.extra_drones`; truth.csv with a `drone` column):

- `rooftop-test-pair` (one `mmaud-rig`) and `rooftop-test-tri3-pair` (`triangle-3`): the
  Avata flight (avata) and the M300 flight (m300) flown together, the M300's turned 20 deg
  (seed 250) or 340 deg (seed 251) about z so that the two cross and separate (as flown
  they share one sector, 9 deg apart in median; at 20 deg their azimuths cross 9 times and
  are >= 15 deg apart 93 % of the time), 205 s each (to the end of the M300 flight).
- `rooftop-test-tri3-trio`: the pair plus a second Avata, the same flight 100 s later,
  turned +-40 deg (seeds 260, 261), on `triangle-3`.
- `rooftop-val-pair`, `rooftop-val-tri3-pair`: the validation counterparts from the
  training flights: the Mavic2 and Mavic3 validation spans together (the Mavic3's turned
  20 deg, seed 150), the Phantom4 and Mavic2 spans (340 deg, seed 151), 34 and 38 s.

Materializing rooftop-test-pair whole (2 x 205 s, two drones each) took 41.0 s wall and
636 MB peak RSS on the shared 2-core development machine (`materialize_benchmark(
"rooftop-test-pair", cache)`, /usr/bin/time -v); a site pair costs about three times that.

Each array of a site set is one session of the config's length, so a site set costs its
arrays' count times the single set (rooftop-test-tri3: 3 x 1034 s of audio, 5 min 31 s
wall and 1.2 GB peak RSS to materialize on the shared 2-core development machine).

`quick=True` gives 2 sessions of 20 s per set (same flights, drones and spans)
for CI tests. Sessions are named deterministically from their config (a hash of
it and the simulator version is part of the name), so a cache directory can be
filled once and reused: `materialize_benchmark` simulates only what is missing.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

from tqdm import tqdm

from adapters.session import META_FILE, write_session
from sim_harness.world.alt_synthesis import AltSimConfig, simulate_alt
from sim_harness.world.layouts import Layout, get_layout
from sim_harness.world.randomization import randomized
from sim_harness.world.simulate import SIM_VERSION, DroneSpec, SimConfig, simulate_session
from sim_harness.world.site_sim import write_simulated_site
from sim_harness.world.sources import novel_drone_overrides
from sim_harness.world.trajectories import load_mmaud

VAL_FRACTION = 0.2
QUICK_DURATION_S = 20.0
TRAIN_FLIGHTS = (("Mavic2", "mavic2"), ("Mavic3", "mavic3"), ("Phantom4", "phantom4"))
TEST_FLIGHTS = (("Avata", "avata"), ("M300", "m300"))
CARPARK_SCALE = {"Avata": 4.5, "M300": 3.5}


def val_start_s(flight: str) -> float:
    """Flight time where the validation span of a training flight begins, s (rounded to 0.1)."""
    return round(load_mmaud(flight).duration_s * (1 - VAL_FRACTION), 1)


def _rooftop_train() -> list[SimConfig]:
    return [SimConfig(drone=d, trajectory=f"mmaud:{f}", start_s=0.0, duration_s=val_start_s(f),
                      seed=s) for f, d in TRAIN_FLIGHTS for s in (0, 1)]


AUG_ROTATIONS_DEG = (72.0, 144.0, 216.0, 288.0)
AUG_SYNTHETIC = (("mavic2", "orbit", 20), ("mavic3", "pass", 21), ("phantom4", "approach", 22),
                 ("mavic2", "pass", 23), ("mavic3", "orbit", 24), ("phantom4", "hover", 25))


def _rooftop_train_aug() -> list[SimConfig]:
    """rooftop-train plus augmented copies of the same training flights (training only).

    Each training flight's training span is flown again rotated about the array's z axis by
    72, 144, 216 and 288 deg (the same pilot's motion heard from other directions), plus six
    60 s synthetic flights by the training drones. Nothing here touches the validation span
    or the test flights, so `rooftop-val` and `rooftop-test` stay honest.
    """
    out = _rooftop_train()
    out += [SimConfig(drone=d, trajectory=f"mmaud:{f}", start_s=0.0, duration_s=val_start_s(f),
                      seed=10 + i * 3 + j, rotate_deg=rot)
            for i, (f, d) in enumerate(TRAIN_FLIGHTS) for j, rot in enumerate(AUG_ROTATIONS_DEG)]
    out += [SimConfig(drone=d, trajectory=f"synthetic:{k}", duration_s=60.0, seed=s)
            for d, k, s in AUG_SYNTHETIC]
    return out


UNKNOWN_LEVEL_JITTER_DB = 8.0


def _level_unknown(cfgs: list[SimConfig]) -> list[SimConfig]:
    """The same sessions with each drone's source level drawn in +-UNKNOWN_LEVEL_JITTER_DB.

    A drone of a type never heard before has an unknown source level (the profiles
    here span 75-80 dB SPL at 1 m; real small multirotors span more), so range read
    from level does not transfer across types. Training (and choosing checkpoints) on
    sessions whose level is this uncertain makes a learned localizer take range from
    cues other than the absolute level, and from the geometry of its training flights.
    """
    return [dataclasses.replace(c, drone_overrides={**c.drone_overrides,
                                                    "level_jitter_db": UNKNOWN_LEVEL_JITTER_DB})
            for c in cfgs]


LEVEL_SWEEP_DB = (-8.0, -4.0, 0.0, 4.0, 8.0)


def _level_sweep(cfgs: list[SimConfig]) -> list[SimConfig]:
    """Each session flown again with its drone's source level offset by LEVEL_SWEEP_DB.

    The same flight, seed and noise heard at five levels 4 dB apart (the per-session
    +-3 dB jitter still applies on top): a localizer fitted on these cannot take range
    from the absolute level without paying for it on the other four copies, so it has to
    weigh level against the other cues as it would for a drone type of unknown loudness.
    """
    return [c if off == 0.0 else dataclasses.replace(c, drone_overrides={
                **c.drone_overrides,
                "source_level_db": c.resolved_drone().source_level_db + off})
            for c in cfgs for off in LEVEL_SWEEP_DB]


def _rooftop_val() -> list[SimConfig]:
    return [SimConfig(drone=d, trajectory=f"mmaud:{f}", start_s=val_start_s(f), duration_s=None,
                      seed=s) for f, d in TRAIN_FLIGHTS for s in (100, 101)]


def _rotated(cfgs: list[SimConfig]) -> list[SimConfig]:
    """Each session flown again rotated about the array's z axis by AUG_ROTATIONS_DEG (the
    unrotated originals are not included): the same motion heard from other directions."""
    return [dataclasses.replace(c, rotate_deg=rot) for c in cfgs for rot in AUG_ROTATIONS_DEG]


def _rooftop_test() -> list[SimConfig]:
    return [SimConfig(drone=d, trajectory=f"mmaud:{f}", seed=s)
            for f, d in TEST_FLIGHTS for s in (200, 201)]


def _carpark_test() -> list[SimConfig]:
    out = [SimConfig(scene="carpark", drone=d, trajectory=f"mmaud:{f}", seed=300,
                     range_scale=CARPARK_SCALE[f]) for f, d in TEST_FLIGHTS]
    out += [SimConfig(scene="carpark", drone=d, trajectory=f"synthetic:{k}", duration_s=60.0,
                      seed=s)
            for d, k, s in (("mavic2", "approach", 301), ("phantom4", "pass", 302),
                            ("mavic2", "pass", 303), ("phantom4", "approach", 304))]
    return out


NOVEL_TYPES_PER_TRAIN_FLIGHT = 6
NOVEL_TYPES_PER_VAL_FLIGHT = 4
NOVEL_TRAIN_SEED0 = 1000
NOVEL_VAL_SEED0 = 2000


def _novel_types(cfgs: list[SimConfig], per_flight: int, seed0: int) -> list[SimConfig]:
    """Each flight flown again by `per_flight` drone types drawn from the novel-type prior
    (`sim_harness.world.sources.novel_drone_overrides`), one seed per copy (type, noise, mics),
    seeds seed0, seed0 + 1, ... over all copies: a type appears in one session only."""
    out = []
    for i, c in enumerate(cfgs):
        for j in range(per_flight):
            s = seed0 + i * per_flight + j
            out.append(dataclasses.replace(c, seed=s, drone_overrides=novel_drone_overrides(s)))
    return out


def _rooftop_train_one_seed() -> list[SimConfig]:
    return [c for c in _rooftop_train() if c.seed == 0]


def _rooftop_val_one_seed() -> list[SimConfig]:
    return [c for c in _rooftop_val() if c.seed == 100]


LODO_DRONE = "phantom4"


def _without_drone(cfgs: list[SimConfig], drone: str) -> list[SimConfig]:
    return [c for c in cfgs if c.drone != drone]


def _only_drone(cfgs: list[SimConfig], drone: str) -> list[SimConfig]:
    return [c for c in cfgs if c.drone == drone]


DR_SEGMENT_S = 45.0
DR_DRAWS_PER_SEGMENT = 4
DR_TRAIN_SEED0 = 3000
DR_VAL_SEED0 = 4000
DR_SYNTHETIC = (("mavic2", "orbit"), ("mavic3", "pass"), ("phantom4", "approach"),
                ("mavic2", "pass"))


def _rooftop_train_dr() -> list[SimConfig]:
    """The training spans cut into DR_SEGMENT_S pieces, each flown DR_DRAWS_PER_SEGMENT times
    with a domain-randomization draw (`sim_harness.world.randomization`), plus four 60 s
    synthetic flights by the training drones, randomized the same way; seeds
    DR_TRAIN_SEED0, DR_TRAIN_SEED0 + 1, ... (one draw per session). Training drones and
    spans only: rooftop-val's spans and the test flights are untouched."""
    base = []
    for f, d in TRAIN_FLIGHTS:
        end = val_start_s(f)
        t = 0.0
        while t + DR_SEGMENT_S <= end + 1e-9:
            base.append(SimConfig(drone=d, trajectory=f"mmaud:{f}", start_s=t,
                                  duration_s=DR_SEGMENT_S))
            t += DR_SEGMENT_S
    cfgs = [c for c in base for _ in range(DR_DRAWS_PER_SEGMENT)]
    cfgs += [SimConfig(drone=d, trajectory=f"synthetic:{k}", duration_s=60.0)
             for d, k in DR_SYNTHETIC]
    return [randomized(c, DR_TRAIN_SEED0 + i) for i, c in enumerate(cfgs)]


def _rooftop_val_dr() -> list[SimConfig]:
    """The rooftop-val spans (the training flights' last 20 %), each flown twice with a
    domain-randomization draw, seeds DR_VAL_SEED0, ...: for choosing checkpoints of a
    model trained on rooftop-train-dr."""
    cfgs = [c for c in _rooftop_val() if c.seed == 100]
    return [randomized(c, DR_VAL_SEED0 + 2 * i + j) for i, c in enumerate(cfgs)
            for j in range(2)]


BENCHMARKS = {
    "rooftop-train": _rooftop_train,
    "rooftop-train-aug": _rooftop_train_aug,
    "rooftop-val": _rooftop_val,
    "rooftop-train-lvl": lambda: _level_unknown(_rooftop_train_aug()),
    "rooftop-val-lvl": lambda: _level_unknown(_rooftop_val()),
    "rooftop-train-levels": lambda: _level_sweep(_rooftop_train()),
    "rooftop-val-levels": lambda: _level_sweep(_rooftop_val()),
    "rooftop-val-rot": lambda: _rotated(_rooftop_val()),
    "rooftop-train-lodo": lambda: _without_drone(_rooftop_train(), LODO_DRONE),
    "rooftop-val-lodo": lambda: _only_drone(_rooftop_val(), LODO_DRONE),
    "rooftop-train-types": lambda: _novel_types(_rooftop_train_one_seed(),
                                                NOVEL_TYPES_PER_TRAIN_FLIGHT, NOVEL_TRAIN_SEED0),
    "rooftop-val-types": lambda: _novel_types(_rooftop_val_one_seed(),
                                              NOVEL_TYPES_PER_VAL_FLIGHT, NOVEL_VAL_SEED0),
    "rooftop-test": _rooftop_test,
    "carpark-test": _carpark_test,
    "rooftop-train-dr": _rooftop_train_dr,
    "rooftop-val-dr": _rooftop_val_dr,
    "rooftop-test-alt": lambda: [AltSimConfig(**{f.name: getattr(c, f.name)
                                                 for f in dataclasses.fields(c)})
                                 for c in _rooftop_test()],
}
# leave-one-drone-out folds over the training drones (cross-fitting, model selection):
# rooftop-train-no-D (train without drone D), rooftop-train-only-D, rooftop-val-only-D
for _f, _d in TRAIN_FLIGHTS:
    BENCHMARKS[f"rooftop-train-no-{_d}"] = functools.partial(
        lambda d: _without_drone(_rooftop_train(), d), _d)
    BENCHMARKS[f"rooftop-train-only-{_d}"] = functools.partial(
        lambda d: _only_drone(_rooftop_train(), d), _d)
    BENCHMARKS[f"rooftop-val-only-{_d}"] = functools.partial(
        lambda d: _only_drone(_rooftop_val(), d), _d)


ABSENT_MACHINERY = {"machinery_db": 55.0, "machinery_range_m": (15.0, 40.0)}
CARPARK_VAL_SCALE = 4.0


def _rooftop_absent(seeds: tuple[int, ...]) -> list[SimConfig]:
    return [SimConfig(trajectory="none", drone="mavic2", duration_s=60.0, seed=s,
                      scene_overrides=ABSENT_MACHINERY) for s in seeds]


def _carpark_val() -> list[SimConfig]:
    out = [SimConfig(scene="carpark", drone=d, trajectory=f"mmaud:{f}", start_s=val_start_s(f),
                     seed=310 + i, range_scale=CARPARK_VAL_SCALE)
           for i, (f, d) in enumerate(TRAIN_FLIGHTS)]
    out += [SimConfig(scene="carpark", drone="mavic3", trajectory=f"synthetic:{k}",
                      duration_s=60.0, seed=s) for k, s in (("approach", 313), ("pass", 314))]
    return out


# several drones: (seed, M300 rotation, deg) per session; the rotation about z puts the two
# flights (both mostly 65-80 deg azimuth, 9 deg apart in median as flown) into crossing
# paths: at 20 deg the azimuths cross 9 times and are >= 15 deg apart 93 % of the time
PAIR_TEST = ((250, 20.0), (251, 340.0))
TRIO_TEST = ((260, 20.0), (261, 340.0))
TRIO_THIRD_START_S = 100.0  # the second Avata flies the same flight 100 s later ...
TRIO_THIRD_ROT_DEG = 40.0  # ... turned 40 deg (between the other two)
PAIR_VAL = ((150, ("Mavic2", "mavic2"), ("Mavic3", "mavic3"), 20.0),
            (151, ("Phantom4", "phantom4"), ("Mavic2", "mavic2"), 340.0))


def _rooftop_test_pair() -> list[SimConfig]:
    """Avata (avata) and the M300 flight (m300) rotated by 20 / 340 deg, whole (205 s: the
    shorter flight), one seed each: two drones crossing and separating."""
    return [SimConfig(drone="avata", trajectory="mmaud:Avata", seed=s,
                      extra_drones=(DroneSpec(drone="m300", trajectory="mmaud:M300",
                                              rotate_deg=rot),))
            for s, rot in PAIR_TEST]


def _rooftop_test_trio() -> list[SimConfig]:
    """The pair plus the Avata flight again, TRIO_THIRD_START_S later and turned
    +-TRIO_THIRD_ROT_DEG (205 s)."""
    return [SimConfig(drone="avata", trajectory="mmaud:Avata", seed=s,
                      extra_drones=(DroneSpec(drone="m300", trajectory="mmaud:M300",
                                              rotate_deg=rot),
                                    DroneSpec(drone="avata", trajectory="mmaud:Avata",
                                              start_s=TRIO_THIRD_START_S,
                                              rotate_deg=TRIO_THIRD_ROT_DEG if rot < 180
                                              else -TRIO_THIRD_ROT_DEG)))
            for s, rot in TRIO_TEST]


def _rooftop_val_pair() -> list[SimConfig]:
    """Two validation spans of the training flights at once (their drones), the second
    rotated by 20 / 340 deg, to the end of the shorter span (34 and 38 s)."""
    return [SimConfig(drone=d0, trajectory=f"mmaud:{f0}", start_s=val_start_s(f0), seed=s,
                      extra_drones=(DroneSpec(drone=d1, trajectory=f"mmaud:{f1}",
                                              start_s=val_start_s(f1), rotate_deg=rot),))
            for s, (f0, d0), (f1, d1), rot in PAIR_VAL]


BENCHMARKS["rooftop-test-pair"] = _rooftop_test_pair
BENCHMARKS["rooftop-val-pair"] = _rooftop_val_pair

# site benchmark -> (layout preset, its configs)
SITE_BENCHMARKS: dict[str, tuple[str, Any]] = {
    "rooftop-test-tri3": ("triangle-3", _rooftop_test),
    "carpark-test-quad4": ("carpark-4", _carpark_test),
    "rooftop-absent-tri3": ("triangle-3", lambda: _rooftop_absent((220, 221, 222, 223))),
    "rooftop-val-tri3": ("triangle-3", _rooftop_val),
    "carpark-val-quad4": ("carpark-4", _carpark_val),
    "rooftop-absent-val-tri3": ("triangle-3", lambda: _rooftop_absent((120, 121))),
    "rooftop-test-tri3-pair": ("triangle-3", _rooftop_test_pair),
    "rooftop-test-tri3-trio": ("triangle-3", _rooftop_test_trio),
    "rooftop-val-tri3-pair": ("triangle-3", _rooftop_val_pair),
    "rooftop-train-tri3": ("triangle-3", _rooftop_train_one_seed),
}


def benchmark_layout(name: str) -> Layout | None:
    """The layout of site benchmark `name`, None for a single-array benchmark."""
    return get_layout(SITE_BENCHMARKS[name][0]) if name in SITE_BENCHMARKS else None


def _quick(cfgs: list[SimConfig]) -> list[SimConfig]:
    picked = [cfgs[0], cfgs[-1]]

    def later(start_s: float, trajectory: str) -> float:
        return start_s + (10.0 if trajectory.startswith("mmaud:") else 0.0)

    return [dataclasses.replace(c, duration_s=QUICK_DURATION_S,
                                start_s=later(c.start_s, c.trajectory),
                                extra_drones=tuple(
                                    dataclasses.replace(d, start_s=later(d.start_s, d.trajectory))
                                    for d in c.extra_drones))
            for c in picked]


def get_benchmark(name: str, quick: bool = False) -> list[SimConfig]:
    """The session configs of benchmark `name` (2 short ones if `quick`); for a site
    benchmark, the flights each of its site sessions simulates (`benchmark_layout`).

    Raises:
        ValueError: unknown name (the message lists the known ones).
    """
    if name in SITE_BENCHMARKS:
        cfgs = SITE_BENCHMARKS[name][1]()
    elif name in BENCHMARKS:
        cfgs = BENCHMARKS[name]()
    else:
        raise ValueError(f"unknown benchmark {name!r}; choose from "
                         f"{', '.join([*BENCHMARKS, *SITE_BENCHMARKS])}")
    return _quick(cfgs) if quick else cfgs


def session_name(cfg: SimConfig) -> str:
    """Deterministic directory name of a config: readable parts + a hash of everything."""
    fields: dict[str, Any] = {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}
    for key in ("scene_overrides", "drone_overrides"):
        fields[key] = dict(fields[key])
    if fields.get("rotate_deg") == 0.0:
        del fields["rotate_deg"]  # keeps the names of sessions made before the field existed
    if not cfg.extra_drones:
        del fields["extra_drones"]  # likewise
    if fields.get("clock_offset_ppm") == 0.0:
        del fields["clock_offset_ppm"]  # likewise
    else:
        fields["extra_drones"] = [d.to_dict() for d in cfg.extra_drones]
    desc = json.dumps(fields, sort_keys=True, default=str) + SIM_VERSION
    digest = hashlib.sha256(desc.encode()).hexdigest()[:10]
    traj = cfg.trajectory.replace(":", "-").replace("/", "_")[-40:]
    drones = "".join([cfg.drone] + [f"+{d.drone}" for d in cfg.extra_drones])
    return f"{cfg.scene}_{drones}_{traj}_t{cfg.start_s:g}_s{cfg.seed}_{digest}"


def site_session_name(cfg: SimConfig, layout: Layout) -> str:
    """Deterministic directory name of a site session: the config's name, the layout's
    name and a hash of its placements and presets."""
    desc = json.dumps(layout.to_dict(), sort_keys=True, default=str)
    return f"{session_name(cfg)}_{layout.name}-{hashlib.sha256(desc.encode()).hexdigest()[:6]}"


def materialize_benchmark(name: str, cache_dir: Path, quick: bool = False,
                          progress: bool = True) -> list[Path]:
    """Make sure every session of benchmark `name` exists under cache_dir; return their dirs.

    Sessions go to cache_dir / NAME[-quick] / session_name(cfg) (a site benchmark's site
    sessions to site_session_name(cfg, layout)); only missing ones are simulated (written
    to a temporary directory, then renamed into place).
    """
    cfgs = get_benchmark(name, quick)
    layout = benchmark_layout(name)
    root = Path(cache_dir) / (f"{name}-quick" if quick else name)
    root.mkdir(parents=True, exist_ok=True)
    paths = [root / (session_name(c) if layout is None else site_session_name(c, layout))
             for c in cfgs]
    missing = [(c, p) for c, p in zip(cfgs, paths, strict=True) if not (p / META_FILE).is_file()]
    for cfg, path in tqdm(missing, desc=f"benchmark {name}", unit="session",
                          disable=not progress or not missing):
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        if isinstance(cfg, AltSimConfig):
            write_session(simulate_alt(cfg), tmp)
        elif layout is None:
            write_session(simulate_session(cfg, progress=progress), tmp)
        else:
            write_simulated_site(cfg, layout, tmp, progress=progress)
        if path.exists():
            shutil.rmtree(path)
        tmp.rename(path)
    return paths
