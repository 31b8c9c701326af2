"""`cuas config check` / `cuas run` on configs that reach beyond loopback: an
unauthenticated listener is refused in one line unless `[zenoh] allow_insecure_remote`,
and with it the summary names it under `exposed` and `loopback_only` is false."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cuas.cli import main
from gcs_plugin.app.certs import make_ca, make_node_cert
from gcs_plugin.app.config import EXAMPLE_TOML

LISTEN = 'listen = ["tcp/127.0.0.1:7447"]'
OPT_IN = "allow_insecure_remote = false"

# (case, replacements of the example's text, what `exposed` names)
CASES = [
    ("zenoh_any_ipv4", [(LISTEN, 'listen = ["tcp/0.0.0.0:7447"]')],
     "zenoh tcp/0.0.0.0:7447 (no TLS)"),
    ("zenoh_any_ipv6", [(LISTEN, 'listen = ["tcp/[::]:7447"]')],
     "zenoh tcp/[::]:7447 (no TLS)"),
    ("zenoh_lan", [(LISTEN, 'listen = ["tcp/127.0.0.1:7447", "udp/192.168.1.10:7448"]')],
     "zenoh udp/192.168.1.10:7448 (no TLS)"),
    ("multicast", [("multicast_scouting = false", "multicast_scouting = true")],
     "zenoh udp/224.0.0.224:7446 (multicast scouting) (no TLS)"),
    ("sbs_any", [('enabled = false           # true: serve',
                  'enabled = true           # true: serve'),
                 ('host = "127.0.0.1"\nport = 30003', 'host = "0.0.0.0"\nport = 30003')],
     "sbs 0.0.0.0:30003 (no TLS)"),
    ("mavlink_udpin", [('url = "udpout:127.0.0.1:14550"', 'url = "udpin:0.0.0.0:14550"')],
     "mavlink udpin:0.0.0.0:14550 (no TLS)"),
    ("mavlink_tcpin", [('url = "udpout:127.0.0.1:14550"', 'url = "tcpin:10.0.0.5:5760"')],
     "mavlink tcpin:10.0.0.5:5760 (no TLS)"),
]


def _write(tmp_path: Path, repl: list[tuple[str, str]], name: str = "site.toml") -> Path:
    text = EXAMPLE_TOML
    for old, new in repl:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    p = tmp_path / name
    p.write_text(text)
    return p


def _check(p: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(["config", "check", str(p)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_example_is_loopback_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _check(_write(tmp_path, []), capsys)
    s = json.loads(out)
    assert rc == 0 and s["exposed"] == [] and s["remote"] == [] and s["loopback_only"] is True
    assert s["zenoh"]["tls"] is False and s["allow_insecure_remote"] is False


@pytest.mark.parametrize("case,repl,named", CASES, ids=[c[0] for c in CASES])
def test_exposure_refused_without_opt_in_listed_with_it(
        case: str, repl: list[tuple[str, str]], named: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _check(_write(tmp_path, repl), capsys)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("cuas config: error: ")
    endpoint = named.split(" ")[1]
    assert endpoint in err and "allow_insecure_remote = true" in err
    rc, out, err = _check(_write(tmp_path, [*repl, (OPT_IN, "allow_insecure_remote = true")]),
                          capsys)
    assert rc == 0, err
    s = json.loads(out)
    assert s["exposed"] == [named] and s["loopback_only"] is False
    assert s["allow_insecure_remote"] is True


def test_disabled_sbs_feed_on_any_address_is_not_exposed(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(tmp_path, [('host = "127.0.0.1"\nport = 30003', 'host = "0.0.0.0"\nport = 30003')])
    rc, out, _ = _check(p, capsys)
    assert rc == 0 and json.loads(out)["loopback_only"] is True  # enabled = false: no socket


def test_outbound_to_another_host_is_remote_not_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(tmp_path, [('url = "udpout:127.0.0.1:14550"', 'url = "udpout:192.168.1.30:14550"'),
                          ("connect = []", 'connect = ["tcp/192.168.1.20:7447"]')])
    rc, out, _ = _check(p, capsys)
    s = json.loads(out)
    assert rc == 0 and s["exposed"] == []
    assert s["remote"] == ["zenoh tcp/192.168.1.20:7447", "mavlink udpout:192.168.1.30:14550"]
    assert s["loopback_only"] is False and s["zenoh"]["loopback_only"] is False


def test_run_listen_override_is_refused_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(tmp_path, [])
    rc = main(["run", "--config", str(p), "--listen", "tcp/0.0.0.0:7447", "--duration", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "tcp/0.0.0.0:7447" in err
    assert err.startswith("cuas run: error: ") and "allow_insecure_remote" in err


def test_tls_listener_on_every_interface_is_exposed_but_authenticated(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    certs = tmp_path / "certs"
    make_ca(certs)
    make_node_cert(certs, "plugin", sans=("127.0.0.1", "192.168.1.10"))
    tables = ('\n[zenoh.tls]\nroot_ca_certificate = "certs/ca.pem"\n'
              'certificate = "certs/plugin.pem"\nprivate_key = "certs/plugin.key"\n'
              '\n[zenoh.access]\nplugin = "plugin"\nnodes = { rig1 = "node-rig1" }\n')
    p = _write(tmp_path, [(LISTEN, 'listen = ["tls/0.0.0.0:7447"]'),
                          ("\n[[arrays]]\n", tables + "\n[[arrays]]\n")])
    rc, out, err = _check(p, capsys)
    assert rc == 0, err
    s = json.loads(out)
    assert s["exposed"] == ["zenoh tls/0.0.0.0:7447 (mutual TLS)"]
    assert s["loopback_only"] is False and s["zenoh"]["tls"] is True
    assert s["zenoh"]["access_control"] == {"plugin": "plugin", "nodes": {"rig1": "node-rig1"}}
    # a plain endpoint beside the TLS ones is refused: it would bypass the certificates
    p2 = _write(tmp_path, [(LISTEN, 'listen = ["tls/0.0.0.0:7447", "tcp/127.0.0.1:7448"]'),
                           ("\n[[arrays]]\n", tables + "\n[[arrays]]\n")], "plain.toml")
    rc, _, err = _check(p2, capsys)
    assert rc == 2 and "every endpoint must be tls/" in err
    # the access table must name every configured array and nothing else
    p3 = _write(tmp_path, [(LISTEN, 'listen = ["tls/127.0.0.1:7447"]'),
                           ("\n[[arrays]]\n", tables.replace("rig1 =", "rig9 =")
                            + "\n[[arrays]]\n")], "acl.toml")
    rc, _, err = _check(p3, capsys)
    assert rc == 2 and "['rig9'] not configured arrays" in err
