"""A simulated site of two drones (triangle-3, a few seconds of audio), every array replayed
with the multi-source front-end on, fused by SiteFusion: one track per drone, ids kept, no
ghost confirmed."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adapters.site_session import read_site_session, site_array_dir
from gcs_plugin.acoustic.uncertainty import load_uncertainty
from gcs_plugin.types import TrackStatus
from sim_harness.eval.mot_metrics import compute_mot_metrics, track_rows
from sim_harness.eval.replay import replay_session
from sim_harness.eval.site_replay import fuse_arrays
from sim_harness.world.layouts import get_layout
from sim_harness.world.simulate import DroneSpec, SimConfig
from sim_harness.world.site_sim import write_simulated_site

PAIR = SimConfig(scene="rooftop", drone="avata", trajectory="mmaud:Avata", start_s=60.0,
                 duration_s=4.0, seed=7,
                 extra_drones=(DroneSpec(drone="m300", trajectory="mmaud:M300", start_s=60.0,
                                         rotate_deg=20.0),))


def test_two_simulated_drones_on_triangle_3_keep_their_ids_and_no_ghost(tmp_path: Path
                                                                        ) -> None:
    site_dir = write_simulated_site(PAIR, get_layout("triangle-3"), tmp_path / "site")
    site = read_site_session(site_dir, load_audio=False)
    steps = {a: replay_session(site_array_dir(site_dir, a), policy_spec="fixed:0.23",
                               localizer_name="classical", out_dir=tmp_path / a, sinks=[],
                               sources="multi").steps for a in site.array_ids}
    extra = sum(len(s.sources) for ss in steps.values() for s in ss)
    scans = fuse_arrays(steps, {a: site.placement(a) for a in site.array_ids},
                        load_uncertainty("classical"), site.utc_start)
    rows = [(fs.scan.t, t.track_id, tuple(t.x[:3])) for fs in scans for t in fs.scan.tracks
            if t.status == TrackStatus.CONFIRMED]
    step_t = np.array([fs.scan.t for fs in scans])
    assert site.truth is not None
    mot = compute_mot_metrics(site.truth, step_t, track_rows(rows))
    ids = sorted({r[1] for r in rows})
    print(f"extra sources {extra}; confirmed ids {ids}; detect {mot.detect}; "
          f"id switches {mot.id_switches}; false tracks {mot.false_tracks}; "
          f"GOSPA mean {mot.gospa_mean:.2f} m")
    assert extra > 0
    assert len(mot.detect) == 2 and min(mot.detect) >= 0.6  # both drones tracked
    assert mot.id_switches <= 1
    assert not mot.false_tracks
