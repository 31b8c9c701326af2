"""Array presets: the numbers of each cited source, custom geometry files, and that the
classical localizer finds the direction with every real array (anechoic `cuas sim`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from adapters.arrays import (
    ARRAY_PRESETS,
    PRESETS,
    SIMULATOR_PRESETS,
    get_preset,
    load_geometry_file,
    resolve_array,
)
from adapters.session import read_session
from adapters.types import ArrayGeometry
from cuas.cli import main as cuas
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer
from sim_harness.world.acoustics import speed_of_sound
from sim_harness.world.scenes import get_scene

REAL = sorted(set(PRESETS) - set(SIMULATOR_PRESETS))
ROOT = Path(__file__).resolve().parents[2]


def test_the_real_arrays_are_there_and_the_simulator_presets_kept() -> None:
    assert set(REAL) == {"uma16", "respeaker-usb", "respeaker-4mic-pi", "respeaker-6mic"}
    for name in ("mmaud-rig", "compact-4", "distributed-4"):
        assert name in ARRAY_PRESETS and PRESETS[name].fs is None


def test_uma16_matches_acoular_minidsp_uma_16_xml() -> None:
    p = get_preset("uma16")
    # acoular/xml/minidsp_uma-16.xml (after 24.03), Points 1..16, metres
    want = [(0.021, -0.063), (0.063, -0.063), (0.021, -0.021), (0.063, -0.021),
            (0.021, 0.021), (0.063, 0.021), (0.021, 0.063), (0.063, 0.063),
            (-0.063, 0.063), (-0.021, 0.063), (-0.063, 0.021), (-0.021, 0.021),
            (-0.063, -0.021), (-0.021, -0.021), (-0.063, -0.063), (-0.021, -0.063)]
    np.testing.assert_allclose(p.mic_positions[:, :2], want, atol=1e-12)
    assert np.all(p.mic_positions[:, 2] == 0)
    assert (p.fs, p.device_channels, p.channels) == (48000, 16, tuple(range(16)))
    # 4 x 4 grid of 42 mm pitch: 178 mm diagonal aperture
    d = np.linalg.norm(p.mic_positions[:, None] - p.mic_positions[None], axis=-1)
    assert np.isclose(np.min(d[d > 0]), 0.042) and np.isclose(d.max(), 0.126 * np.sqrt(2))


def test_respeaker_usb_matches_odas_and_the_6_channel_firmware_map() -> None:
    p = get_preset("respeaker-usb")
    # odas respeaker_usb_4_mic_array.cfg, mics 2..5
    np.testing.assert_allclose(p.mic_positions, [[-0.032, 0, 0], [0, -0.032, 0],
                                                 [0.032, 0, 0], [0, 0.032, 0]], atol=1e-9)
    # usb_4_mic_array README: 0 processed, 1-4 raw mic 1-4, 5 playback
    assert (p.fs, p.device_channels, p.channels) == (16000, 6, (1, 2, 3, 4))


def test_respeaker_4mic_pi_matches_odas() -> None:
    p = get_preset("respeaker-4mic-pi")
    np.testing.assert_allclose(p.mic_positions, [[-0.0405, 0, 0], [0, 0.0405, 0],
                                                 [0.0405, 0, 0], [0, -0.0405, 0]], atol=1e-9)
    assert (p.fs, p.device_channels, p.channels) == (16000, 4, (0, 1, 2, 3))
    # respeaker/mic_array: MIC_DISTANCE_4 = 0.08127 m between opposite mics
    assert abs(np.linalg.norm(p.mic_positions[0] - p.mic_positions[2]) - 0.08127) < 0.001


def test_respeaker_6mic_matches_odas_and_seeed_voicecard() -> None:
    p = get_preset("respeaker-6mic")
    np.testing.assert_allclose(p.mic_positions, [
        [-0.0232, 0.0401, 0], [-0.0463, 0, 0], [-0.0232, -0.0401, 0], [0.0232, -0.0401, 0],
        [0.0463, 0, 0], [0.0232, 0.0401, 0]], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(p.mic_positions, axis=1), 0.0463, atol=2e-4)
    assert (p.fs, p.device_channels, p.channels) == (16000, 8, (0, 1, 2, 3, 4, 5))


def test_every_real_array_is_planar_and_says_where_it_came_from() -> None:
    for name in REAL:
        p = get_preset(name)
        assert p.planar and p.source and p.n_mics >= 4


def test_custom_needs_a_file_and_a_file_gives_an_array(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="geometry file"):
        get_preset("custom")
    f = tmp_path / "mine.toml"
    f.write_text('fs = 44100\ndevice_channels = 8\nchannels = [2, 3, 4, 7]\n'
                 'mic_positions = [[0.1, 0, 0], [0, 0.1, 0], [-0.1, 0, 0.05], [0, -0.1, 0]]\n')
    p = resolve_array("custom", f)
    assert (p.name, p.fs, p.channels, p.n_mics, p.planar) == ("mine", 44100, (2, 3, 4, 7),
                                                              4, False)
    assert resolve_array("uma16").n_mics == 16


@pytest.mark.parametrize(("body", "match"), [
    ("mic_positions = [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]]\n", "collinear"),
    ("mic_positions = [[0, 0, 0], [0.1, 0, 0]]\n", r"M>=3"),
    ("channels = [0, 0, 1]\nmic_positions = [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]\n",
     "distinct"),
    ("device_channels = 2\nmic_positions = [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]\n",
     "does not exist"),
    ("fs = 0\nmic_positions = [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]\n", "fs = 0"),
    ("mics = 3\n", "unknown key"),
])
def test_bad_geometry_files_are_refused_with_the_reason(tmp_path: Path, body: str,
                                                        match: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(body)
    with pytest.raises(ValueError, match=match):
        load_geometry_file(f)


def _arrival_positions(truth: object, t: np.ndarray, c: float) -> np.ndarray:
    """Truth positions at the emission time of the sound that reaches the array at t."""
    tau = t.copy()
    for _ in range(20):
        tau = t - np.linalg.norm(truth.position_at(tau), axis=1) / c  # type: ignore[attr-defined]
    return truth.position_at(tau)  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", [*REAL, "compact-4", "mmaud-rig"])
def test_classical_azimuth_error_below_2_deg_on_anechoic_cuas_sim(tmp_path: Path,
                                                                  name: str) -> None:
    """A drone circling at 15 m horizontal range, 5 m up (elevation 18 deg), 2.4 m/s.
    Planar arrays: azimuth only (elevation is seen up to its sign, range from level)."""
    preset = get_preset(name)
    fs = preset.fs or 48000
    traj = tmp_path / "circle.csv"
    t = np.arange(0.0, 10.01, 0.1)
    a = 2 * np.pi * t / 40.0
    rows = [f"{ti:.2f},{15 * np.cos(ai):.4f},{15 * np.sin(ai):.4f},5.0\n"
            for ti, ai in zip(t, a, strict=True)]
    traj.write_text("t,x,y,z\n" + "".join(rows))
    out = tmp_path / "s"
    assert cuas(["sim", "--scene", "anechoic", "--array", name, "--trajectory", f"csv:{traj}",
                 "--duration", "10", "--fs", str(fs), "--sample-format", "float32",
                 "--seed", "3", "--out", str(out)]) == 0
    s = read_session(out)
    assert s.geometry.n_mics == preset.n_mics and s.fs == fs
    c = speed_of_sound(get_scene("anechoic").temp_c)
    loc = ClassicalLocalizer(s.geometry, c=c)
    tk = np.arange(0.5, 9.6, 0.25)
    truth = _arrival_positions(s.truth, tk, c)
    errs = []
    for t_k, p_true in zip(tk, truth, strict=True):
        a0, b0 = int((t_k - 0.25) * fs), int((t_k + 0.25) * fs)
        p = loc.localize(s.audio[:, a0:b0], 0.5)
        d = np.degrees(np.arctan2(p[1], p[0]) - np.arctan2(p_true[1], p_true[0]))
        errs.append(abs((d + 180) % 360 - 180))
    med = float(np.median(errs))
    print(f"{name}: median azimuth error {med:.2f} deg over {len(errs)} windows")
    assert med < 2.0


@pytest.mark.parametrize("name", REAL)
def test_the_learned_localizer_refuses_an_array_it_was_not_trained_on(name: str) -> None:
    p = get_preset(name)
    geometry = ArrayGeometry(p.mic_positions, p.fs or 48000, name)
    with pytest.raises(ValueError) as exc:
        OnnxLocalizer(ROOT / "models" / "artifacts" / "localizer.onnx", geometry)
    assert "\n" not in str(exc.value) and name in str(exc.value)
    # at the model's own rate too: then the geometry itself is refused
    geometry48 = ArrayGeometry(p.mic_positions, 48000, name)
    with pytest.raises(ValueError, match="expects M=|trained on"):
        OnnxLocalizer(ROOT / "models" / "artifacts" / "localizer.onnx", geometry48)
