"""`cuas replay` on simulated sessions: acceptance of issue 3 (direction, metrics, presence)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from adapters.clock import DEFAULT_SESSION_UTC_START, Utc
from adapters.session import write_session
from cuas.cli import main
from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER
from gcs_plugin.cues.tracks_csv import TRACKS_HEADER
from sim_harness.eval.metrics import CUE_METRIC_KEYS, METRIC_KEYS, direction_error_deg
from sim_harness.eval.replay import replay_session
from sim_harness.world.simulate import SimConfig, simulate_session

STATUSES = {"tentative", "confirmed", "coasting", "deleted", "none"}


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("core_replay")
    cfgs = {
        "anechoic": SimConfig(scene="anechoic", array="mmaud-rig", drone="mavic2",
                              trajectory="mmaud:Mavic2", start_s=30.0, duration_s=10.0, seed=1),
        "rooftop": SimConfig(scene="rooftop", array="mmaud-rig", drone="mavic2",
                             trajectory="mmaud:Mavic2", start_s=60.0, duration_s=10.0, seed=3),
        "none": SimConfig(scene="rooftop", array="mmaud-rig", drone="mavic2", trajectory="none",
                          duration_s=60.0, seed=4),
    }
    return {k: write_session(simulate_session(c), root / k) for k, c in cfgs.items()}


def read_tracks(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        header = next(r)
        rows = [dict(zip(header, row, strict=True)) for row in r]
    return header, rows


def col(rows: list[dict[str, str]], *names: str) -> np.ndarray:
    return np.array([[float(r[n]) for n in names] for r in rows])


def test_anechoic_direction_error_under_two_degrees(sessions: dict[str, Path],
                                                    capsys: pytest.CaptureFixture) -> None:
    sdir = sessions["anechoic"]
    assert main(["replay", str(sdir), "--policy", "fixed:1.0", "--localizer", "classical"]) == 0
    header, rows = read_tracks(sdir / "replay" / "tracks.csv")
    assert header == TRACKS_HEADER
    assert ",".join(header) == ("t_k,W,alpha,Q,D,C_clo,xi_bar,x_hat,y_hat,z_hat,x,y,z,vx,vy,vz,"
                                "t_out,L_i,status,x_gt,y_gt,z_gt,x_cue,y_cue,z_cue,"
                                "utc_k,utc_out")
    assert len(rows) == 99
    # UTC columns: the session's utc_start (cuas sim: 2025-01-01T00:00:00Z) + t_k / t_out
    for r in rows:
        assert Utc.parse(r["utc_k"]).seconds_since(DEFAULT_SESSION_UTC_START) \
            == pytest.approx(float(r["t_k"]), abs=1e-6)
        assert Utc.parse(r["utc_out"]).seconds_since(DEFAULT_SESSION_UTC_START) \
            == pytest.approx(float(r["t_out"]), abs=2e-6)
    assert {r["status"] for r in rows} <= STATUSES
    err = direction_error_deg(col(rows, "x_hat", "y_hat", "z_hat"),
                              col(rows, "x_gt", "y_gt", "z_gt"))
    assert np.median(err) < 2.0
    assert "Dx" in capsys.readouterr().out


def test_rooftop_metrics_table_and_json_and_quick_confirmation(
        sessions: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out, mj = tmp_path / "out", tmp_path / "m.json"
    assert main(["replay", str(sessions["rooftop"]), "--policy", "fixed:1.0", "--out", str(out),
                 "--metrics-json", str(mj)]) == 0
    printed = capsys.readouterr().out
    for name in ("Dx", "Dy", "Dz", "E", "P95", "SR0.3", "SR0.5", "Lw", "Li", "Lt"):
        assert name in printed
    m = json.loads(mj.read_text())
    assert tuple(m) == METRIC_KEYS + CUE_METRIC_KEYS
    for name in ("E_trk", "E_cue", "detect", "false_s"):
        assert name in printed
    assert 0.5 < m["detect"] <= 1.0 and m["false_cue_s"] >= 0.0
    assert m["cue_steps"] > 0 and np.isfinite(m["E_track"]) and np.isfinite(m["E_cue"])
    assert m["steps"] > 90 and m["Lw"] == pytest.approx(1.0, abs=0.05) and m["Li"] > 0
    _, rows = read_tracks(out / "tracks.csv")
    t = col(rows, "t_k")[:, 0]
    confirmed = [float(r["t_k"]) for r in rows if r["status"] == "confirmed"]
    assert confirmed and confirmed[0] - t[0] <= 1.0
    # the appended cue columns: the confirmed track predicted to t_out, nan otherwise
    for r in rows:
        cue = np.array([float(r[c]) for c in ("x_cue", "y_cue", "z_cue")])
        if r["status"] != "confirmed":
            assert np.all(np.isnan(cue))
            continue
        dt = float(r["t_out"]) - float(r["t_k"])
        lead = np.array([float(r[c]) for c in ("x", "y", "z")]) + dt * np.array(
            [float(r[c]) for c in ("vx", "vy", "vz")])
        np.testing.assert_allclose(cue, lead, rtol=1e-4, atol=1e-3)
    assert not (sessions["rooftop"] / "tracks.csv").exists()


def test_no_drone_never_confirms(sessions: dict[str, Path], tmp_path: Path) -> None:
    res = replay_session(sessions["none"], "fixed:1.0", 1.0, "classical", out_dir=tmp_path)
    assert len(res.steps) == 599
    statuses = {s.track.status.value for s in res.steps}
    assert "confirmed" not in statuses and "coasting" not in statuses
    assert res.cue_metrics is not None and res.cue_metrics.false_cue_s == 0.0


def test_replay_bad_input_exits_2(sessions: dict[str, Path], tmp_path: Path,
                                  capsys: pytest.CaptureFixture) -> None:
    assert main(["replay", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["replay", str(sessions["anechoic"]), "--out", str(sessions["anechoic"])]) == 2
    assert "session directory" in capsys.readouterr().err
    # its own --out: the default SESSION/replay holds an earlier test's replay, refused
    # without --force before the policy is looked at (tests/sim_harness/test_no_overwrite.py)
    assert main(["replay", str(sessions["anechoic"]), "--policy", "bogus", "--out",
                 str(tmp_path / "bogus")]) == 2
    assert "unknown policy" in capsys.readouterr().err


def test_localizer_names_say_what_runs(sessions: dict[str, Path], tmp_path: Path,
                                       capsys: pytest.CaptureFixture) -> None:
    # the rooftop session records its roof (1.5 m below the rig) in meta.toml: classical
    # ranges from the level only all the same, classical+refl reads the plane and ranges
    # better; the same session through the CLI gives the library's estimates
    plain = replay_session(sessions["rooftop"], "fixed:1.0", 1.0, "classical",
                           out_dir=tmp_path / "plain")
    refl = replay_session(sessions["rooftop"], "fixed:1.0", 1.0, REFLECTION_LOCALIZER,
                          out_dir=tmp_path / "refl")
    assert plain.metrics is not None and refl.metrics is not None
    assert refl.metrics.E < plain.metrics.E
    assert main(["replay", str(sessions["rooftop"]), "--localizer", "classical",
                 "--out", str(tmp_path / "cli")]) == 0
    _, rows = read_tracks(tmp_path / "cli" / "tracks.csv")
    np.testing.assert_allclose(col(rows, "x_hat", "y_hat", "z_hat"), plain.estimates,
                               rtol=1e-5, atol=1e-5, equal_nan=True)
    # the anechoic scene records no reflecting plane: classical+refl refuses it in one line
    # unless --reflector-z/--air-temp give one
    capsys.readouterr()
    assert main(["replay", str(sessions["anechoic"]), "--localizer", REFLECTION_LOCALIZER,
                 "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "meta.toml: records no reflecting plane" in err[0]
    assert err[0].startswith("cuas replay: error: ")
    assert main(["replay", str(sessions["anechoic"]), "--localizer", REFLECTION_LOCALIZER,
                 "--reflector-z", "-1.5", "--air-temp", "20", "--out", str(tmp_path / "a")]) == 0
    # the old silent switch is gone
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(sessions["anechoic"]), "--reflector", "auto"])
    assert exc.value.code == 2


def test_reflector_flags_bad_input_exits_2(sessions: dict[str, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture) -> None:
    s = str(sessions["rooftop"])
    assert main(["replay", s, "--reflector-z", "-1.5", "--out", str(tmp_path / "o")]) == 2
    assert "go together" in capsys.readouterr().err
    assert main(["replay", s, "--localizer", REFLECTION_LOCALIZER, "--reflector-z", "3",
                 "--air-temp", "20", "--out", str(tmp_path / "o")]) == 2
    assert "below the array" in capsys.readouterr().err
    for loc in ("classical", "onnx"):
        assert main(["replay", s, "--localizer", loc, "--reflector-z", "-1.5", "--air-temp",
                     "20", "--out", str(tmp_path / "o")]) == 2
        assert f"{REFLECTION_LOCALIZER} only" in capsys.readouterr().err
