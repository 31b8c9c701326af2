"""[sbs] in site.toml: parsed and validated, and `make_sinks` serves the SBS-1 feed from it."""

from __future__ import annotations

import contextlib
import socket
import time
import tomllib
from typing import Any

import numpy as np
import pytest

from adapters.clock import DEFAULT_SESSION_UTC_START as T0
from gcs_plugin.app.config import EXAMPLE_TOML, SbsConfig, parse_config
from gcs_plugin.app.live import make_sinks
from gcs_plugin.cues.sbs import parse_sbs_line
from gcs_plugin.types import Track, TrackStatus


def _doc(**sbs: Any) -> dict[str, Any]:
    d = tomllib.loads(EXAMPLE_TOML)
    d.pop("mavlink")
    d["sbs"] = sbs
    return d


def test_example_documents_sbs_off_by_default() -> None:
    cfg = parse_config(tomllib.loads(EXAMPLE_TOML))
    assert cfg.sbs == SbsConfig(enabled=False, host="127.0.0.1", port=30003, rate_hz=2.0)
    absent = tomllib.loads(EXAMPLE_TOML)
    absent.pop("sbs")
    assert parse_config(absent).sbs is None


def test_sbs_table_defaults_and_errors() -> None:
    assert parse_config(_doc()).sbs == SbsConfig(True, "127.0.0.1", 30003, 2.0)
    assert parse_config(_doc(port=0, rate_hz=5)).sbs == SbsConfig(True, "127.0.0.1", 0, 5.0)
    for bad, match in [({"port": 70000}, r"\[sbs\]\.port = 70000"),
                       ({"port": "30003"}, r"\[sbs\]\.port"),
                       ({"rate_hz": 0}, r"\[sbs\]\.rate_hz = 0"),
                       ({"enabled": 1}, r"\[sbs\]\.enabled = 1: expected true or false"),
                       ({"host": ""}, r"\[sbs\]\.host"),
                       ({"hots": "x"}, r"\[sbs\]: unknown key")]:
        with pytest.raises(ValueError, match=match):
            parse_config(_doc(**bad), "site.toml")


def test_make_sinks_serves_sbs_lines_for_confirmed_tracks() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sink = make_sinks(parse_config(_doc(port=port, rate_hz=10.0)))
    client = socket.create_connection(("127.0.0.1", port), timeout=2)
    client.settimeout(0.05)
    x = np.array([30.0, 40.0, 20.0, 1.0, 0.0, 0.0])
    buf = b""
    try:
        sink.tick(T0)
        for k in range(5):
            st = TrackStatus.TENTATIVE if k < 2 else TrackStatus.CONFIRMED
            sink.on_track("rig1", Track(1, k * 0.2, x, np.eye(6), 0.9, 0.9, st,
                                        utc=T0 + k * 0.2), T0 + k * 0.2)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            sink.tick(T0 + 1.0)
            with contextlib.suppress(TimeoutError):
                buf += client.recv(65536)
    finally:
        client.close()
        sink.close()
    rows = [parse_sbs_line(ln) for ln in buf.decode("ascii").split("\r\n") if ln]
    assert [r["type"] for r in rows] == ["1", "3", "4", "3", "4", "3", "4"]
    assert {r["hex"] for r in rows} == {"F0C000"}


def test_make_sinks_names_a_port_in_use() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        cfg = parse_config(_doc(port=s.getsockname()[1]))
        with pytest.raises(ValueError, match="SBS-1 feed cannot listen on 127.0.0.1"):
            make_sinks(cfg)
