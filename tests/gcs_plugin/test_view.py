"""`cuas view`'s server parts without a browser: the listen rule (loopback unless allowed, as
zenoh's), the track messages turned into site-frame events, the hub's snapshot and the page
served over real HTTP on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from adapters.placement import ArrayPlacement
from gcs_plugin.app.view.server import (
    SiteFrame,
    TrackEvents,
    ViewHub,
    parse_listen,
    serve,
    site_event,
)
from gcs_plugin.cues.target_ids import TargetIdentities

REPO = Path(__file__).resolve().parents[2]


def test_listen_is_loopback_unless_remote_is_allowed() -> None:
    assert parse_listen("127.0.0.1:8080", False) == ("127.0.0.1", 8080)
    assert parse_listen("[::1]:9000", False) == ("::1", 9000)
    with pytest.raises(ValueError, match="not a loopback address.*--allow-remote"):
        parse_listen("0.0.0.0:8080", False)
    assert parse_listen("0.0.0.0:8080", True) == ("0.0.0.0", 8080)
    with pytest.raises(ValueError, match="host:port"):
        parse_listen("8080", False)


def test_cuas_view_refuses_a_remote_listen_in_one_line() -> None:
    p = subprocess.run([sys.executable, "-m", "cuas.cli", "view", "--listen", "0.0.0.0:8080"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.startswith("cuas view: error: --listen '0.0.0.0:8080'"), p.stderr


def test_track_message_becomes_a_site_frame_event_with_icao_once_confirmed() -> None:
    pl = ArrayPlacement("a", east_m=100.0, north_m=50.0, up_m=0.0, yaw_deg=90.0)
    conv = TrackEvents(SiteFrame({"a": pl}), TargetIdentities(0xF0C000, 16))
    P = np.diag([4.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    msg = {"array": "a", "track_id": 3, "status": "tentative", "x": [10.0, 0, 5, 1, 0, 0],
           "P": P.tolist(), "estimate": [10.0, 0.0, 5.0], "utc_ns": 1, "utc_k_ns": 1}
    bearing, track = conv.events(msg)
    expect = pl.to_site(np.array([10.0, 0.0, 5.0]))
    assert np.allclose(track["pos"], expect) and track["icao"] is None
    assert np.allclose(bearing["origin"], [100.0, 50.0, 0.0])
    assert np.allclose(np.array(bearing["u"]) * bearing["range_m"], expect - [100, 50, 0])
    R = pl.rotation
    assert np.allclose(track["cov_en"], (R @ P[:3, :3] @ R.T)[:2, :2])
    assert track["speed"] == pytest.approx(1.0)
    _, track = conv.events(msg | {"status": "confirmed"})
    assert track["icao"] == "F0C000"
    assert conv.events(msg | {"status": "none", "track_id": 0, "estimate": None}) == []


def test_the_page_and_the_snapshot_over_http() -> None:
    hub = ViewHub()
    hub.post(site_event("lab", "live", {"rig1": ArrayPlacement("rig1")}))
    hub.post({"kind": "status", "array": "rig1", "seq": 4})
    hub.post({"kind": "track", "key": "rig1-1", "status": "deleted"})
    stop, ready, port = threading.Event(), threading.Event(), []
    th = threading.Thread(target=serve, args=(hub, "127.0.0.1", 0, stop,
                                              lambda p: (port.append(p), ready.set())))
    th.start()
    try:
        assert ready.wait(10)
        base = f"http://127.0.0.1:{port[0]}"
        page = urllib.request.urlopen(base + "/", timeout=5).read().decode()
        assert "view.js" in page and "<canvas" in page
        assert b"EventSource" in urllib.request.urlopen(base + "/view.js", timeout=5).read()
        state = json.loads(urllib.request.urlopen(base + "/state", timeout=5).read())
        assert [e["kind"] for e in state] == ["site", "status"]  # deleted tracks are gone
        assert state[0]["arrays"][0]["id"] == "rig1"
    finally:
        stop.set()
        th.join(10)
