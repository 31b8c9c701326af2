"""Scenario files: the drones of a simulated session of several, as TOML.

    [[drones]]
    profile = "avata"             # drone profile (sim_harness.world.sources)
    trajectory = "mmaud:Avata"    # mmaud:NAME | csv:PATH | synthetic:KIND
    start_s = 0.0                 # flight time at session time 0, s (default 0)
    level_db = 80.0               # hover source level at 1 m, dB SPL (default: the profile's)
    rotate_deg = 20.0             # flight rotated about the array's z axis, deg (default 0)

    [[drones]]
    profile = "m300"
    trajectory = "mmaud:M300"

`cuas sim --scenario FILE` reads it (`load_scenario`); `with_drones` puts the drones into a
`SimConfig`: the first into its own fields, the others into `extra_drones`. A relative
`csv:` path is taken relative to the scenario file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from adapters.toml_file import read_toml
from sim_harness.world.simulate import DroneSpec, SimConfig

__all__ = ["SCENARIO_KEYS", "load_scenario", "with_drones"]

SCENARIO_KEYS = ("profile", "trajectory", "start_s", "level_db", "rotate_deg")


def _number(row: dict[str, object], key: str, where: str) -> float | None:
    if key not in row:
        return None
    v = row[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{where}: {key} = {v!r} is not a number")
    return float(v)


def load_scenario(path: str | Path) -> tuple[DroneSpec, ...]:
    """The drones of scenario file `path` (see the module docstring), in file order.

    Raises:
        ValueError naming the file, the drone (1-based) and the bad key or value;
        FileNotFoundError when the file is missing.
    """
    p = Path(path)
    doc = read_toml(p)
    rows = doc.get("drones")
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{p}: expected one or more [[drones]] tables")
    unknown_top = sorted(set(doc) - {"drones"})
    if unknown_top:
        raise ValueError(f"{p}: unknown key(s) {unknown_top}; a scenario holds [[drones]]")
    out = []
    for i, row in enumerate(rows, start=1):
        where = f"{p}: drone {i}"
        bad = sorted(set(row) - set(SCENARIO_KEYS))
        if bad:
            raise ValueError(f"{where}: unknown key(s) {bad}; known: {', '.join(SCENARIO_KEYS)}")
        for key in ("profile", "trajectory"):
            if not isinstance(row.get(key), str) or not row[key]:
                raise ValueError(f"{where}: {key} (a string) is required")
        traj = str(row["trajectory"])
        if traj.startswith("csv:") and not Path(traj[4:]).is_absolute():
            traj = f"csv:{(p.parent / traj[4:]).as_posix()}"
        try:
            out.append(DroneSpec(drone=str(row["profile"]), trajectory=traj,
                                 start_s=_number(row, "start_s", where) or 0.0,
                                 level_db=_number(row, "level_db", where),
                                 rotate_deg=_number(row, "rotate_deg", where) or 0.0))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    return tuple(out)


def with_drones(cfg: SimConfig, drones: Sequence[DroneSpec]) -> SimConfig:
    """`cfg` flying `drones`: drones[0] in its drone, trajectory, start_s, rotate_deg,
    absent and drone_overrides (its level_db as the override source_level_db), the others
    as `extra_drones`. One drone without a level gives the plain one-drone config."""
    if not drones:
        raise ValueError("with_drones needs at least one drone")
    first = drones[0]
    over = dict(first.drone_overrides)
    if first.level_db is not None:
        over["source_level_db"] = float(first.level_db)
    return dataclasses.replace(cfg, drone=first.drone, trajectory=first.trajectory,
                               start_s=first.start_s, rotate_deg=first.rotate_deg,
                               absent=first.absent, drone_overrides=over,
                               extra_drones=tuple(drones[1:]))
