"""Site sessions (adapters.site_session): round trip, every array a readable session, and the
validation of ids, placements and clocks, with the file and key named."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from adapters.clock import Utc
from adapters.placement import ArrayPlacement
from adapters.session import Session, SessionError, Site, Truth, read_session
from adapters.site_session import (
    SiteSession,
    array_site,
    is_site_session,
    read_site_session,
    site_array_dir,
    write_site_session,
)
from adapters.types import ArrayGeometry

SITE = Site(name="field", lat=47.3977, lon=8.5456, alt_amsl=488.0)
UTC0 = Utc.parse("2026-05-01T10:00:00Z")
PLACEMENTS = (ArrayPlacement("a", 0.0, 0.0, 0.0, 0.0),
              ArrayPlacement("b", 20.0, -3.0, 1.5, 115.0),
              ArrayPlacement("c", 8.0, 17.5, 3.0, 235.0))
MICS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


def _site_truth() -> Truth:
    t = np.arange(20) / 10.0
    pos = np.stack([5.0 + t, 8.0 - 2 * t, 10.0 + 0.5 * t], axis=-1)
    return Truth(t=t, pos=pos, present=t < 1.5)


def _site_session(offsets: dict[str, float] | None = None) -> SiteSession:
    rng = np.random.default_rng(3)
    truth = _site_truth()
    offsets = offsets or {}
    arrays = {}
    for p in PLACEMENTS:
        arrays[p.array_id] = Session(
            geometry=ArrayGeometry(mic_positions=MICS, fs=16000, array_id=p.array_id),
            audio=(0.01 * rng.standard_normal((4, 32000))).astype(np.float32),
            sample_format="float32", full_scale_pa=20.0, site=array_site(SITE, p),
            scene={"name": "synthetic"},
            truth=Truth(t=truth.t, pos=p.to_array(truth.pos), present=truth.present),
            utc_start=UTC0 + offsets.get(p.array_id, 0.0), simulated=True)
    return SiteSession(site=SITE, placements=PLACEMENTS, arrays=arrays, utc_start=UTC0,
                       truth=truth, clock_offsets_s=offsets, scene={"layout": "test"})


def test_round_trip_is_equal_and_every_array_is_a_session(tmp_path: Path) -> None:
    ss = _site_session({"b": 0.020})
    out = write_site_session(ss, tmp_path / "site")
    assert is_site_session(out)
    back = read_site_session(out)
    assert back.site == ss.site and back.placements == ss.placements
    assert back.utc_start == ss.utc_start and dict(back.clock_offsets_s) == {"b": 0.020}
    assert dict(back.scene) == {"layout": "test"}
    assert back.truth is not None and ss.truth is not None
    np.testing.assert_allclose(back.truth.pos, ss.truth.pos, atol=1e-6)
    np.testing.assert_array_equal(back.truth.present, ss.truth.present)
    for p in PLACEMENTS:
        one = read_session(site_array_dir(out, p.array_id))  # a plain single-array session
        assert one.geometry.array_id == p.array_id
        np.testing.assert_array_equal(one.audio, ss.arrays[p.array_id].audio)
        np.testing.assert_array_equal(back.arrays[p.array_id].audio, one.audio)
        assert one.site.yaw_deg == p.yaw_deg
        assert one.utc0 == UTC0 + (0.020 if p.array_id == "b" else 0.0)
        # the array's truth is the site truth in its own frame
        assert one.truth is not None
        np.testing.assert_allclose(one.truth.pos, p.to_array(ss.truth.pos), atol=2e-6)
    assert back.clock_offset_s("b") == 0.020 and back.clock_offset_s("a") == 0.0


def test_a_single_array_session_is_not_a_site_session(tmp_path: Path) -> None:
    out = write_site_session(_site_session(), tmp_path / "site")
    assert not is_site_session(site_array_dir(out, "a"))
    assert not is_site_session(tmp_path / "missing")


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, (old, text[:400])
    path.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize("what, edit, pattern", [
    ("duplicate id", lambda d: _edit(d / "meta.toml", 'id = "c"', 'id = "a"'),
     r"meta\.toml: \[\[arrays\]\] id: ids must be unique, repeated: \['a'\]"),
    ("missing array", lambda d: _edit(d / "meta.toml", 'id = "c"', 'id = "z"'),
     r"meta\.toml: \[\[arrays\]\] id = 'z': no session directory .*arrays/z"),
    ("moved array", lambda d: _edit(d / "meta.toml", "east_m = 20.0", "east_m = 20.5"),
     r"arrays/b/meta\.toml: \[site\] lat/lon/alt_amsl put array 'b' at \(20\.000, -3\.000, "
     r"1\.500\) m .* says \(20\.500, -3\.000, 1\.500\) m \(0\.500 m apart"),
    ("turned array", lambda d: _edit(d / "meta.toml", "yaw_deg = 115.0", "yaw_deg = 116.0"),
     r"arrays/b/meta\.toml: \[site\] yaw_deg = 115\.0, the site's \[\[arrays\]\] placement "
     r"of 'b' says yaw_deg = 116\.0"),
    ("unrecorded clock offset",
     lambda d: _edit(d / "meta.toml", ", clock_offset_s = 0.02", ""),
     r"arrays/b/meta\.toml: \[stream\] utc_start = 2026-05-01T10:00:00\.020000000Z, the "
     r"site's utc_start .* clock_offset_s 0 says 2026-05-01T10:00:00\.000000000Z"),
    ("bad offset", lambda d: _edit(d / "meta.toml", "clock_offset_s = 0.02",
                                   'clock_offset_s = "fast"'),
     r"meta\.toml: \[arrays\]\[1\]\.clock_offset_s = 'fast': expected seconds"),
    ("no utc", lambda d: _edit(d / "meta.toml", "utc_start", "utc_begin"),
     r"meta\.toml: \[stream\] is missing key 'utc_start'"),
    ("bad site", lambda d: _edit(d / "meta.toml", "lat = 47.3977", "lat = 147.0"),
     r"meta\.toml: \[site\] lat = 147\.0: expected a number in \[-90, 90\]"),
    ("bad placement", lambda d: _edit(d / "meta.toml", "north_m = 17.5", 'north_m = "n"'),
     r"meta\.toml: \[arrays\]\[2\]: array placement 'c': north_m = 'n' is not a number"),
    ("broken array", lambda d: (d / "arrays" / "c" / "audio.wav").unlink(),
     r"arrays/c/audio\.wav: missing"),
])
def test_bad_site_sessions_name_the_file_and_key(tmp_path: Path, what: str, edit,
                                                 pattern: str) -> None:
    out = write_site_session(_site_session({"b": 0.020}), tmp_path / "site")
    edit(out)
    with pytest.raises(SessionError) as exc:
        read_site_session(out)
    assert re.search(pattern, str(exc.value)), (what, str(exc.value))


def test_site_session_rejects_mismatched_arrays() -> None:
    ss = _site_session()
    with pytest.raises(ValueError, match=r"placements \['a', 'b', 'c'\] and sessions "
                                         r"\['a', 'b'\] name different arrays"):
        SiteSession(site=SITE, placements=PLACEMENTS,
                    arrays={k: v for k, v in ss.arrays.items() if k != "c"}, utc_start=UTC0)
    with pytest.raises(ValueError, match=r"clock offsets for unknown arrays \['q'\]"):
        SiteSession(site=SITE, placements=PLACEMENTS, arrays=ss.arrays, utc_start=UTC0,
                    clock_offsets_s={"q": 0.1})
    with pytest.raises(KeyError, match="no array 'q'"):
        ss.placement("q")
