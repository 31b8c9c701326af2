"""The multi-target block of `cuas eval`: every confirmed fused track against every drone.

`mot_of_scans` scores the confirmed tracks of a fusion's scans (`site_replay.FusedScan`,
site frame, t = s since the site's utc_start) against the site truth with
sim_harness.eval.mot_metrics (GOSPA c = 5 m, p = 2, alpha = 2; per-drone E and detect,
false tracks, id switches, swap events, fragmentations). Every confirmed track of a scan
counts, not only the primary one the single-target metrics score. `pool_mot` pools the
blocks of several sessions the way the single-target metrics pool steps: GOSPA and its
parts as means over every step of every session, per-drone E over every assigned step,
detect over every present step, counts summed. Drone i is the i-th drone of each
session's config (index 0 the config's own drone, then its extra drones in order).

`save_mot` writes what the report's figure needs: mot.npz with
    t (S,) s, gospa (S,) m             the scans' times and per-step GOSPA
    track_t (R,), track_id (R,), track_pos (R, 3)   the confirmed track rows, m
    truth_t (T,), truth_drone (T,), truth_pos (T, 3), truth_present (T,)   the truth rows

Glossary: S scans, R confirmed track rows, T truth rows.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from adapters.session import Truth
from gcs_plugin.loop.fusion import FusionStep
from gcs_plugin.types import TrackStatus
from sim_harness.eval.mot_metrics import MotMetrics, TrackRows, compute_mot_metrics


class FusedScan(Protocol):
    """What is scored of a released scan (sim_harness.eval.site_replay.FusedScan has it)."""

    @property
    def scan(self) -> FusionStep: ...

__all__ = ["MOT_FILE", "MOT_KEYS", "confirmed_rows", "load_mot", "mot_of_scans", "pool_mot",
           "save_mot", "scan_times"]

MOT_FILE = "mot.npz"
MOT_KEYS = ("gospa_mean", "loc_m2", "missed_m2", "false_m2", "E", "detect", "false_tracks",
            "false_track_steps", "id_switches", "id_swap_events", "fragmentations", "steps")
"""The keys of a metrics.json "mot" block that the report tabulates."""


def scan_times(scans: Sequence[FusedScan]) -> np.ndarray:
    """(S,) float64 the scans' times, s (their fusion clock: the site's)."""
    return np.array([fs.scan.t for fs in scans], dtype=np.float64)


def confirmed_rows(scans: Sequence[FusedScan]) -> TrackRows:
    """Every confirmed track of every scan, one row each (its position, site frame)."""
    rows = [(fs.scan.t, tr.track_id, tr.x[:3]) for fs in scans for tr in fs.scan.tracks
            if tr.status == TrackStatus.CONFIRMED and np.all(np.isfinite(tr.x[:3]))]
    if not rows:
        return TrackRows(t=np.zeros(0), track_id=np.zeros(0, dtype=np.int64),
                         pos=np.zeros((0, 3)))
    return TrackRows(t=np.array([r[0] for r in rows]), track_id=np.array([r[1] for r in rows]),
                     pos=np.array([r[2] for r in rows]))


def mot_of_scans(scans: Sequence[FusedScan], truth: Truth) -> tuple[MotMetrics, TrackRows]:
    """The multi-target figures of the scans' confirmed tracks vs `truth` (same frame and
    clock), and the track rows scored."""
    rows = confirmed_rows(scans)
    return compute_mot_metrics(truth, scan_times(scans), rows), rows


def save_mot(out_dir: Path, mot: MotMetrics, step_t: np.ndarray, rows: TrackRows,
             truth: Truth) -> None:
    """out_dir/mot.npz (module docstring), written atomically."""
    drone = truth.drone if truth.drone is not None else np.zeros(truth.t.size, dtype=np.int64)
    tmp = out_dir / f"mot.tmp{os.getpid()}.npz"
    np.savez_compressed(tmp, t=np.asarray(step_t, dtype=np.float64), gospa=mot.gospa,
                        track_t=rows.t, track_id=rows.track_id, track_pos=rows.pos,
                        truth_t=truth.t, truth_drone=drone, truth_pos=truth.pos,
                        truth_present=truth.present)
    tmp.replace(out_dir / MOT_FILE)


def load_mot(out_dir: Path) -> dict[str, np.ndarray]:
    """The arrays of out_dir/mot.npz."""
    with np.load(out_dir / MOT_FILE) as z:
        return {k: z[k] for k in z.files}


def _num(v: float) -> float | None:
    return round(float(v), 4) if np.isfinite(v) else None


def pool_mot(blocks: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One "mot" block from several sessions' `MotMetrics.as_dict()` (module docstring).

    Raises:
        ValueError: no blocks, or blocks of different cut-off or order.
    """
    if not blocks:
        raise ValueError("pool_mot needs at least one session's block")
    if len({(b["cutoff_m"], b["order"]) for b in blocks}) != 1:
        raise ValueError("pool_mot: sessions scored with different cut-offs or orders: "
                         f"{sorted({(b['cutoff_m'], b['order']) for b in blocks})}")
    steps = np.array([b["steps"] for b in blocks], dtype=np.float64)
    n = max(float(steps.sum()), 1.0)

    def mean_of(key: str) -> float | None:
        v = np.array([np.nan if b[key] is None else b[key] for b in blocks], dtype=np.float64)
        ok = np.isfinite(v) & (steps > 0)
        return _num(float((v[ok] * steps[ok]).sum() / steps[ok].sum())) if ok.any() else None

    n_d = max(len(b["E"]) for b in blocks)
    E: list[float | None] = []
    detect: list[float | None] = []
    present: list[int] = []
    switches: list[int] = []
    for i in range(n_d):
        err = hit = pres = 0.0
        sw = 0
        for b in blocks:
            if i >= len(b["E"]):
                continue
            p_i = float(b["present_steps"][i])
            d_i = b["detect"][i]
            hits = 0.0 if d_i is None else d_i * p_i
            if b["E"][i] is not None and hits > 0:
                err += b["E"][i] * hits
            hit += hits
            pres += p_i
            sw += int(b["per_drone_switches"][i]) if i < len(b["per_drone_switches"]) else 0
        E.append(_num(err / hit) if hit > 0 else None)
        detect.append(_num(hit / pres) if pres > 0 else None)
        present.append(int(round(pres)))
        switches.append(sw)
    out: dict[str, Any] = {"cutoff_m": blocks[0]["cutoff_m"], "order": blocks[0]["order"],
                           "alpha": blocks[0]["alpha"], "sessions": len(blocks)}
    out |= {k: mean_of(k) for k in ("gospa_mean", "loc_m2", "missed_m2", "false_m2")}
    out |= {"E": E, "detect": detect, "present_steps": present,
            "per_drone_switches": switches}
    out |= {k: int(sum(int(b[k]) for b in blocks))
            for k in ("false_track_steps", "false_tracks", "id_switches", "id_swap_events",
                      "fragmentations", "steps")}
    out["steps"] = int(n) if steps.sum() else 0
    return out
