"""No silent overwrite (issue 19 item 7): `--out` of replay, sim, record and eval.

Each command refuses a non-empty `--out` unless `--force` (one line naming the directory
and the flag), never writes into a session directory even with `--force` (the
session's files are left byte for byte), and with `--force` writes over its own
previous output. `cuas eval` resumes its own output without `--force`.
"""

from __future__ import annotations

import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from adapters.output_dir import OUTPUT_MARKER, OutputDirError, prepare_output_dir
from adapters.session import Session, Site, read_session, write_session
from adapters.types import ArrayGeometry, AudioChunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_publisher import MicNodePublisher
from cuas.cli import main
from gcs_plugin.app.cli_record import record
from gcs_plugin.app.config import EXAMPLE_TOML, load_config
from sim_harness.eval.evaluate import is_eval_output

FS = 48000
POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> None:
    """`cuas ARGV` exits 2 with one line `cuas CMD: error: --out ...` holding the needles."""
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"cuas {argv[0]}: error: --out "), err[0]
    for n in needles:
        assert n in err[0], (n, err[0])


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def _recorded_session(d: Path) -> Path:
    """A session `cuas sim` did not write (as `cuas record` or `cuas import` would)."""
    audio = np.zeros((4, FS // 2), np.float32)
    return write_session(Session(ArrayGeometry(POS, FS, "rig1"), audio, "int16", 20.0,
                                 Site("lab", 47.0, 8.0, 400.0), {"name": "recording"}), d)


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("sim") / "s"
    assert main(["sim", "--duration", "2", "--seed", "4", "--out", str(d)]) == 0
    return d


def test_replay_refuses_existing_output_and_session_directories(
        sim_session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rep"
    rep = ["replay", str(sim_session), "--out"]
    assert main([*rep, str(out)]) == 0
    first = _snapshot(out)
    assert "tracks.csv" in first and "cues.tlog" in first and OUTPUT_MARKER in first
    # its own previous output: refused without --force, nothing touched
    _refused(capsys, [*rep, str(out)], str(out), "earlier cuas replay", "--force")
    assert _snapshot(out) == first
    assert main([*rep, str(out), "--force"]) == 0
    assert (out / "tracks.csv").read_bytes().splitlines()[0] == \
        first["tracks.csv"].splitlines()[0]
    # the default SESSION/replay is the same
    assert main(["replay", str(sim_session)]) == 0
    _refused(capsys, ["replay", str(sim_session)], str(sim_session / "replay"), "--force")
    # another session's directory: refused even with --force, left byte for byte
    other = _recorded_session(tmp_path / "other")
    before = _snapshot(other)
    for extra in ([], ["--force"]):
        _refused(capsys, [*rep, str(other), *extra], str(other), "session directory",
                 "--force")
    assert _snapshot(other) == before
    # a directory holding something else: refused, then written beside it with --force
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine\n")
    _refused(capsys, [*rep, str(foreign)], str(foreign), "not empty", "notes.txt", "--force")
    assert not (foreign / "tracks.csv").exists()
    assert main([*rep, str(foreign), "--force"]) == 0
    assert (foreign / "notes.txt").read_text() == "mine\n" and (foreign / "tracks.csv").exists()


def test_sim_overwrites_only_its_own_session_and_only_with_force(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["sim", "--duration", "1", "--seed", "5", "--trajectory", "synthetic:hover"]
    out = tmp_path / "s"
    assert main([*args, "--out", str(out)]) == 0
    first = _snapshot(out)
    _refused(capsys, [*args, "--seed", "6", "--out", str(out)], str(out), "earlier cuas sim",
             "--force")
    assert _snapshot(out) == first
    assert main([*args, "--seed", "6", "--out", str(out), "--force"]) == 0
    assert _snapshot(out)["audio.wav"] != first["audio.wav"]
    assert read_session(out).scene["seed"] == 6
    # a session it did not write: never, not even with --force
    rec = _recorded_session(tmp_path / "rec")
    before = _snapshot(rec)
    for extra in ([], ["--force"]):
        _refused(capsys, [*args, "--out", str(rec), *extra], str(rec), "session directory")
    assert _snapshot(rec) == before


def _site(tmp: Path) -> tuple[Path, str]:
    ep = free_loopback_endpoint()
    doc = tomllib.loads(EXAMPLE_TOML)
    doc.pop("mavlink")
    doc["zenoh"]["listen"] = [ep]
    p = tmp / "site.toml"
    p.write_text(tomli_w.dumps(doc))
    return p, ep


def _record_two_chunks(cfg_path: Path, ep: str, out: Path, value: float, force: bool) -> dict:
    cfg = load_config(cfg_path)
    stop, ready, result = threading.Event(), threading.Event(), {}

    def go() -> None:
        result.update(record(cfg, out, stop, zenoh=ZenohSettings(listen=(ep,)), ready=ready,
                             force=force))

    th = threading.Thread(target=go, daemon=True)
    th.start()
    assert ready.wait(10)
    sess = open_session(ZenohSettings(connect=(ep,)))
    pub = MicNodePublisher(sess, "lab", ArrayGeometry(POS, FS, "rig1"))
    try:
        time.sleep(0.5)
        for i in range(2):
            pub.publish_chunk(AudioChunk("rig1", i, i * 960, time.time_ns(), FS,
                                         np.full((4, 960), value, np.float32)))
        time.sleep(0.8)
    finally:
        stop.set()
        th.join(10)
        pub.close()
        sess.close()
    return result


def test_record_refuses_existing_output_and_adds_beside_it_with_force(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg, ep = _site(tmp_path)
    out = tmp_path / "rec"
    r1 = _record_two_chunks(cfg, ep, out, 0.25, force=False)
    assert [s["dir"] for s in r1["sessions"]] == [str(out / "rig1")]
    first = _snapshot(out / "rig1")
    argv = ["record", "--config", str(cfg), "--duration", "0.2", "--no-progress"]
    _refused(capsys, [*argv, "--out", str(out)], str(out), "earlier cuas record", "--force")
    # with --force into its own output: the new session goes beside the old one
    r2 = _record_two_chunks(cfg, ep, out, 0.5, force=True)
    assert [s["dir"] for s in r2["sessions"]] == [str(out / "rig1.2")]
    assert _snapshot(out / "rig1") == first
    np.testing.assert_array_equal(read_session(out / "rig1.2").audio, 0.5)
    # never into a session directory, even with --force
    _refused(capsys, [*argv, "--out", str(out / "rig1"), "--force"], str(out / "rig1"),
             "session directory")
    assert _snapshot(out / "rig1") == first


def test_eval_refuses_foreign_output_and_resumes_its_own(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["eval", "--benchmark", "rooftop-val", "--quick", "--policies", "constant",
            "--localizers", "classical", "--cache-dir", str(tmp_path / "cache")]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "tracks.csv").write_text("t_k\n")
    t0 = time.monotonic()
    _refused(capsys, [*argv, "--out", str(foreign)], str(foreign), "not empty", "--force")
    assert time.monotonic() - t0 < 5.0  # refused before any session is simulated
    assert not (tmp_path / "cache").exists()
    sess = _recorded_session(tmp_path / "sess")
    _refused(capsys, [*argv, "--out", str(sess), "--force"], str(sess), "session directory")
    # its own output, marked or from before the marker (a benchmark directory with a
    # manifest): resumed without --force; a replay's output is not eval's
    legacy = tmp_path / "legacy"
    (legacy / "rooftop-val-quick" / "runs").mkdir(parents=True)
    (legacy / "rooftop-val-quick" / "manifest.json").write_text("{}")
    assert is_eval_output(legacy)
    assert prepare_output_dir(legacy, "eval", False, resumable=True,
                              is_own=is_eval_output) == legacy
    assert prepare_output_dir(legacy, "eval", False, resumable=True,
                              is_own=is_eval_output) == legacy  # now marked: still resumes
    with pytest.raises(OutputDirError, match="--force"):
        prepare_output_dir(legacy, "replay", False)
    assert not is_eval_output(foreign)
