"""`cuas run --workers 2`: a zenoh router parent, two worker processes, one JSON line."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import tomli_w

from adapters.types import ArrayGeometry
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_publisher import MicNodePublisher
from gcs_plugin.cues.track_publisher import TrackListener
from sim_harness.bench.live import POS, synthetic_audio

REPO = Path(__file__).resolve().parents[2]


def test_two_workers_run_all_arrays_and_merge_counters(tmp_path: Path) -> None:
    ep = free_loopback_endpoint()
    doc = {"site": {"name": "lab", "lat": 47.0, "lon": 8.0, "alt_amsl": 400.0},
           "zenoh": {"listen": [ep]},
           "arrays": [{"id": f"a{i}", "mic_positions": POS} for i in range(3)],
           "models": {"policy": "fixed:0.5"}}
    cfg = tmp_path / "site.toml"
    cfg.write_text(tomli_w.dumps(doc))
    proc = subprocess.Popen([sys.executable, "-m", "cuas.cli", "run", "--config", str(cfg),
                             "--workers", "2"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "event=ready" in line:
                break
        ready_logs: list[str] = []
        threading.Thread(target=lambda: ready_logs.extend(proc.stderr or []), daemon=True).start()
        sess = open_session(ZenohSettings(connect=(ep,)))
        listener = TrackListener(sess, "lab")
        pubs = [MicNodePublisher(sess, "lab", ArrayGeometry(np.array(POS), 48000, f"a{i}"))
                for i in range(3)]
        time.sleep(0.5)
        audio = synthetic_audio(2.0)
        threads = [threading.Thread(target=p.play, args=(audio,), kwargs={"speed": 2.0})
                   for p in pubs]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        msgs = listener.snapshot()
        for p in pubs:
            p.close()
        listener.close()
        sess.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0
    res = json.loads(out.strip().splitlines()[-1])
    assert res["workers"] == 2 and sorted(res["arrays"]) == ["a0", "a1", "a2"]
    tot = res["totals"]
    assert tot["arrived"] == tot["delivered"] == 3 * 100
    assert tot["steps"] == 3 * 17 and tot["latency_ms"]["n"] == tot["steps"]
    assert {m["array"] for m in msgs} == {"a0", "a1", "a2"} and len(msgs) == tot["steps"]


def test_workers_auto_is_one_process_for_few_arrays_or_a_fused_site_else_one_per_core() -> None:
    from gcs_plugin.app.live import ARRAYS_PER_PROCESS, default_workers

    assert default_workers(1, fused=False, cores=2) == 1
    assert default_workers(ARRAYS_PER_PROCESS, fused=False, cores=2) == 1
    assert default_workers(ARRAYS_PER_PROCESS + 1, fused=False, cores=2) == 2
    assert default_workers(64, fused=False, cores=2) == 2
    assert default_workers(64, fused=False, cores=16) == 64 // ARRAYS_PER_PROCESS
    assert default_workers(64, fused=True, cores=16) == 1
    assert default_workers(3 * ARRAYS_PER_PROCESS, fused=False, cores=1) == 1


def test_workers_argument_takes_a_positive_count_or_auto_and_names_a_bad_value() -> None:
    import argparse

    import pytest

    from gcs_plugin.app.live import workers_arg

    assert workers_arg("auto") == "auto" and workers_arg("3") == 3
    for bad in ("0", "-2", "two"):
        with pytest.raises(argparse.ArgumentTypeError, match=repr(bad) if bad == "two" else bad):
            workers_arg(bad)


def test_arrays_are_balanced_by_pair_count_over_the_workers(tmp_path: Path) -> None:
    from gcs_plugin.app.config import load_config
    from gcs_plugin.app.live import balance_arrays

    def ring(m: int) -> list[list[float]]:
        ang = np.linspace(0, 2 * np.pi, m, endpoint=False)
        return [[float(np.cos(a)), float(np.sin(a)), 0.1 * (k % 2)] for k, a in enumerate(ang)]

    def site(mics: list[int]) -> list:
        path = tmp_path / f"site{len(mics)}-{sum(mics)}.toml"
        path.write_text(tomli_w.dumps({
            "site": {"name": "lab", "lat": 47.0, "lon": 8.0, "alt_amsl": 400.0},
            "arrays": [{"id": f"a{i}", "mic_positions": ring(m)} for i, m in enumerate(mics)]}))
        return list(load_config(path).arrays)

    parts = balance_arrays(site([4] * 5), 2)
    assert [[a.array_id for a in p] for p in parts] == [["a0", "a2", "a4"], ["a1", "a3"]]
    parts = balance_arrays(site([16, 4, 4, 4, 8]), 2)  # 120, 6, 6, 6, 28 pairs
    assert [a.array_id for a in parts[0]] == ["a0"]
    assert sorted(a.array_id for a in parts[1]) == ["a1", "a2", "a3", "a4"]
