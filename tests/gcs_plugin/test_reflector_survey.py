"""`cuas survey`: the reflecting plane found from audio alone, on simulated sessions whose
plane height the survey is not told."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from adapters.session import read_session, write_session
from cuas.cli import main
from gcs_plugin.acoustic.reflector_survey import survey_reflector
from sim_harness.world.simulate import SimConfig, simulate_session


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("survey")
    base = dict(array="mmaud-rig", drone="mavic2", trajectory="mmaud:Mavic2", start_s=60.0,
                duration_s=8.0, seed=5)
    cfgs = {
        "roof22": SimConfig(scene="rooftop", scene_overrides={"ground_z_m": -2.2}, **base),
        "no_drone": SimConfig(scene="rooftop", **{**base, "trajectory": "none"}),
    }
    return {k: write_session(simulate_session(c), root / k) for k, c in cfgs.items()}


def test_survey_finds_a_plane_it_was_not_told(sessions: dict[str, Path]) -> None:
    s = read_session(sessions["roof22"])
    temp = float(s.scene["scene_params"]["temp_c"])
    res = survey_reflector(s.audio, s.geometry, temp_c=temp)
    assert res.found and res.contrast > 8.0 and res.agreement > 0.5
    assert res.plane_z_m == pytest.approx(-2.2, abs=0.021)
    assert res.site().speed_of_sound_m_s == pytest.approx(331.3 * np.sqrt(1 + temp / 273.15))
    with pytest.raises(ValueError, match="shorter than one window"):
        survey_reflector(s.audio[:, :1000], s.geometry, temp_c=temp)
    with pytest.raises(ValueError, match="shape"):
        survey_reflector(s.audio[:3], s.geometry, temp_c=temp)


def test_survey_cli(sessions: dict[str, Path], tmp_path: Path,
                    capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "survey.json"
    assert main(["survey", str(sessions["roof22"]), "--air-temp", "30", "--json", str(out),
                 "--plot", str(tmp_path / "survey.png")]) == 0
    printed = capsys.readouterr().out
    assert "reflector_z_m = -2.2" in printed and "air_temp_c = 30" in printed
    doc = json.loads(out.read_text())
    assert doc["found"] and len(doc["heights_m"]) == len(doc["height_scores"])
    assert (tmp_path / "survey.png").stat().st_size > 1000
    # nothing heard: the windows disagree, exit 1 and say so
    assert main(["survey", str(sessions["no_drone"]), "--air-temp", "30"]) == 1
    assert "no reflecting plane found" in capsys.readouterr().out
    assert main(["survey", str(tmp_path / "missing"), "--air-temp", "30"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["survey", str(sessions["roof22"]), "--air-temp", "30", "--start", "50"]) == 2
    assert "outside" in capsys.readouterr().err
