"""The operator's choice of the cameras' track over zenoh: `cuas/<site>/cue/select` parsed,
and the gimbal cue following the chosen track while it is confirmed, the nearest otherwise.

Real parts: two zenoh sessions on 127.0.0.1 (the runner's, subscribed, and an operator's
client that puts the choice), a MavlinkCueSink in ROI mode sending to a pymavlink peer on a
loopback UDP socket.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
import pytest
from mavlink_helpers import SITE, UdpPeer, settle
from pymavlink.dialects.v20 import common as mavlink2

from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_keys import cue_select_key
from gcs_plugin.cues.cue_select import (
    CueSelection,
    CueSelectSubscriber,
    SelectionError,
    parse_selection,
)
from gcs_plugin.cues.geo import enu_to_geodetic
from gcs_plugin.cues.mavlink.config import CameraConfig, MavlinkConfig
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.target_ids import TargetIdentities
from gcs_plugin.cues.track_stream import straight_flight

NEAR = np.array([10.0, 10.0, 10.0])
FAR = np.array([-60.0, 40.0, 20.0])
CAM = CameraConfig(name="cam1", lat=SITE.lat, lon=SITE.lon, alt_amsl=SITE.alt_amsl,
                   mode="roi", target_system=42, target_component=1, rate_hz=50.0,
                   latency_s=0.0)


@pytest.mark.parametrize("payload, want", [
    (b'{"track": "fused-3"}', CueSelection(track=("fused", 3))),
    (b'{"track": "roof-west-12"}', CueSelection(track=("roof-west", 12))),
    (b'{"icao": "F0C002"}', CueSelection(icao=0xF0C002)),
    (b'{"icao": 15777794}', CueSelection(icao=0xF0C002)),
    (b'{"callsign": "CUAS0002"}', CueSelection(callsign="CUAS0002")),
    (b"{}", None), (b'{"clear": true}', None),
])
def test_a_choice_names_a_track_by_key_address_or_callsign(payload: bytes, want: Any) -> None:
    assert parse_selection(payload) == want


@pytest.mark.parametrize("payload, message", [
    (b"fused-3", "not JSON"), (b"[1]", "JSON object"),
    (b'{"tracks": "fused-3"}', r"unknown key\(s\) \['tracks'\]"),
    (b'{"track": "fused"}', "expected <array>-<track_id>"),
    (b'{"icao": "F0C00Z"}', "6 hex digits"), (b'{"icao": "1000000"}', "outside 24 bits"),
    (b'{"track": "fused-1", "icao": "F0C000"}', "one way"),
    (b'{"clear": true, "track": "fused-1"}', "clear together"),
    (b'{"callsign": "TOOLONGNAME"}', "1-8 characters"), (b"{" * 2000, "at most 1024"),
])
def test_a_payload_that_names_no_track_is_refused_with_the_reason(payload: bytes,
                                                                  message: str) -> None:
    with pytest.raises(SelectionError, match=message):
        parse_selection(payload)


def test_identities_find_the_track_of_an_address_or_callsign() -> None:
    ids = TargetIdentities(icao_base=0xF0C000, icao_count=2)
    a, b = ids.get("fused", 1), ids.get("fused", 2)
    c = ids.get("fused", 3)  # the first address again (round robin)
    assert ids.find(icao=b.icao) == ("fused", 2) and ids.find(callsign=a.callsign) == ("fused", 1)
    assert ids.find(icao=a.icao) == ("fused", 3) and c.icao == a.icao
    assert ids.find(icao=0x123456) is None


def _roi_target(m: Any) -> str:
    """Which of the two flights an ROI command points at."""
    lat, lon = m.x / 1e7, m.y / 1e7
    d = {}
    for name, p in (("near", NEAR), ("far", FAR)):
        la, lo, _ = enu_to_geodetic(p, SITE)
        d[name] = abs(float(la) - lat) + abs(float(lo) - lon)
    return min(d, key=lambda k: d[k])


def _wait(cond: Any, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


def test_the_cameras_follow_the_operators_choice_then_fall_back_to_the_nearest() -> None:
    endpoint = free_loopback_endpoint()
    runner = open_session(ZenohSettings(mode="peer", listen=(endpoint,), connect=(),
                                        multicast_scouting=False))
    operator = open_session(ZenohSettings(mode="client", connect=(endpoint,)))
    manager = UdpPeer(sysid=42, compid=1)
    sink = MavlinkCueSink(MavlinkConfig(url=f"udpout:127.0.0.1:{manager.port}"), SITE,
                          cameras=[CAM])
    sub = CueSelectSubscriber(runner, SITE.name, sink.select)
    pub = operator.declare_publisher(cue_select_key(SITE.name))
    near = straight_flight(SITE, NEAR, np.zeros(3), 6.0, tentative_s=0.0, track_id=1).items
    far = straight_flight(SITE, FAR, np.zeros(3), 3.0, tentative_s=0.0, track_id=2).items
    phases: dict[str, list[str]] = {}

    def steps(name: str, k0: int, k1: int) -> None:
        for k in range(k0, k1):
            for items in (near, far):
                if k < len(items) - 1:  # the last item of a stream is its DELETED row
                    aid, tr = items[k]
                    sink.on_track(aid, tr, tr.utc + 0.05)
            time.sleep(0.002)
        settle(manager, 0.1)
        rois = [m for m in manager.msgs if m.get_type() == "COMMAND_INT"
                and m.command == mavlink2.MAV_CMD_DO_SET_ROI_LOCATION]
        phases[name] = [_roi_target(m) for m in rois[sum(len(v) for v in phases.values()):]]

    try:
        time.sleep(0.5)  # the operator's session reaches the subscriber
        steps("nearest", 0, 5)
        far_icao = sink.identities.get("rig1", 2).icao
        pub.put(json.dumps({"icao": f"{far_icao:06X}"}).encode())
        _wait(lambda: sub.counters()["last"] == f"icao {far_icao:06X}")
        steps("chosen", 5, 10)
        pub.put(b'{"track": "rig1-"}')  # refused: the choice stays
        _wait(lambda: sub.counters()["rejected"] == 1)
        steps("still chosen", 10, 15)
        aid, last = far[len(far) - 1]  # the chosen track is deleted
        sink.on_track(aid, last, last.utc)
        steps("chosen gone", 31, 36)
        pub.put(b'{"track": "rig1-1"}')
        _wait(lambda: sub.counters()["last"] == "track rig1-1")
        steps("chosen by key", 36, 40)
        counters = sink.counters()["mavlink"]
    finally:
        sub.close()
        sink.close()
        operator.close()
        runner.close()
        manager.close()
    print(f"\nROI commands per phase: { {k: len(v) for k, v in phases.items()} }")
    assert phases["nearest"] and set(phases["nearest"]) == {"near"}
    assert phases["chosen"] and set(phases["chosen"]) == {"far"}
    assert phases["still chosen"] and set(phases["still chosen"]) == {"far"}
    assert phases["chosen gone"] and set(phases["chosen gone"]) == {"near"}
    assert phases["chosen by key"] and set(phases["chosen by key"]) == {"near"}
    assert sub.counters() == {"received": 3, "rejected": 1, "last": "track rig1-1"}
    assert counters["cue_choice"] == "track rig1-1"
    assert counters["gimbals"]["cam1"]["commands_on_choice"] == (
        len(phases["chosen"]) + len(phases["still chosen"]) + len(phases["chosen by key"]))
