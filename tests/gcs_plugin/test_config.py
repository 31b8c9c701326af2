"""site.toml parsing, its errors, the example, and what a session opened from it binds."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from adapters.zenoh_config import free_loopback_endpoint, open_session
from gcs_plugin.app.config import EXAMPLE_TOML, load_config, parse_config

REPO = Path(__file__).resolve().parents[2]


def _doc() -> dict[str, Any]:
    return tomllib.loads(EXAMPLE_TOML)


def test_example_parses_and_binds_loopback_only() -> None:
    cfg = parse_config(_doc(), "example")
    assert cfg.site.name == "lab" and cfg.zenoh.mode == "peer"
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",) and not cfg.zenoh.multicast_scouting
    assert cfg.zenoh.loopback_only()
    a = cfg.array("rig1")
    assert a.geometry is not None and a.geometry.n_mics == 4 and a.fs == 48000
    assert a.site == cfg.site
    assert cfg.mavlink is not None and cfg.mavlink.url.startswith("udpout:127.0.0.1")
    node = cfg.zenoh.as_node()
    assert node.listen == () and node.connect == ("tcp/127.0.0.1:7447",)


def _listening_sockets(pid: int) -> list[str]:
    """Local addresses of the LISTEN tcp sockets and the bound udp sockets of process `pid`."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/{pid}/net/{proto}") as fh:
            next(fh)
            for line in fh:
                f = line.split()
                if f[9] in inodes and (proto.startswith("udp") or f[3] == "0A"):
                    out.append(f"{proto} {f[1]}")
    return out


def _is_loopback_hex(addr: str) -> bool:
    host = addr.split(" ")[1].split(":")[0]
    if len(host) == 8:  # IPv4, little-endian hex
        return host.endswith("7F")
    return host == "00000000000000000000000001000000"  # ::1


def test_session_from_config_listens_only_on_loopback() -> None:
    doc = _doc()
    doc["zenoh"]["listen"] = [free_loopback_endpoint()]
    cfg = parse_config(doc)
    before = set(_listening_sockets(os.getpid()))
    s = open_session(cfg.zenoh)
    try:
        time.sleep(0.3)
        new = set(_listening_sockets(os.getpid())) - before
        assert new, "the session should listen on its configured endpoint"
        assert all(_is_loopback_hex(a) for a in new), new
        node = open_session(cfg.zenoh.as_node())  # a mic node binds nothing to listen
        time.sleep(0.3)
        newer = set(_listening_sockets(os.getpid())) - before - new
        assert all(_is_loopback_hex(a) for a in newer if a.startswith("tcp")), newer
        assert not [a for a in newer if a.startswith("tcp")]
        node.close()
    finally:
        s.close()


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda d: d["site"].pop("lat"), "[site].lat: missing"),
        (lambda d: d["site"].update(lat=123.0), "[site].lat = 123.0: expected a number in"),
        (lambda d: d["site"].update(name="a/b"), "[site].name"),
        (lambda d: d["zenoh"].update(mode="mesh"), "zenoh mode 'mesh'"),
        (lambda d: d["zenoh"].update(listen=["127.0.0.1:7447"]), "expected 'proto/host:port'"),
        (lambda d: d["zenoh"].update(listen="tcp/127.0.0.1:1"), "[zenoh].listen"),
        (lambda d: d["zenoh"].update(multicast_scouting="no"), "[zenoh].multicast_scouting"),
        (lambda d: d["arrays"][0].update(fs=0), "[arrays][0].fs = 0"),
        (lambda d: d["arrays"][0].update(preset="nope"), "[arrays][0].preset = 'nope'"),
        (lambda d: d["arrays"][0].update(mic_positions=[[0, 0]]), "[arrays][0]: give either"),
        (lambda d: d["arrays"].append(dict(d["arrays"][0])), "ids must be unique"),
        (lambda d: d["arrays"][0].update(sample_format="int8"), "[arrays][0].sample_format"),
        (lambda d: d["arrays"][0].update(colour="red"), "[arrays][0]: unknown key(s) ['colour']"),
        (lambda d: d.pop("arrays"), "[[arrays]]: expected at least one"),
        (lambda d: d["models"].update(localizer="magic"), "[models].localizer = 'magic'"),
        (lambda d: d["models"].update(step_rate_hz=0), "[models].step_rate_hz = 0"),
        (lambda d: d["mavlink"].update(source_system=999), "[mavlink]"),
        (lambda d: d.update(extra={}), "unknown key(s) ['extra']"),
    ],
)
def test_errors_name_key_and_expected_value(edit: Any, needle: str) -> None:
    doc = _doc()
    edit(doc)
    with pytest.raises(ValueError) as ei:
        parse_config(doc, "site.toml")
    assert needle in str(ei.value)
    assert str(ei.value).startswith("site.toml: ")


