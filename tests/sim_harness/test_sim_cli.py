"""`cuas sim` through the real dispatcher: same seed -> same bytes; bad input -> exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from adapters.session import read_session
from cuas.cli import main

ARGS = ["sim", "--scene", "rooftop", "--array", "mmaud-rig", "--drone", "phantom4",
        "--trajectory", "mmaud:Phantom4", "--start", "40", "--duration", "1.5"]


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path) -> None:
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        assert main([*ARGS, "--seed", seed, "--out", str(tmp_path / name)]) == 0
    for part in ("meta.toml", "audio.wav", "truth.csv"):
        assert (tmp_path / "a" / part).read_bytes() == (tmp_path / "b" / part).read_bytes()
    audio = [(tmp_path / n / "audio.wav").read_bytes() for n in ("a", "c")]
    assert audio[0] != audio[1]
    s = read_session(tmp_path / "a")
    assert s.duration_s == pytest.approx(1.5)
    assert s.scene["seed"] == 7 and s.scene["trajectory"] == "mmaud:Phantom4"
    assert s.scene["start_s"] == 40.0 and s.scene["tool_version"]
    assert s.truth is not None and len(s.truth.t) == 15


@pytest.mark.parametrize("bad", [
    ["--trajectory", "mmaud:NoSuchDrone"],
    ["--trajectory", "synthetic:loop"],
    ["--trajectory", "csv:/does/not/exist.csv"],
    ["--duration", "-1"],
    ["--start", "9999"],
])
def test_bad_arguments_exit_2_with_one_line(tmp_path: Path, bad: list[str],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    args = ["sim", "--duration", "1", "--seed", "1", "--out", str(tmp_path / "x"), *bad]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("cuas sim: error:")


def test_unknown_choice_is_rejected_by_argparse(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--scene", "moon", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2


def test_spectrogram_command_writes_png(tmp_path: Path) -> None:
    from sim_harness.eval.spectrogram import main as spec_main

    assert main(["sim", "--duration", "2", "--seed", "3", "--trajectory", "synthetic:hover",
                 "--out", str(tmp_path / "s")]) == 0
    png = tmp_path / "spec.png"
    assert spec_main([str(tmp_path / "s"), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert spec_main([str(tmp_path / "missing"), "--out", str(png)]) == 2
