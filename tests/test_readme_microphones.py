"""README "Use your own microphones" and "Replay a field recording", run as printed.

- The UMA-16 site.toml between `mics-site:begin/end` loads, and its array is the
  `uma16` preset (16 mics, 48 kHz).
- The `mics:begin/end` lines run under `jackd -d dummy` with 16 capture ports (no
  UMA-16 here): `cuas devices` lists JACK's `system` input with 16 channels; `cuas
  run` and `cuas capture` run as printed except that `--device UMA16` becomes
  `--device system` (the JACK device), capture gets `--duration 3` and run is stopped
  with SIGTERM after it, and the zenoh port is a free one. `cuas run` receives the
  node's chunks with no geometry mismatch.
- The `field:begin/end` lines run as printed in a fresh directory (venv's `cuas` first
  on the PATH): the imported session replays to a metrics row and tracks.csv.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from adapters.arrays import PRESETS
from adapters.zenoh_config import free_loopback_endpoint
from gcs_plugin.app.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parent / "gcs_plugin"))
from jack_helpers import drain, jack_dummy_server, wait_and_read, wait_for_line  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _block(name: str, lang: str) -> str:
    m = re.search(rf"<!-- {name}:begin.*?-->\s*```{lang}\n(.*?)```\s*<!-- {name}:end -->",
                  (REPO / "README.md").read_text(), re.S)
    assert m, f"README.md has no {name}:begin ... {name}:end block"
    return m.group(1)


def _lines(name: str) -> list[str]:
    lines = [ln.split("  #")[0].rstrip() for ln in _block(name, "sh").splitlines()]
    return [ln for ln in lines if ln and not ln.startswith("#")]


def test_readme_uma16_site_toml_is_the_uma16_preset(tmp_path: Path) -> None:
    (tmp_path / "site.toml").write_text(_block("mics-site", "toml"))
    cfg = load_config(tmp_path / "site.toml")
    a = cfg.array("uma16")
    assert a.geometry is not None and a.geometry.fs == 48000
    np.testing.assert_array_equal(a.geometry.mic_positions, PRESETS["uma16"].mic_positions)


def test_readme_microphone_lines_run_under_jack(tmp_path: Path) -> None:
    lines = _lines("mics")
    assert [ln.split()[1] for ln in lines] == ["devices", "run", "capture"]
    assert lines[1].endswith("&") and "--device UMA16" in lines[2]
    site = _block("mics-site", "toml").replace("tcp/127.0.0.1:7447", free_loopback_endpoint())
    (tmp_path / "site.toml").write_text(site)
    bindir = Path(sys.executable).parent
    run_cmd = shlex.split(lines[1].rstrip("&"))
    cap_cmd = shlex.split(lines[2].replace("--device UMA16", "--device system"))
    cap_cmd += ["--duration", "3", "--block-frames", "1024"]
    run_lines: list[str] = []
    run = None
    with jack_dummy_server(48000, 1024, 16):  # sets JACK_DEFAULT_SERVER for the children
        env = os.environ | {"PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"}
        try:
            dev = subprocess.run(shlex.split(lines[0]), cwd=tmp_path, env=env,
                                 capture_output=True, text=True, timeout=60)
            assert dev.returncode == 0, dev.stderr[-2000:]
            rows = [r.split() for r in dev.stdout.splitlines()[1:]]
            assert any(r[1] == "16" and r[-1] == "system" for r in rows), dev.stdout
            run = subprocess.Popen(run_cmd, cwd=tmp_path, env=env, text=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            wait_for_line(run, "event=ready", 60, run_lines)
            run_drain = drain(run, run_lines)
            cap = subprocess.run(cap_cmd, cwd=tmp_path, env=env, capture_output=True,
                                 text=True, timeout=90)
            assert cap.returncode == 0, cap.stderr[-3000:]
            time.sleep(1.0)
            run.send_signal(signal.SIGTERM)
            run_out = wait_and_read(run, run_drain, 60)
            assert run.returncode == 0, "".join(run_lines)[-3000:]
        finally:
            if run is not None and run.poll() is None:
                run.kill()
                run.wait(5)
    captured = json.loads(cap.stdout.strip().splitlines()[-1])
    assert captured["array"] == "uma16" and captured["chunks"] >= 100, captured
    rig = [json.loads(ln) for ln in run_out.splitlines() if ln.startswith("{")][-1]
    rig = rig["arrays"]["uma16"]
    assert rig["delivered"] >= 100 and rig["geometry_mismatch"] == 0, rig


def test_readme_field_recording_lines_run_as_printed(tmp_path: Path) -> None:
    lines = _lines("field")
    assert [ln.split()[1] for ln in lines] == ["sim", "import", "replay"]
    env = os.environ | {"PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", "\n".join(lines)], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    said = r.stdout + r.stderr
    assert "wrote sessions/day1" in said and "16 mics (uma16)" in said, said[-3000:]
    table = [ln.split() for ln in r.stdout.splitlines()]
    head = next(t for t in table if t[:1] == ["run"])
    row = next(t for t in table if t[:1] == ["day1"])
    assert int(row[head.index("steps")]) >= 30, r.stdout
    assert (tmp_path / "out/day1/tracks.csv").stat().st_size > 0
