"""The bench's small tools: py-spy profile summary (sim_harness.bench.profile_top) and the
live bench's RSS flatness (sim_harness.bench.live.rss_flatness), on hand-computed inputs."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

from sim_harness.bench.live import rss_flatness
from sim_harness.bench.profile_top import top_entries

RAW = [
    "main (cuas/cli.py:10);Pipeline.push (gcs_plugin/loop/pipeline.py:211);"
    "probe_cues (gcs_plugin/acoustic/aacs.py:300);c2r (scipy/fft/basic.py:12) 6",
    "main (cuas/cli.py:10);Pipeline.push (gcs_plugin/loop/pipeline.py:212);"
    "localize (gcs_plugin/acoustic/localizer.py:380) 3",
    "main (cuas/cli.py:11);read_session (adapters/session.py:40) 11",
    "not a stack line",
]


def test_top_entries_merge_lines_per_function_and_filter_by_a_frame_on_the_stack() -> None:
    total, inc, slf = top_entries(RAW)
    assert total == 20
    assert dict(inc)["main (cli.py)"] == 20 and dict(inc)["Pipeline.push (pipeline.py)"] == 9
    assert slf[0] == ("read_session (session.py)", 11)
    total, inc, slf = top_entries(RAW, under="Pipeline.push")
    assert total == 9 and "main (cli.py)" not in dict(inc)
    assert dict(slf) == {"c2r (basic.py)": 6, "localize (localizer.py)": 3}


def test_profile_top_prints_percent_tables_and_names_a_missing_file(tmp_path: Path) -> None:
    raw = tmp_path / "raw.txt"
    raw.write_text("\n".join(RAW) + "\n")
    cmd = [sys.executable, "-m", "sim_harness.bench.profile_top"]
    out = subprocess.run(cmd + [str(raw), "--under", "Pipeline.push"], capture_output=True,
                         text=True, check=True).stdout
    assert "9 samples" in out and "| 66.7 | `c2r (basic.py)` |" in out
    bad = subprocess.run(cmd + [str(tmp_path / "none.txt")], capture_output=True, text=True)
    assert bad.returncode == 2 and "none.txt does not exist" in bad.stderr


def test_rss_flatness_is_the_spread_of_the_last_seconds() -> None:
    samples = [(0.0, 100.0), (10.0, 200.0), (20.0, 200.0), (30.0, 210.0)]
    assert rss_flatness(samples, last_s=25.0) == 0.05  # 200..210 over 10..30 s
    assert rss_flatness(samples, last_s=40.0) == 1.1
    assert math.isnan(rss_flatness(samples[:1], last_s=10.0))
    assert math.isnan(rss_flatness([], last_s=10.0))
