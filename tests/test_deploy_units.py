"""deploy/'s systemd units: `systemd-analyze verify` accepts them (with ExecStart pointed at
this venv's `cuas`; skipped where systemd-analyze is missing), they restart on failure
but not on exit status 2 (a bad config), and their command lines, with the unit's
variables expanded, are ones `cuas` accepts."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNITS = ["cuas-capture@.service", "cuas-run.service"]


def _service(unit: str) -> dict[str, str]:
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string((REPO / "deploy" / unit).read_text())
    return dict(cp["Service"])


@pytest.mark.parametrize("unit", UNITS)
def test_unit_restarts_on_failure_as_a_dedicated_user(unit: str) -> None:
    s = _service(unit)
    assert s["Restart"] == "on-failure" and float(s["RestartSec"]) > 0
    assert s["RestartPreventExitStatus"] == "2" and s["User"] == "cuas"
    assert "--config ${CUAS_CONFIG}" in s["ExecStart"]
    assert "Environment" in s


@pytest.mark.parametrize("unit", UNITS)
def test_unit_command_line_is_one_cuas_accepts(unit: str, tmp_path: Path) -> None:
    cmd = _service(unit)["ExecStart"].replace("%i", "rig1")
    cmd = cmd.replace("${CUAS_CONFIG}", str(tmp_path / "site.toml"))
    argv = shlex.split(cmd.replace("$CUAS_CAPTURE_ARGS", "").replace("$CUAS_RUN_ARGS", ""))
    assert argv[0] == "/opt/cuas/venv/bin/cuas"
    r = subprocess.run([sys.executable, "-m", "cuas.cli", *argv[1:], "--help"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.parametrize("unit", UNITS)
def test_systemd_analyze_verifies_the_unit(unit: str, tmp_path: Path) -> None:
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed")
    text = (REPO / "deploy" / unit).read_text()
    cuas = Path(sys.executable).parent / "cuas"
    name = unit.replace("@.", "@rig1.")
    (tmp_path / name).write_text(text.replace("/opt/cuas/venv/bin/cuas", str(cuas)))
    r = subprocess.run(["systemd-analyze", "verify", str(tmp_path / name)],
                       capture_output=True, text=True, timeout=60)
    complaints = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 0 and not complaints, complaints
