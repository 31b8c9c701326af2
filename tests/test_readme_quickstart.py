"""The README's live quick start, run as printed: sim, run, publish give confirmed tracks.

The lines between the `quickstart:begin` / `quickstart:end` markers of README.md run in a
fresh directory with the venv's `cuas` first on the PATH, in one bash script, exactly as
a user pastes them. Only the ports of the site.toml that `cuas config example` wrote are
moved to free loopback ports (so that the test does not meet another process on 7447 or
14550); the GCS port is a UDP socket of this test, parsed with pymavlink.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from adapters.zenoh_config import free_loopback_endpoint

REPO = Path(__file__).resolve().parents[1]
BEGIN = re.compile(r"<!-- quickstart:begin.*?-->\s*```sh\n(.*?)```\s*<!-- quickstart:end -->",
                   re.S)


def quickstart_lines() -> list[str]:
    """The quick start's command lines, comments and blank lines left out."""
    m = BEGIN.search((REPO / "README.md").read_text())
    assert m, "README.md has no quickstart:begin ... quickstart:end block"
    lines = [ln.split("  #")[0].rstrip() for ln in m.group(1).splitlines()]
    return [ln for ln in lines if ln and not ln.startswith("#")]


def test_readme_quick_start_confirms_tracks(tmp_path: Path) -> None:
    lines = quickstart_lines()
    assert lines[0] == "cuas config example > site.toml"
    assert [ln.split()[1] for ln in lines[1:]] == ["sim", "run", "publish"]
    assert lines[2].endswith("&")
    env = os.environ | {"PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    subprocess.run(["bash", "-euo", "pipefail", "-c", lines[0]], cwd=tmp_path, env=env,
                   check=True, timeout=60)
    site = (tmp_path / "site.toml").read_text()
    assert "tcp/127.0.0.1:7447" in site and "udpout:127.0.0.1:14550" in site
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    try:
        (tmp_path / "site.toml").write_text(
            site.replace("tcp/127.0.0.1:7447", free_loopback_endpoint())
            .replace("udpout:127.0.0.1:14550", f"udpout:127.0.0.1:{gcs.getsockname()[1]}"))
        script = "\n".join([*lines[1:], "wait"])
        r = subprocess.run(["bash", "-eu", "-c", script], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-3000:]
        datagrams = []
        while True:
            try:
                datagrams.append(gcs.recv(65535))
            except TimeoutError:
                break
    finally:
        gcs.close()
    docs = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    stopped = [d for d in docs if d.get("event") == "stopped"]
    published = [d for d in docs if "chunks" in d]
    assert len(stopped) == 1 and len(published) == 1, r.stdout[-3000:]
    assert published[0]["array"] == "rig1" and published[0]["chunks"] == 750
    rig = stopped[0]["arrays"]["rig1"]
    assert rig["steps"] >= 140 and rig["confirmed_steps"] >= 0.5 * rig["steps"], rig
    assert "status=confirmed" in r.stderr
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    types = [m.get_type() for d in datagrams for m in (parser.parse_buffer(d) or [])]
    assert types.count("ADSB_VEHICLE") >= 10 and "HEARTBEAT" in types
