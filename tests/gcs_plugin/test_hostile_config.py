"""Hostile site.toml values: each refused by `cuas config check` (a real process) in one
line with exit 2, and the range checks of the parser."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from gcs_plugin.app.config import DEFAULT_MAX_MICS, EXAMPLE_TOML, load_config, parse_config

REPO = Path(__file__).resolve().parents[2]


def _check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cuas.cli", "config", "check", str(path)],
                          capture_output=True, text=True, cwd=REPO, timeout=60)


def _refused_in_one_line(path: Path, *words: str) -> str:
    r = _check(path)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cuas config: error: "), r.stderr
    assert len(lines[0]) < 400, lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def _mics(n: int) -> str:
    return ", ".join(f"[{0.01 * i:.2f}, {0.02 * (i % 5):.2f}, {0.001 * (i % 7):.3f}]"
                     for i in range(n))


def test_1000_microphones_are_refused(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text(EXAMPLE_TOML.replace('preset = "mmaud-rig"', f"mic_positions = [{_mics(1000)}]"))
    _refused_in_one_line(p, "[arrays][0].mic_positions", "1000 mics", "max_mics = 64")


def test_a_400_digit_latitude_is_refused(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text(EXAMPLE_TOML.replace("lat = 47.3977", "lat = " + "4" * 400))
    _refused_in_one_line(p, "[site].lat", "expected a number in [-90, 90]")


def test_a_value_nested_3000_arrays_deep_is_refused(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text(EXAMPLE_TOML + "\n[log]\ntracks_csv = " + "[" * 3000 + "]" * 3000 + "\n")
    _refused_in_one_line(p, "nested too deeply")


def test_an_oversized_file_is_refused_before_parsing(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text(EXAMPLE_TOML + "#" * (2 << 20) + "\n")
    _refused_in_one_line(p, "bytes, a site.toml may have at most")


def _doc() -> dict[str, Any]:
    return tomllib.loads(EXAMPLE_TOML)


def test_the_mic_cap_is_configurable_up_to_the_wire_limit(tmp_path):
    d = _doc()
    a = d["arrays"][0]
    del a["preset"]
    a["mic_positions"] = tomllib.loads(f"m = [{_mics(100)}]")["m"]
    with pytest.raises(ValueError, match=r"100 mics, at most max_mics = 64"):
        parse_config(d)
    a["max_mics"] = 128
    cfg = parse_config(d)
    assert cfg.arrays[0].geometry.n_mics == 100 and cfg.arrays[0].max_mics == 128
    a["max_mics"] = 257
    with pytest.raises(ValueError, match=r"max_mics = 257: expected an integer 3\.\.256"):
        parse_config(d)
    assert parse_config(_doc()).arrays[0].max_mics == DEFAULT_MAX_MICS == 64
    d = _doc()
    d["arrays"][0]["max_mics"] = 3  # the example's preset has 4
    with pytest.raises(ValueError, match=r"\[arrays\]\[0\]\.preset: 4 mics, at most max_mics = 3"):
        parse_config(d)


def _set(path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    d = _doc()
    t: Any = d
    for k in path[:-1]:
        t = t[k]
    t[path[-1]] = value
    return d


@pytest.mark.parametrize(("path", "value", "message"), [
    (("site", "lat"), 999, r"\[site\]\.lat = 999: expected a number in \[-90, 90\]"),
    (("site", "lon"), -181.0, r"\[site\]\.lon = -181\.0: expected"),
    (("site", "alt_amsl"), float("inf"), r"\[site\]\.alt_amsl = inf"),
    (("site", "yaw_deg"), float("nan"), r"\[site\]\.yaw_deg = nan"),
    (("site", "lon"), 10 ** 400, r"\[site\]\.lon = 1000.*\(401 characters\)"),
    (("arrays", 0, "fs"), 0, r"\[arrays\]\[0\]\.fs = 0"),
    (("arrays", 0, "fs"), 10 ** 400, r"\[arrays\]\[0\]\.fs = .*characters\)"),
    (("arrays", 0, "full_scale_pa"), -1.0, r"full_scale_pa = -1\.0"),
    (("arrays", 0, "lat"), 91, r"\[arrays\]\[0\]\.lat = 91"),
    (("arrays", 0, "max_mics"), 2, r"max_mics = 2: expected an integer 3\.\.256"),
    (("arrays", 0, "channels"), [0, 1, 2, 300], r"channels = .*0\.\.255"),
    (("models", "step_rate_hz"), 1e9, r"\[models\]\.step_rate_hz = 1000000000\.0"),
    (("sbs",), {"port": 70000}, r"\[sbs\]\.port = 70000"),
    (("mavlink", "source_system"), 10 ** 400, r"source_system = .*too large an integer"),
    (("mavlink", "adsb_rate_hz"), 10 ** 400, r"adsb_rate_hz = .*too large a number"),
    (("mavlink", "vehicle_sysid"), 0, r"vehicle_sysid must be an integer in \[1, 255\]"),
    (("mavlink", "vehicle_address"), "a b", r"vehicle_address must be HOST or HOST:PORT"),
    (("cameras",), [{"name": "c", "lat": 10 ** 400, "lon": 0, "alt_amsl": 0}],
     r"\[\[cameras\]\]\[0\]\.lat = .*too large a number"),
    (("log", "other"), 1, r"\[log\]: unknown key"),
])
def test_out_of_range_values_are_named(path, value, message):
    d = _set(path, value) if path[0] != "log" else _doc() | {"log": {"other": 1}}
    with pytest.raises(ValueError, match=message) as exc:
        parse_config(d)
    assert "\n" not in str(exc.value) and len(str(exc.value)) < 300


def test_mic_positions_out_of_range_or_shared(tmp_path):
    for rows, message in [([[0, 0, 0], [1, 0, 0], [1e6, 0, 0]], r"<= 10000 m"),
                          ([[0, 0, 0], [1, 0, 0], [1, 0, 0]], "share a position"),
                          ([[0, 0, 0], [1, 0, 0]], "at least 3"),
                          ([[0, 0, 10 ** 400], [1, 0, 0], [0, 1, 0]], "a list of")]:
        d = _doc()
        del d["arrays"][0]["preset"]
        d["arrays"][0]["mic_positions"] = rows
        with pytest.raises(ValueError, match=message):
            parse_config(d)
        p = tmp_path / "s.toml"
        p.write_text(tomli_w.dumps(d))
        with pytest.raises(ValueError, match=message):
            load_config(p)
