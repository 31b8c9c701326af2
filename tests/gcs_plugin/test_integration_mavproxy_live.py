"""MAVProxy runs the live pipeline: `cuas live site.toml` inside the `cuas` module.

1. Real processes: mavproxy.py (non-interactive, module loaded, `cuas live site.toml`),
   a `cuas publish` process playing a simulated rooftop session on loopback zenoh, and a
   pymavlink listener on MAVProxy's --out reading ADSB_VEHICLE.
2. The module in-process with a minimal MAVProxy state: `cuas stop` and unload join every
   thread the runner started and close the sinks.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from mavlink_helpers import UdpPeer, free_udp_port
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from adapters.session import read_session, write_session
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_publisher import MicNodePublisher
from gcs_plugin.app.mavproxy_cuas import CuasModule
from gcs_plugin.cues.geo import geodetic_to_enu
from sim_harness.eval.e2e import SITE, write_site_toml
from sim_harness.world.simulate import SimConfig, simulate_session

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def rooftop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = simulate_session(SimConfig(scene="rooftop", duration_s=5.0, seed=11, array_id="rig1"))
    return write_session(s, tmp_path_factory.mktemp("mpx") / "rooftop")


def _mavproxy() -> list[str]:
    exe = Path(sys.executable).parent / "mavproxy.py"
    found = exe if exe.is_file() else shutil.which("mavproxy.py")
    assert found, "mavproxy.py is not installed (pip install MAVProxy)"
    return [sys.executable, str(found)]


class _Lines:
    def __init__(self, stream: Any) -> None:
        self.lines: list[str] = []
        self._th = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._th.start()

    def _run(self, stream: Any) -> None:
        for raw in stream:
            self.lines.append(raw.decode(errors="replace").rstrip("\n"))

    def wait_for(self, text: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in ln for ln in self.lines):
                return True
            time.sleep(0.05)
        return False


def test_mavproxy_live_pipeline_sends_adsb_to_outputs(rooftop: Path, tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    elsewhere = UdpPeer()  # [mavlink].url points here; inside MAVProxy it must stay unused
    cfg = write_site_toml(rooftop, tmp_path / "site.toml", endpoint, "fixed:0.5",
                          mavlink_port=elsewhere.port)
    out = UdpPeer()
    env = dict(os.environ, PYTHONUNBUFFERED="1",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    mpx = subprocess.Popen(_mavproxy() + [
        f"--master=udpin:127.0.0.1:{free_udp_port()}", f"--out=udpout:127.0.0.1:{out.port}",
        "--nowait", "--non-interactive",
        f"--cmd=module load gcs_plugin.mavproxy_cuas; cuas live {cfg}"],
        cwd=tmp_path, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT)
    log = _Lines(mpx.stdout)
    pub = None
    exited_on_term = False
    try:
        assert log.wait_for("cuas: live on site", 25.0), "\n".join(log.lines[-30:])
        pub = subprocess.Popen([sys.executable, "-m", "cuas.cli", "publish", str(rooftop),
                                "--config", str(cfg), "--array", "rig1", "--no-progress"],
                               cwd=REPO, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
        _, err = pub.communicate(timeout=20)
        assert pub.returncode == 0, err.decode()
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            out.poll()
            time.sleep(0.05)
            assert mpx.poll() is None, "\n".join(log.lines[-30:])
    finally:
        if pub is not None and pub.poll() is None:
            pub.kill()
            pub.wait(10)
        mpx.terminate()
        try:
            mpx.wait(timeout=15)
            exited_on_term = True
        except subprocess.TimeoutExpired:
            mpx.kill()
            mpx.wait(10)
        elsewhere.poll()
        elsewhere.close()
        out.close()
    text = "\n".join(log.lines)
    assert "Loaded module gcs_plugin.mavproxy_cuas" in text, text
    assert exited_on_term, "MAVProxy did not exit on SIGTERM with the live plugin running"
    adsb = out.of_type("ADSB_VEHICLE")
    assert len(adsb) >= 5, text[-3000:]
    assert {m.ICAO_address for m in adsb} == {0xF0C000} and adsb[0].callsign == "CUAS0001"
    assert all(m.flags & mavlink2.ADSB_FLAGS_SIMULATED for m in adsb)  # [mavlink] simulated
    assert all(m.get_srcSystem() == 200 for m in adsb)
    assert any(h.get_srcSystem() == 200 for h in out.of_type("HEARTBEAT"))
    site = read_session(rooftop, load_audio=False).site
    truth = read_session(rooftop).truth
    assert truth is not None
    for m in adsb:  # the targets are where the simulated drone flies (classical: metres off)
        e, n, u = geodetic_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.altitude * 1e-3, site)
        assert 1.0 < float((e * e + n * n + u * u) ** 0.5) < 500.0
    assert elsewhere.msgs == []


def _mpstate(port: int) -> SimpleNamespace:
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255)
    return SimpleNamespace(command_map={}, completions={}, public_modules={},
                           multi_instance={}, instance_count={}, mav_outputs=[conn])


def test_cuas_stop_and_unload_join_the_runner_threads(rooftop: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = free_loopback_endpoint()
    cfg = write_site_toml(rooftop, tmp_path / "site.toml", endpoint, "fixed:0.5")
    out = UdpPeer()
    mpstate = _mpstate(out.port)
    before = {t.ident for t in threading.enumerate()}
    mod = CuasModule(mpstate)
    mod.cmd_cuas(["live", str(tmp_path / "missing.toml")])
    assert "config file not found" in capsys.readouterr().out
    sess = None
    try:
        mod.cmd_cuas(["live", str(cfg)])
        end = time.monotonic() + 20.0
        while "cuas: live on site" not in capsys.readouterr().out:
            assert time.monotonic() < end, "the live plugin did not start"
            mod.idle_task()
            time.sleep(0.02)
        sess = open_session(ZenohSettings(connect=(endpoint,)))
        s = read_session(rooftop)
        pub = MicNodePublisher(sess, SITE, s.geometry)
        time.sleep(0.5)
        th = threading.Thread(target=pub.play, args=(s.audio[:, : 2 * s.fs],), daemon=True)
        th.start()
        while th.is_alive():
            mod.idle_task()
            time.sleep(0.01)
        pub.close()
        time.sleep(0.3)
        mod.idle_task()
        mod.cmd_cuas(["status"])
        assert "cuas: live, 100 chunks" in capsys.readouterr().out
        mod.cmd_cuas(["stop"])
        said = capsys.readouterr().out
        assert "cuas: live plugin stopped: 100 chunks" in said, said
        left = [t.name for t in threading.enumerate() if t.ident not in before]
        assert not left, f"threads left after stop: {left}"
        mod.cmd_cuas(["live", str(cfg)])  # start again, then unload stops it
        end = time.monotonic() + 20.0
        while "cuas: live on site" not in capsys.readouterr().out:
            assert time.monotonic() < end, "the live plugin did not start again"
            mod.idle_task()
            time.sleep(0.02)
        mod.unload()
        left = [t.name for t in threading.enumerate() if t.ident not in before]
        assert not left, f"threads left after unload: {left}"
    finally:
        mod.unload()
        if sess is not None:
            sess.close()
        mpstate.mav_outputs[0].close()
        out.poll()
        out.close()
    assert len(out.of_type("HEARTBEAT")) >= 1
