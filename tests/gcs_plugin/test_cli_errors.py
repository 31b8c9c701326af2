"""Bad input through the real `cuas` dispatcher: one line `cuas COMMAND: error: PATH: ...`,
exit status 2, no traceback (issue 18 items 5 and 8).

Every broken session is a copy of one small valid session (1 s of noise, 4 mics, truth)
with one part broken. `cuas replay` and `cuas survey` take it as their SESSION; `cuas eval`
meets it in its benchmark cache (`--cache-dir`), where it is refused before any cell runs.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from adapters.arrays import ARRAY_PRESETS
from adapters.session import AUDIO_FILE, META_FILE, TRUTH_FILE, Session, Site, Truth, write_session
from adapters.types import ArrayGeometry
from cuas.cli import main
from gcs_plugin.app.config import EXAMPLE_TOML
from sim_harness.world.benchmarks import get_benchmark, session_name

FS = 48000


def _good(d: Path) -> Path:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 1.0, 0.1)
    truth = Truth(t=t, pos=np.tile([5.0, 3.0, 4.0], (len(t), 1)), present=np.ones(len(t), bool))
    s = Session(geometry=ArrayGeometry(np.array(ARRAY_PRESETS["mmaud-rig"]), FS, "rig1"),
                audio=(0.01 * rng.standard_normal((4, FS))).astype(np.float32),
                sample_format="int16", full_scale_pa=20.0,
                site=Site("lab", 47.3977, 8.5456, 488.0), scene={"name": "noise"}, truth=truth)
    return write_session(s, d)


def _meta(d: Path, edit: Callable[[dict], None]) -> None:
    meta = tomllib.loads((d / META_FILE).read_text())
    edit(meta)
    (d / META_FILE).write_text(tomli_w.dumps(meta))


def _truncate(d: Path) -> None:
    b = (d / AUDIO_FILE).read_bytes()
    (d / AUDIO_FILE).write_bytes(b[: len(b) // 3])


def _nan_truth(d: Path) -> None:
    rows = (d / TRUTH_FILE).read_text().splitlines()
    rows[3] = "0.2,nan,3,4,1"
    (d / TRUTH_FILE).write_text("\n".join(rows) + "\n")


def _not_a_session(d: Path) -> None:
    for part in (META_FILE, AUDIO_FILE, TRUTH_FILE):
        (d / part).unlink()
    (d / "notes.txt").write_text("holiday photos\n")


# name -> (how to break a good session, the file the message names, words it must say)
BROKEN: dict[str, tuple[Callable[[Path], None], str, str]] = {
    "missing meta.toml": (lambda d: (d / META_FILE).unlink(), META_FILE, "missing"),
    "missing audio.wav": (lambda d: (d / AUDIO_FILE).unlink(), AUDIO_FILE, "missing"),
    "truncated audio.wav": (_truncate, AUDIO_FILE, "truncated"),
    "junk audio.wav": (lambda d: (d / AUDIO_FILE).write_bytes(b"GIF89a" + bytes(5000)),
                       AUDIO_FILE, "not a readable audio file"),
    "channel mismatch": (lambda d: _meta(d, lambda m: m["array"]["mic_positions"].pop()),
                         AUDIO_FILE, "has 4 channels, meta.toml lists 3 mics"),
    "NaN in truth.csv": (_nan_truth, TRUTH_FILE, "not a finite number"),
    "fs 0": (lambda d: _meta(d, lambda m: m["array"].update(fs=0)), META_FILE, "fs = 0"),
    "not a session": (_not_a_session, "", "not a session directory"),
}
CACHE_MISSES = ("missing meta.toml", "not a session")
"""In eval's cache these are sessions not simulated yet: it simulates them (not an error)."""


def _broken(root: Path, name: str) -> Path:
    d = _good(root / "s")
    BROKEN[name][0](d)
    return d


def _one_error_line(capsys: pytest.CaptureFixture[str], command: str, where: Path,
                    words: str) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"cuas {command}: error: {where}"), lines[0]
    assert words in lines[0] and "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("name", list(BROKEN))
