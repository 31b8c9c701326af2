"""`cuas replay SITE_SESSION`: every array's loop, then the fusion, on a short triangle-3 site."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from cuas.cli import main
from gcs_plugin.cues.tracks_csv import TRACKS_HEADER
from sim_harness.eval.metrics import CUE_METRIC_KEYS, METRIC_KEYS
from sim_harness.eval.site_replay import replay_site
from sim_harness.world.benchmarks import ABSENT_MACHINERY
from sim_harness.world.layouts import get_layout
from sim_harness.world.simulate import SimConfig
from sim_harness.world.site_sim import write_simulated_site

SHORT = SimConfig(scene="rooftop", drone="avata", trajectory="mmaud:Avata", start_s=40.0,
                  duration_s=6.0, seed=4)


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_simulated_site(SHORT, get_layout("triangle-3"),
                                tmp_path_factory.mktemp("site") / "tri3")


def rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        return list(r.fieldnames or []), list(r)


def test_site_replay_writes_the_fused_and_every_array_and_beats_the_best_array(
        site: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["replay", str(site), "--policy", "fixed:0.23", "--localizer", "classical",
                 "--out", str(out), "--metrics-json", str(tmp_path / "m.json")]) == 0
    header, fused = rows(out / "tracks.csv")
    assert header == TRACKS_HEADER
    for a in ("a", "b", "c"):
        h, arr = rows(out / "arrays" / a / "tracks.csv")
        assert h == TRACKS_HEADER and len(arr) == 59  # steps 0.1 .. 5.9 s
    assert (out / "cues.tlog").stat().st_size > 0
    assert len(fused) == 59  # one scan per step
    doc = json.loads((tmp_path / "m.json").read_text())
    for k in (*METRIC_KEYS, *CUE_METRIC_KEYS, "NEES_mean", "NEES_in95", "confirmed_tracks"):
        assert k in doc, k
    assert set(doc["arrays"]) == {"a", "b", "c"}
    best = min(m["E"] for m in doc["arrays"].values())
    assert doc["E"] < best, (doc["E"], best)
    # the fused track is in the site frame: its rows' truth is the site truth
    gt = np.array([[float(r[k]) for k in ("x_gt", "y_gt", "z_gt")] for r in fused])
    est = np.array([[float(r[k]) for k in ("x_hat", "y_hat", "z_hat")] for r in fused])
    ok = np.all(np.isfinite(est), axis=1)
    assert ok.sum() > 40
    assert np.mean(np.linalg.norm(est[ok] - gt[ok], axis=1)) == pytest.approx(doc["E"], rel=1e-3)


def test_one_array_of_a_site_is_that_array_alone(site: Path, tmp_path: Path) -> None:
    res = replay_site(site, "fixed:0.23", "classical", arrays=["a"], out_dir=tmp_path / "o")
    assert sorted(p.name for p in (tmp_path / "o" / "arrays").iterdir()) == ["a"]
    assert set(res.arrays) == {"a"} and len(res.steps) == len(res.arrays["a"].steps)
    assert all({m.array_id for m in fs.measurements} <= {"a"} for fs in res.scans)
    alone = res.arrays["a"]
    # every localized step of array a is a measurement of its scan
    assert sum(len(fs.measurements) for fs in res.scans) == sum(s.localized
                                                                for s in alone.steps)
    assert res.metrics is not None and alone.metrics is not None
    # the fused estimate of one array is its filtered track: metres, like the array's own
    # raw estimate (loudness range), not the decimetres of crossing bearings
    assert 0.5 * alone.metrics.E < res.metrics.E < 1.5 * alone.metrics.E, \
        (res.metrics.E, alone.metrics.E)


def test_unknown_array_and_single_session_arrays_are_refused(
        site: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="the site has arrays a, b, c"):
        replay_site(site, arrays=["z"], out_dir=tmp_path / "o")
    assert main(["replay", str(site / "arrays" / "a"), "--arrays", "a", "--out",
                 str(tmp_path / "o2")]) != 0
    assert "is a single-array session, not a site session" in capsys.readouterr().err


def test_a_drone_absent_site_confirms_no_track(tmp_path: Path) -> None:
    """No drone (rooftop ambient, wind and the machinery of rooftop-absent-tri3): the
    fused replay of the three arrays never confirms a track and cues nothing."""
    cfg = SimConfig(trajectory="none", drone="mavic2", duration_s=8.0, seed=221,
                    scene_overrides=ABSENT_MACHINERY)
    site = write_simulated_site(cfg, get_layout("triangle-3"), tmp_path / "absent")
    res = replay_site(site, "fixed:0.23", "classical", out_dir=tmp_path / "out")
    assert res.extra["confirmed_tracks"] == 0
    assert len(res.scans) >= 70  # the replay ran: a scan per step
    doc = res.as_dict()
    assert doc.get("false_cue_s", 0.0) == 0.0
