"""End to end: a simulated rooftop flight published in real time by `cuas publish` reaches
`cuas run` (separate processes, loopback zenoh); its tracks equal `replay_session` step for step,
and the runner's MAVLink output and SBS-1 feed ([sbs] in site.toml) reach real clients.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from adapters.session import read_session, write_session
from gcs_plugin.cues.geo import track_to_fix
from gcs_plugin.cues.track_publisher import track_from_message
from sim_harness.eval.e2e import compare_with_replay, run_e2e
from sim_harness.eval.replay import replay_session
from sim_harness.world.simulate import SimConfig, simulate_session


@pytest.fixture(scope="module")
def rooftop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = simulate_session(SimConfig(scene="rooftop", duration_s=8.0, seed=11, array_id="rig1"))
    return write_session(s, tmp_path_factory.mktemp("e2e") / "rooftop")


def test_live_tracks_match_replay_step_for_step(rooftop: Path, tmp_path: Path) -> None:
    res = run_e2e(rooftop, tmp_path / "work", speed=1.0, policy="fixed:0.5", mavlink=True,
                  sbs=True)
    assert res.run_rc == 0 and res.publish_rc == [0]
    assert res.publish[0]["chunks"] == 400 and res.publish[0]["frames"] == 8 * 48000
    tot = res.run_counters["totals"] if res.run_counters else {}
    assert tot["received"] == 400 and tot["delivered"] == 400
    for k in ("rejected_total", "gaps", "duplicates", "reordered", "late", "restarts",
              "queue_dropped", "handler_errors", "pipeline_errors", "gap_steps"):
        assert tot[k] == 0, k
    rep = replay_session(rooftop, policy_spec="fixed:0.5", out_dir=tmp_path / "replay")
    cmp = compare_with_replay(res.tracks, rep.steps)
    # live never runs the replay's end-of-stream flush steps; every live step is a replay step
    assert cmp["live_steps"] == tot["steps"] == len(res.tracks)
    assert cmp["compared"] == cmp["live_steps"] >= cmp["replay_steps"] - 3
    assert cmp["missing_in_replay"] == 0 and cmp["localized_mismatch"] == 0
    assert cmp["status_mismatch"] == 0
    assert cmp["max_abs_err_m"] <= 1e-6
    t_ks = [m["t_k"] for m in res.tracks]
    assert t_ks == sorted(t_ks)
    # MAVLink reached the UDP listener: heartbeats always, ADS-B once a track is confirmed
    assert res.mavlink_types.get("HEARTBEAT", 0) >= 5
    assert tot["confirmed_steps"] > 10
    assert res.mavlink_types.get("ADSB_VEHICLE", 0) > 0
    # SBS-1: MSG,3 lines for the confirmed track, at the position of one of its track messages
    pos = [r for r in res.sbs if r["type"] == "3"]
    assert len(pos) >= 3
    assert {r["hex"] for r in res.sbs} == {f"{a['ICAO_address']:06X}" for a in res.adsb}
    site = read_session(rooftop, load_audio=False).site
    fixes = [track_to_fix(track_from_message(m), site) for m in res.tracks
             if m["status"] == "confirmed"]
    for r in pos:
        lat, lon = float(r["lat"]), float(r["lon"])
        assert min(abs(f.lat_deg - lat) + abs(f.lon_deg - lon) for f in fixes) < 2e-7