def test_replay_and_survey_refuse_a_broken_session_in_one_line(
        name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _broken(tmp_path, name)
    where = d / BROKEN[name][1] if BROKEN[name][1] else d
    capsys.readouterr()
    assert main(["replay", str(d), "--out", str(tmp_path / "out")]) == 2
    _one_error_line(capsys, "replay", where, BROKEN[name][2])
    assert main(["survey", str(d), "--air-temp", "20"]) == 2
    _one_error_line(capsys, "survey", where, BROKEN[name][2])


@pytest.mark.parametrize("name", [n for n in BROKEN if n not in CACHE_MISSES])
def test_eval_refuses_a_broken_cached_session_in_one_line(
        name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    names = [session_name(c) for c in get_benchmark("rooftop-val", True)]
    root = tmp_path / "cache" / "rooftop-val-quick"
    d = _broken(tmp_path / "b", name)
    shutil.copytree(d, root / names[0])
    _good(root / names[1])
    capsys.readouterr()
    assert main(["eval", "--benchmark", "rooftop-val", "--quick", "--cache-dir",
                 str(tmp_path / "cache"), "--out", str(tmp_path / "eval"), "--policies",
                 "fixed:1.0", "--localizers", "classical", "--causal-windows"]) == 2
    _one_error_line(capsys, "eval", root / names[0] / BROKEN[name][1], BROKEN[name][2])
    assert not (tmp_path / "eval" / "rooftop-val-quick" / "runs").exists()


def test_as_a_process_one_line_exit_2_and_a_traceback_only_with_debug(tmp_path: Path) -> None:
    d = _broken(tmp_path, "junk audio.wav")
    for argv in (["replay", str(tmp_path)], ["survey", str(d), "--air-temp", "20"],
                 ["replay", str(d), "--no-such-flag"], ["replay", str(d), "--localizer", "x"]):
        r = subprocess.run([sys.executable, "-m", "cuas.cli", *argv],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and r.stdout == "", (argv, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.startswith(f"cuas {argv[0]}: error: "), r.stderr
    r = subprocess.run([sys.executable, "-m", "cuas.cli", "--debug", "survey", str(d),
                        "--air-temp", "20"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "Traceback" in r.stderr and "SessionError" in r.stderr


def _config(tmp_path: Path, ids: list[str]) -> Path:
    doc = tomllib.loads(EXAMPLE_TOML)
    doc["arrays"] = [doc["arrays"][0] | {"id": i} for i in ids]
    path = tmp_path / "site.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


def test_publish_names_the_configured_arrays_and_the_flag(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _good(tmp_path / "s")  # its array is rig1
    cfg = _config(tmp_path, ["north", "south"])
    capsys.readouterr()
    assert main(["publish", str(d), "--config", str(cfg)]) == 2
    line = _one_error_line(capsys, "publish", d, "none of the arrays configured")
    assert "(north, south)" in line and "--array ID" in line
    assert main(["publish", str(d), "--config", str(cfg), "--array", "east"]) == 2
    _one_error_line(capsys, "publish", cfg, "--array 'east' is not configured")
    assert main(["publish", str(_broken(tmp_path / "b", "fs 0")), "--config", str(cfg)]) == 2
    _one_error_line(capsys, "publish", tmp_path / "b" / "s" / META_FILE, "fs = 0")


def test_publish_chooses_the_one_array_or_the_one_named_like_the_session(tmp_path: Path) -> None:
    from gcs_plugin.app.cli_publish import choose_array
    from gcs_plugin.app.config import load_config

    one = load_config(_config(tmp_path, ["rig1"]))
    # one configured array: the session plays as it, whatever its meta.toml calls its array
    assert choose_array(one, None, "mmaud-rig", tmp_path).array_id == "rig1"
    two = load_config(_config(tmp_path, ["north", "south"]))
    assert choose_array(two, None, "south", tmp_path).array_id == "south"
    assert choose_array(two, "north", "south", tmp_path).array_id == "north"
