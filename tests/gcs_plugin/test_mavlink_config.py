"""[mavlink] and [[cameras]] parsing: defaults, and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs_plugin.cues.mavlink.config import parse_cameras, parse_mavlink_config


def test_defaults_and_full_table():
    d = parse_mavlink_config({})
    assert (d.url, d.source_system, d.source_component, d.adsb_rate_hz, d.heartbeat_hz) == \
        ("udpout:127.0.0.1:14550", 200, 191, 4.0, 1.0)
    c = parse_mavlink_config({
        "url": "tcp:127.0.0.1:5760", "source_system": 1, "use_vehicle_sysid": True,
        "adsb_rate_hz": 2, "signing_key_file": "k.key", "require_signed": True,
        "icao_base": 0xF10000, "icao_count": 16, "callsign_prefix": "AC1", "simulated": True,
        "interceptor": {"follow_target": True, "virtual_systems": True,
                        "virtual_sysid_base": 240, "virtual_sysid_count": 16}})
    assert c.signing_key_file == Path("k.key") and c.adsb_rate_hz == 2.0
    assert c.interceptor.virtual_sysid_base == 240 and c.interceptor.follow_target
    assert parse_mavlink_config({"url": "/dev/ttyUSB0", "baud": 921600}).baud == 921600


@pytest.mark.parametrize("table, match", [
    ({"url": "http://x"}, r"\[mavlink\]: url must be udpout"),
    ({"source_system": 0}, r"source_system must be an integer in \[1, 255\], got 0"),
    ({"source_system": "1"}, r"\[mavlink\].source_system must be int"),
    ({"adsb_rate_hz": -1.0}, r"adsb_rate_hz must be a rate in \(0, 100\]"),
    ({"use_vehicle_sysid": 1}, r"use_vehicle_sysid must be bool"),
    ({"callsign_prefix": "toolong"}, r"callsign_prefix must be 1-4"),
    ({"icao_base": 0xFFFFF0, "icao_count": 100}, r"icao_base \+ icao_count"),
    ({"require_signed": True}, r"needs signing_key_file"),
    ({"colour": "red"}, r"\[mavlink\].colour: unknown key"),
    ({"interceptor": {"virtual_sysid_base": 250, "virtual_sysid_count": 10}},
     r"virtual_sysid_base \+ virtual_sysid_count"),
    ({"interceptor": {"rate": 1}}, r"\[mavlink\].interceptor.rate: unknown key"),
])
def test_errors_name_the_key(table, match):
    with pytest.raises(ValueError, match=match):
        parse_mavlink_config(table)


def test_cameras():
    cams = parse_cameras([{"name": "c1", "lat": 1.0, "lon": 2.0, "alt_amsl": 3,
                           "mount_yaw_deg": 90, "target_system": 5, "latency_s": 0.2}])
    # default manager: component 1 (PX4 and ArduPilot run the gimbal manager in the autopilot)
    assert cams[0].alt_amsl == 3.0 and cams[0].target_component == 1
    assert cams[0].mode == "pitchyaw" and cams[0].take_control == "when-free"
    roi = parse_cameras([{"name": "c2", "lat": 1.0, "lon": 2.0, "alt_amsl": 3, "mode": "roi",
                          "take_control": "always"}])
    assert roi[0].mode == "roi" and roi[0].take_control == "always"
    for bad, msg in [({"mode": "point"}, "mode must be one of pitchyaw, roi"),
                     ({"take_control": "never"}, "take_control must be one of when-free")]:
        with pytest.raises(ValueError, match=msg):
            parse_cameras([{"name": "c3", "lat": 1.0, "lon": 2.0, "alt_amsl": 3} | bad])
    with pytest.raises(ValueError, match=r"\[\[cameras\]\]\[0\].lat: missing"):
        parse_cameras([{"name": "c1", "lon": 2.0, "alt_amsl": 3}])
    with pytest.raises(ValueError, match=r"lat must be in \[-90, 90\]"):
        parse_cameras([{"name": "c1", "lat": 91.0, "lon": 2.0, "alt_amsl": 3}])
    with pytest.raises(ValueError, match="unique"):
        parse_cameras([{"name": "c", "lat": 1, "lon": 2, "alt_amsl": 3}] * 2)
    with pytest.raises(ValueError, match="array of tables"):
        parse_cameras({"name": "c"})  # type: ignore[arg-type]
