"""`cuas view` in a real browser: headless Chromium (Debian's `chromium`) on the page while
`cuas publish` plays a simulated session and `cuas run` runs, all processes on loopback.

Waits for a confirmed track in the page's track list (DOM), saves a screenshot in the test's
tmp dir (the artifact), checks that the array panel updates (status seq and chunk counter
grow), restarts `cuas run`, publishes again and checks that the page recovers (new status
messages, a confirmed track updated after the restart) without being reloaded. Skips when
/usr/bin/chromium is absent (`make test` installs it as root: SYSPKGS)."""

from __future__ import annotations

import asyncio
import signal
import socket
import subprocess
import time
import tomllib
from pathlib import Path

import pytest
import tomli_w
from cli_helpers import cuas_cmd, cuas_env

from adapters.session import write_session
from adapters.zenoh_config import free_loopback_endpoint
from gcs_plugin.app.view.browser import CHROMIUM, HeadlessPage
from sim_harness.eval.e2e import write_site_toml
from sim_harness.world.simulate import SimConfig, simulate_session

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(not CHROMIUM.is_file(),
                                reason=f"{CHROMIUM} absent (apt-get install chromium)")

CONFIRMED_ROW = "document.querySelector('#tracks tr[data-status=\"confirmed\"]')"


def _start(args: list[str], ready: str, log: Path) -> subprocess.Popen[str]:
    """Start a `cuas` process, its stderr into `log`; wait until a line says `ready`."""
    f = log.open("w")
    p = subprocess.Popen(cuas_cmd(*args), cwd=REPO, env=cuas_env(), stdout=subprocess.DEVNULL,
                         stderr=f, text=True)
    t_end = time.monotonic() + 60.0
    while ready not in log.read_text():
        assert p.poll() is None and time.monotonic() < t_end, log.read_text()[-3000:]
        time.sleep(0.05)
    return p


def _stop(p: subprocess.Popen[str]) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            return p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
    return p.wait(10)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _seq(page: HeadlessPage) -> int:
    return int(await page.evaluate("document.getElementById('array-rig1').dataset.seq"))


def test_the_page_shows_a_confirmed_track_updates_the_panel_and_survives_a_restart(
        tmp_path: Path) -> None:
    t0 = time.monotonic()
    session = write_session(simulate_session(SimConfig(
        scene="anechoic", trajectory="synthetic:hover", duration_s=6.0, seed=5,
        array_id="rig1")), tmp_path / "hover")
    endpoint = free_loopback_endpoint()
    cfg = write_site_toml(session, tmp_path / "site.toml", endpoint)
    doc = tomllib.loads(cfg.read_text())
    doc["status"] = {"rate_hz": 2.0}
    cfg.write_text(tomli_w.dumps(doc))
    port = _free_port()
    publish = cuas_cmd("publish", str(session), "--config", str(cfg), "--no-progress")
    procs: list[subprocess.Popen[str]] = []
    try:
        runner = _start(["run", "--config", str(cfg)], "ready", tmp_path / "run1.log")
        procs.append(runner)
        view = _start(["view", "--config", str(cfg), "--listen", f"127.0.0.1:{port}"],
                      "view_listen", tmp_path / "view.log")
        procs.append(view)

        async def drive() -> dict[str, float]:
            out: dict[str, float] = {}
            async with HeadlessPage(f"http://127.0.0.1:{port}/") as page:
                await page.wait_for("document.getElementById('conn').className === 'ok'", 20)
                pub = subprocess.Popen(publish, cwd=REPO, env=cuas_env(),
                                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                procs.append(pub)  # type: ignore[arg-type]
                await page.wait_for(f"!!{CONFIRMED_ROW}", 30)
                out["confirmed_s"] = time.monotonic() - t0
                row = await page.evaluate(CONFIRMED_ROW + ".innerText")
                assert "rig1-" in row and "confirmed" in row, row
                seq1 = await _seq(page)
                chunks1 = int(await page.evaluate(
                    "document.getElementById('array-rig1').dataset.chunks"))
                await asyncio.sleep(1.5)
                seq2 = await _seq(page)
                chunks2 = int(await page.evaluate(
                    "document.getElementById('array-rig1').dataset.chunks"))
                assert seq2 > seq1 >= 0 and chunks2 > chunks1 > 0, (seq1, seq2, chunks1,
                                                                     chunks2)
                level = await page.evaluate(
                    "document.querySelector('#array-rig1 .v-level').innerText")
                assert float(level) < 0.0, level
                shot = await page.screenshot(tmp_path / "view.png")
                assert shot.stat().st_size > 10_000
                assert await asyncio.to_thread(pub.wait, 60) == 0
                # restart the runner; the page is not reloaded
                assert _stop(runner) == 0
                seq_before = await _seq(page)
                t_restart_ms = await page.evaluate("Date.now()")
                procs.append(_start(["run", "--config", str(cfg)], "ready",
                                    tmp_path / "run2.log"))
                await page.wait_for(f"+document.getElementById('array-rig1').dataset.seq "
                                    f"< {seq_before}", 20)  # the new runner's messages
                pub2 = subprocess.Popen(publish, cwd=REPO, env=cuas_env(),
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                procs.append(pub2)  # type: ignore[arg-type]
                await page.wait_for(
                    "[...document.querySelectorAll('#tracks tr[data-status=\"confirmed\"]')]"
                    f".some(r => +r.dataset.seen > {t_restart_ms})", 30)
                out["recovered_s"] = time.monotonic() - t0
                await page.screenshot(tmp_path / "view_after_restart.png")
                assert await asyncio.to_thread(pub2.wait, 60) == 0
            return out

        times = asyncio.run(drive())
    finally:
        for p in reversed(procs):
            _stop(p)
    print(f"confirmed on the page at {times['confirmed_s']:.1f} s, recovered after the "
          f"restart at {times['recovered_s']:.1f} s, total {time.monotonic() - t0:.1f} s; "
          f"screenshot {tmp_path / 'view.png'}")
