"""Zenoh mutual TLS and access control on loopback, with real sessions and certificates
from `cuas certs` (gcs_plugin.app.certs): who can connect, and whose puts the plugin accepts."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from polling import wait_until

from adapters.types import ArrayGeometry
from adapters.zenoh_config import (
    ZenohAccess,
    ZenohSettings,
    ZenohTls,
    free_loopback_endpoint,
    open_session,
)
from adapters.zenoh_keys import audio_key, tracks_key
from adapters.zenoh_publisher import MicNodePublisher
from adapters.zenoh_source import Delivery, SourceArray, ZenohSource
from gcs_plugin.app.certs import make_ca, make_node_cert

SITE = "lab"
GEOM = ArrayGeometry(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]), 48000, "rig1")
CONNECT_WAIT_S = 2.0  # far longer than a loopback TLS handshake (~10 ms)


def _audio(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    return (rng.integers(-20000, 20000, size=(4, n)) / 32768.0).astype(np.float32)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The site CA with plugin, node-rig1 and node-rig2; another CA with its own node-rig1."""
    site = tmp_path_factory.mktemp("site-certs")
    other = tmp_path_factory.mktemp("other-certs")
    make_ca(site)
    for name in ("plugin", "node-rig1", "node-rig2"):
        make_node_cert(site, name)
    make_ca(other, name="someone-else")
    make_node_cert(other, "node-rig1")
    return {"site": site, "other": other}


def _tls(d: Path, name: str, ca: Path | None = None) -> ZenohTls:
    return ZenohTls(root_ca_certificate=(ca or d) / "ca.pem", certificate=d / f"{name}.pem",
                    private_key=d / f"{name}.key")


ACCESS = ZenohAccess(site=SITE, nodes=(("rig1", "node-rig1"),), plugin="plugin")


class _Sink:
    def __init__(self) -> None:
        self.items: list[Delivery] = []
        self.lock = threading.Lock()

    def __call__(self, g: ArrayGeometry, d: Delivery) -> None:
        with self.lock:
            self.items.append(d)


@pytest.fixture()
def plugin(certs: dict[str, Path]) -> Iterator[tuple[zenoh.Session, ZenohSource, _Sink, str]]:
    """The plugin side: a TLS listener with access control and a ZenohSource on rig1."""
    ep = free_loopback_endpoint().replace("tcp/", "tls/")
    s = open_session(ZenohSettings(listen=(ep,), tls=_tls(certs["site"], "plugin"),
                                   access=ACCESS))
    sink = _Sink()
    src = ZenohSource(s, SITE, [SourceArray("rig1")], sink)
    src.start()
    yield s, src, sink, ep
    src.close()
    s.close()


def _node(ep: str, tls: ZenohTls) -> zenoh.Session:
    return open_session(ZenohSettings(connect=(ep,), tls=tls))


def test_listed_node_streams_through_mutual_tls(plugin: tuple, certs: dict[str, Path]) -> None:
    rx, src, sink, ep = plugin
    node = _node(ep, _tls(certs["site"], "node-rig1"))
    try:
        assert wait_until(lambda: len(list(rx.info.peers_zid())) == 1)
        pub = MicNodePublisher(node, SITE, GEOM)
        assert wait_until(lambda: src.geometry("rig1") is not None)  # info reply allowed
        audio = _audio(9600)
        pub.play(audio, speed=4.0)
        assert wait_until(lambda: len(sink.items) == 10)
        got = np.concatenate([d.chunk.data for d in sink.items], axis=1)
        np.testing.assert_array_equal(got, audio)
        c = src.counters()["rig1"]
        assert c["received"] == 10 and c["rejected_total"] == 0
        pub.close()
    finally:
        node.close()


def _assert_nothing_arrives(rx: zenoh.Session, src: ZenohSource, sink: _Sink,
                            node: zenoh.Session) -> None:
    time.sleep(CONNECT_WAIT_S)
    pub = MicNodePublisher(node, SITE, GEOM)
    pub.play(_audio(4800), speed=8.0)
    node.put(audio_key(SITE, "rig1"), b"\x00" * 64)
    time.sleep(0.5)
    assert src.counters()["rig1"]["arrived"] == 0 and not sink.items
    assert src.geometry("rig1") is None
    pub.close()