def test_explicit_geometry_and_own_position(tmp_path: Path) -> None:
    doc = _doc()
    a = doc["arrays"][0]
    del a["preset"]
    a["mic_positions"] = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    a["lat"] = 47.5
    doc["arrays"].append({"id": "rig2"})  # no geometry: from the node's info queryable
    p = tmp_path / "site.toml"
    p.write_text(tomli_w.dumps(doc))
    cfg = load_config(p)
    r1, r2 = cfg.arrays
    assert r1.geometry is not None
    np.testing.assert_array_equal(r1.geometry.mic_positions[1], [1, 0, 0])
    assert r1.site.lat == 47.5 and r1.site.lon == cfg.site.lon
    assert r2.geometry is None and r2.fs is None
    with pytest.raises(ValueError, match="array 'rig3' is not configured"):
        cfg.array("rig3")


def test_load_config_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="cuas config example"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[site\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(bad)


def test_cli_config_example_and_check(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ex = subprocess.run([sys.executable, "-m", "cuas.cli", "config", "example"],
                        cwd=tmp_path, capture_output=True, text=True, env=env, timeout=60)
    assert ex.returncode == 0 and ex.stdout == EXAMPLE_TOML
    p = tmp_path / "site.toml"
    p.write_text(ex.stdout)
    ok = subprocess.run([sys.executable, "-m", "cuas.cli", "config", "check", str(p)],
                        cwd=tmp_path, capture_output=True, text=True, env=env, timeout=60)
    assert ok.returncode == 0 and '"loopback_only": true' in ok.stdout
    p.write_text(ex.stdout.replace("fs = 48000", "fs = -1"))
    bad = subprocess.run([sys.executable, "-m", "cuas.cli", "config", "check", str(p)],
                         cwd=tmp_path, capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "[arrays][0].fs = -1" in bad.stderr


def test_cuas_sim_names_its_array_as_the_example_config_does() -> None:
    import argparse

    from sim_harness.world.cli_sim import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    sim_id = p.parse_args(["--out", "x"]).array_id
    assert [a.array_id for a in parse_config(tomllib.loads(EXAMPLE_TOML)).arrays] == [sim_id]


def test_ingest_limits_reach_the_zenoh_source_arguments() -> None:
    """[ingest] sets the source's byte and size bounds; absent, the documented defaults."""
    from gcs_plugin.app.config import IngestLimits, parse_config

    base = {"site": {"name": "s", "lat": 47.0, "lon": 8.0, "alt_amsl": 400.0},
            "arrays": [{"id": "rig1", "preset": "mmaud-rig", "fs": 48000}]}
    default = parse_config(base)
    assert default.ingest == IngestLimits()
    assert default.source_kwargs() == {"queue_bytes": 8 << 20, "hold_bytes": 4 << 20,
                                       "max_chunk_s": 1.0, "max_jump_s": 3.0,
                                       "max_channels": 64}
    cfg = parse_config(base | {"ingest": {"queue_mib": 2, "hold_mib": 0.5,
                                          "max_chunk_s": 0.25, "max_jump_s": 10}})
    kw = cfg.source_kwargs()
    assert (kw["queue_bytes"], kw["hold_bytes"]) == (2 << 20, 1 << 19)
    assert (kw["max_chunk_s"], kw["max_jump_s"]) == (0.25, 10.0)
    for bad in ({"queue_mib": 0}, {"max_chunk_s": 1e400}, {"queue_bytes": 5}):
        with pytest.raises(ValueError, match=r"\[ingest\]"):
            parse_config(base | {"ingest": bad})


def _site_doc(arrays: list[dict[str, Any]], fusion: dict[str, Any] | None = None
              ) -> dict[str, Any]:
    doc = _doc()
    doc["arrays"] = [{"preset": "mmaud-rig", **a} for a in arrays]
    if fusion is not None:
        doc["fusion"] = fusion
    return doc


def test_array_placements_in_the_site_frame_and_fusion_default() -> None:
    from adapters.placement import placement_from_geodetic

    site = _doc()["site"]
    doc = _site_doc([{"id": "a", "east_m": 0.0, "north_m": 0.0, "up_m": 0.0},
                     {"id": "b", "east_m": 14.0, "north_m": 14.5, "up_m": 1.5, "yaw_deg": 115.0},
                     {"id": "c", "lat": site["lat"] + 1.7e-4, "lon": site["lon"] - 7e-5,
                      "alt_amsl": site["alt_amsl"] + 3.0, "yaw_deg": 235.0}])
    cfg = parse_config(doc)
    a, b, c = cfg.arrays
    assert a.placed and b.placed and c.placed and cfg.fusion.enabled
    assert (b.placement.east_m, b.placement.north_m, b.placement.up_m, b.placement.yaw_deg) == \
        (14.0, 14.5, 1.5, 115.0)
    want = placement_from_geodetic("c", site["lat"] + 1.7e-4, site["lon"] - 7e-5,
                                   site["alt_amsl"] + 3.0, 235.0, site["lat"], site["lon"],
                                   site["alt_amsl"])
    assert c.placement == want and 15 < c.placement.north_m < 20
    # the array's own Site (its sinks' frame when it is not fused) agrees with its placement
    back = placement_from_geodetic("b", b.site.lat, b.site.lon, b.site.alt_amsl,
                                   b.site.yaw_deg, site["lat"], site["lon"], site["alt_amsl"])
    assert np.allclose(back.origin, b.placement.origin, atol=1e-6)
    assert b.site.name == cfg.site.name and b.site.yaw_deg == 115.0
    assert cfg.placements == {"a": a.placement, "b": b.placement, "c": c.placement}
    # the defaults are the replay's (DEFAULT_FUSION): bearings only on a site of 3 arrays
    assert cfg.fusion.lag_s == 0.5 and cfg.fusion.use_range is None
    assert cfg.fusion.options().range_used(3) is False
    assert cfg.fusion.options().range_used(1) is True


def test_one_placed_array_or_none_keeps_todays_independent_arrays() -> None:
    cfg = parse_config(_site_doc([{"id": "a"}, {"id": "b", "east_m": 20.0}]))
    assert not cfg.arrays[0].placed and cfg.arrays[1].placed
    assert not cfg.fusion.enabled
    assert cfg.arrays[0].placement.origin.tolist() == [0.0, 0.0, 0.0]
    assert cfg.arrays[0].site == cfg.site  # unchanged: today's single-array behaviour
    single = parse_config(_doc())
    assert not single.fusion.enabled and not single.arrays[0].placed
    forced = parse_config(_site_doc([{"id": "a"}, {"id": "b", "east_m": 20.0}],
                                    {"enabled": True, "lag_s": 0.5, "use_range": False}))
    assert forced.fusion.enabled and forced.fusion.lag_s == 0.5 and not forced.fusion.use_range
    off = parse_config(_site_doc([{"id": "a", "east_m": 0.0}, {"id": "b", "east_m": 20.0}],
                                 {"enabled": False}))
    assert not off.fusion.enabled


@pytest.mark.parametrize("arrays, fusion, needle", [
    ([{"id": "a", "east_m": "x"}], None, "[arrays][0].east_m = 'x': expected a number"),
    ([{"id": "a", "north_m": 1e9}], None, "[arrays][0].north_m = 1000000000.0"),
    ([{"id": "a", "east_m": 1.0, "lat": 47.0}], None, "[arrays][0]: give the placement either"),
    ([{"id": "a", "up_m": 1.0, "yaw_deg": 400.0}], None, "[arrays][0].yaw_deg = 400.0"),
    ([{"id": "a"}], {"lag_s": -1.0}, "[fusion].lag_s = -1.0"),
    ([{"id": "a"}], {"enabled": "yes"}, "[fusion].enabled = 'yes': expected true or false"),
    ([{"id": "a"}], {"lag": 1.0}, "[fusion]: unknown key(s) ['lag']"),
    ([{"id": "a"}], {"min_crossing_deg": 90.0}, "[fusion].min_crossing_deg = 90.0"),
    ([{"id": "a"}], {"uncertainty_path": ""}, "[fusion].uncertainty_path = ''"),
])
def test_placement_and_fusion_errors_name_the_key(arrays: list[dict[str, Any]],
                                                  fusion: dict[str, Any] | None,
                                                  needle: str) -> None:
    with pytest.raises(ValueError) as exc:
        parse_config(_site_doc(arrays, fusion))
    assert needle in str(exc.value), str(exc.value)


def test_fusion_uncertainty_path_is_relative_to_the_file(tmp_path: Path) -> None:
    doc = _site_doc([{"id": "a", "east_m": 0.0}, {"id": "b", "east_m": 20.0}],
                    {"uncertainty_path": "cards/u.json"})
    p = tmp_path / "site.toml"
    p.write_text(tomli_w.dumps(doc))
    assert load_config(p).fusion.uncertainty_path == tmp_path / "cards" / "u.json"
