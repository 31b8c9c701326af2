"""End to end: a simulated rooftop flight published in real time by `cuas publish` reaches
`cuas run` (separate processes, loopback zenoh); its tracks equal `replay_session` step for step.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from adapters.session import write_session
from sim_harness.e2e import compare_with_replay, run_e2e
from sim_harness.replay import replay_session
from sim_harness.simulate import SimConfig, simulate_session


@pytest.fixture(scope="module")
def rooftop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = simulate_session(SimConfig(scene="rooftop", duration_s=8.0, seed=11, array_id="rig1"))
    return write_session(s, tmp_path_factory.mktemp("e2e") / "rooftop")


def test_live_tracks_match_replay_step_for_step(rooftop: Path, tmp_path: Path) -> None:
    res = run_e2e(rooftop, tmp_path / "work", speed=1.0, policy="fixed:0.5", mavlink=True)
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
    if tot["confirmed_steps"] > 0:
        assert res.mavlink_types.get("ADSB_VEHICLE", 0) > 0