def test_plain_tcp_peer_cannot_connect_to_tls_listener(plugin: tuple) -> None:
    rx, src, sink, ep = plugin
    node = open_session(ZenohSettings(connect=(ep.replace("tls/", "tcp/"),)))
    try:
        _assert_nothing_arrives(rx, src, sink, node)
        assert list(rx.info.peers_zid()) == [] and list(node.info.peers_zid()) == []
    finally:
        node.close()


def test_peer_without_client_certificate_cannot_connect(plugin: tuple,
                                                        certs: dict[str, Path]) -> None:
    rx, src, sink, ep = plugin
    conf = zenoh.Config()  # trusts the site CA but presents no certificate of its own
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls", json.dumps(
        {"root_ca_certificate": str(certs["site"] / "ca.pem")}))
    node = zenoh.open(conf)
    try:
        _assert_nothing_arrives(rx, src, sink, node)
        assert list(rx.info.peers_zid()) == []
    finally:
        node.close()


def test_certificate_from_another_ca_cannot_connect(plugin: tuple,
                                                    certs: dict[str, Path]) -> None:
    rx, src, sink, ep = plugin
    # same common name as the listed node, trusts the site CA, but signed by another CA
    node = _node(ep, _tls(certs["other"], "node-rig1", ca=certs["site"]))
    try:
        _assert_nothing_arrives(rx, src, sink, node)
        assert list(rx.info.peers_zid()) == []
    finally:
        node.close()


def test_valid_certificate_not_listed_for_the_array_cannot_put_on_it(
        plugin: tuple, certs: dict[str, Path]) -> None:
    rx, src, sink, ep = plugin
    node = _node(ep, _tls(certs["site"], "node-rig2"))  # a site node, listed for no array
    try:
        assert wait_until(lambda: len(list(rx.info.peers_zid())) == 1)  # it does connect
        _assert_nothing_arrives(rx, src, sink, node)  # audio, info reply: denied by the ACL
    finally:
        node.close()


def test_only_the_plugin_certificate_may_put_tracks(certs: dict[str, Path]) -> None:
    """A tracks consumer with the site's access control takes tracks from the plugin's
    certificate only, not from a mic node's."""
    ep = free_loopback_endpoint().replace("tcp/", "tls/")
    consumer = open_session(ZenohSettings(listen=(ep,), tls=_tls(certs["site"], "node-rig2"),
                                          access=ACCESS))
    got: list[str] = []
    sub = consumer.declare_subscriber(tracks_key(SITE, "**"),
                                      lambda s: got.append(s.payload.to_string()))
    node = _node(ep, _tls(certs["site"], "node-rig1"))
    plug = _node(ep, _tls(certs["site"], "plugin"))
    try:
        assert wait_until(lambda: len(list(consumer.info.peers_zid())) == 2)
        time.sleep(0.3)  # the subscriber's declaration reaches both
        node.put(tracks_key(SITE, "rig1-1"), "from-node")
        plug.put(tracks_key(SITE, "rig1-1"), "from-plugin")
        assert wait_until(lambda: "from-plugin" in got)
        time.sleep(0.3)
        assert got == ["from-plugin"]
    finally:
        sub.undeclare()
        plug.close()
        node.close()
        consumer.close()


def test_tls_settings_refuse_plain_endpoints_and_missing_files(certs: dict[str, Path],
                                                               tmp_path: Path) -> None:
    tls = _tls(certs["site"], "plugin")
    with pytest.raises(ValueError, match="every endpoint must be tls/"):
        ZenohSettings(listen=("tcp/127.0.0.1:7447",), tls=tls)
    with pytest.raises(ValueError, match="needs certificates"):
        ZenohSettings(listen=("tls/127.0.0.1:7447",))
    with pytest.raises(ValueError, match="access control needs"):
        ZenohSettings(listen=("tcp/127.0.0.1:7447",), access=ACCESS)
    with pytest.raises(ValueError, match="no such file"):
        ZenohTls(tmp_path / "ca.pem", tmp_path / "x.pem", tmp_path / "x.key")
    # a TLS listener on every interface is not refused: only certificate holders get in
    assert ZenohSettings(listen=("tls/0.0.0.0:7447",), tls=tls).exposures() == [
        ("tls/0.0.0.0:7447", True)]
