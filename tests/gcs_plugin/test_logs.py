"""One log format: logfmt (strictly parsed here) or JSON lines; track status changes debounced.

1. adapters.logs: logfmt lines parse with a strict parser, ts is RFC 3339 UTC, values with
   spaces, `=`, quotes and newlines are quoted and round-trip; JSON lines carry the same
   fields; a classic %-message and a traceback are still one valid line.
2. LoggingCueSink: a track flapping confirmed/coasting every 0.5 s for 20 s writes a bounded
   number of lines; steady changes are logged once each with the time they began.
3. `cuas replay` as a process: every stderr line is strict logfmt (or JSON with
   --log-format json), each track status change is logged once (one logger, no repeats).
"""

from __future__ import annotations

import io
import json
import logging
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters.clock import Utc
from adapters.logs import log_event, logfmt_value, setup_logging
from adapters.session import write_session
from gcs_plugin.cues.cue_sink import STATUS_HOLD_S, LoggingCueSink
from gcs_plugin.types import Track, TrackStatus
from sim_harness.world.simulate import SimConfig, simulate_session

REPO = Path(__file__).resolve().parents[2]
RFC3339_UTC = re.compile(r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}\.\d{3}Z$")
_PAIR = re.compile(r'([A-Za-z0-9_.\-]+)=("(?:[^"\\\x00-\x1f]|\\["\\nrt]|\\u[0-9a-f]{4})*"'
                   r'|[^\s="\\]+)')
_TQDM_BAR = re.compile(r"\r?replay [^:\n]+:\s+\d+%\|[^|\n]*\|[^\]\n]*\]")
_UNESCAPE = {'"': '"', "\\": "\\", "n": "\n", "r": "\r", "t": "\t"}


def parse_logfmt(line: str) -> dict[str, str]:
    """Strict logfmt: `key=value` pairs separated by single spaces, nothing else; a value is
    bare (no space, `=`, quote or backslash) or double-quoted with \\" \\\\ \\n \\r \\t \\uXXXX
    escapes. Raises ValueError on anything else (a repeated key included)."""
    out: dict[str, str] = {}
    pos = 0
    while pos < len(line):
        m = _PAIR.match(line, pos)
        if m is None:
            raise ValueError(f"not logfmt at column {pos}: {line!r}")
        key, raw = m.group(1), m.group(2)
        if key in out:
            raise ValueError(f"repeated key {key!r}: {line!r}")
        if raw.startswith('"'):
            raw = re.sub(r"\\u([0-9a-f]{4})|\\(.)",
                         lambda e: chr(int(e.group(1), 16)) if e.group(1)
                         else _UNESCAPE[e.group(2)], raw[1:-1])
        out[key] = raw
        pos = m.end()
        if pos < len(line):
            if line[pos] != " " or pos + 1 == len(line):
                raise ValueError(f"expected one space between pairs at column {pos}: {line!r}")
            pos += 1
    return out


def test_the_strict_parser_refuses_what_is_not_logfmt() -> None:
    for bad in ["ts=2026-12-17 11:26:07,026 level=info", 'a="unterminated', "a=b  c=d",
                "a=b c", 'a=x"y', "=v", "a=1 a=2"]:
        with pytest.raises(ValueError):
            parse_logfmt(bad)
    assert parse_logfmt('a=1 b="x y" c="q\\"=\\n"') == {"a": "1", "b": "x y", "c": 'q"=\n'}


def _capture(fmt: str) -> tuple[io.StringIO, logging.Logger]:
    buf = io.StringIO()
    setup_logging("DEBUG", fmt, stream=buf)
    return buf, logging.getLogger("cuas.test")


TRICKY = {"array": "rig 1", "path": "/tmp/a b/c=d", "quote": 'say "hi"', "text": "two\nlines",
          "empty": "", "n": 3, "x": 1.25, "ok": True, "none": None, "pos": [1.0, -2.5],
          "arr": np.array([0.5, 1.5]), "status": TrackStatus.CONFIRMED, "tab": "a\tb\\c"}


def test_logfmt_lines_parse_strictly_with_rfc3339_utc_timestamps() -> None:
    buf, log = _capture("logfmt")
    before = Utc.now()
    log_event(log, "track", **TRICKY)
    log.warning("no zenoh peer after %.1f s (connect=%s)", 2.0, ["tcp/127.0.0.1:7447"])
    try:
        raise RuntimeError("bad = thing")
    except RuntimeError:
        log.exception("handler failed")
    after = Utc.now()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3  # the traceback stays inside its line
    rows = [parse_logfmt(ln) for ln in lines]
    for r in rows:
        assert RFC3339_UTC.match(r["ts"]), r["ts"]
        assert before.ns - 1_000_000 <= Utc.parse(r["ts"]).ns <= after.ns
        assert r["logger"] == "cuas.test"
    ev = rows[0]
    assert list(ev)[:5] == ["ts", "level", "logger", "event", "array"]
    assert (ev["level"], ev["event"]) == ("info", "track")
    assert ev["array"] == "rig 1" and ev["path"] == "/tmp/a b/c=d"
    assert ev["quote"] == 'say "hi"' and ev["text"] == "two\nlines" and ev["tab"] == "a\tb\\c"
    assert ev["empty"] == "" and ev["n"] == "3" and ev["x"] == "1.25" and ev["ok"] == "true"
    assert ev["none"] == "null" and json.loads(ev["pos"]) == [1.0, -2.5]
    assert json.loads(ev["arr"]) == [0.5, 1.5] and ev["status"] == "confirmed"
    assert 'array="rig 1"' in lines[0]  # a value with a space is quoted
    assert rows[1]["level"] == "warning"
    assert rows[1]["msg"] == "no zenoh peer after 2.0 s (connect=['tcp/127.0.0.1:7447'])"
    assert rows[2]["level"] == "error" and rows[2]["msg"] == "handler failed"
    assert "RuntimeError: bad = thing" in rows[2]["exc"] and "Traceback" in rows[2]["exc"]


def test_json_lines_carry_the_same_fields() -> None:
    buf, log = _capture("logfmt")
    log_event(log, "track", **TRICKY)
    log.info("plain %s", "message")
    as_logfmt = [parse_logfmt(ln) for ln in buf.getvalue().splitlines()]
    buf, log = _capture("json")
    log_event(log, "track", **TRICKY)
    log.info("plain %s", "message")
    as_json = [json.loads(ln) for ln in buf.getvalue().splitlines()]
    assert len(as_json) == 2
    for a, b in zip(as_logfmt, as_json, strict=True):
        assert list(a) == list(b)
        assert RFC3339_UTC.match(b["ts"])
    ev = as_json[0]
    assert ev["array"] == "rig 1" and ev["n"] == 3 and ev["x"] == 1.25 and ev["ok"] is True
    assert ev["none"] is None and ev["pos"] == [1.0, -2.5] and ev["arr"] == [0.5, 1.5]
    assert ev["text"] == "two\nlines" and ev["status"] == "confirmed"
    assert as_json[1]["msg"] == "plain message"


def test_log_event_refuses_reserved_field_names_and_setup_bad_choices() -> None:
    log = logging.getLogger("cuas.test")
    with pytest.raises(ValueError, match="'ts'"):
        log_event(log, "x", ts=1)
    with pytest.raises(ValueError, match="'a b'"):
        log_event(log, "x", **{"a b": 1})
    with pytest.raises(ValueError, match="logfmt, json"):
        setup_logging("INFO", "text")
    with pytest.raises(ValueError, match="DEBUG"):
        setup_logging("LOUD", "logfmt")
    assert logfmt_value("") == '""' and logfmt_value("a=b") == '"a=b"'
    assert logfmt_value("\x01") == '"\\u0001"'


def _track(t: float, status: TrackStatus, track_id: int = 1) -> Track:
    return Track(track_id=track_id, t=t, x=np.array([10.0, 20.0, 30.0, 1.0, 0.0, 0.0]),
                 P=np.eye(6), xi=0.9, xi_bar=0.9, status=status)


def _sink_lines(statuses: list[tuple[float, TrackStatus]]) -> list[dict[str, str]]:
    buf = io.StringIO()
    setup_logging("INFO", "logfmt", stream=buf)
    sink = LoggingCueSink()
    for t, status in statuses:
        sink.on_track("rig1", _track(t, status), Utc.from_s(1.8e9 + t))
    sink.close()
    return [parse_logfmt(ln) for ln in buf.getvalue().splitlines()]


def test_a_flapping_track_writes_a_bounded_number_of_lines() -> None:
    # 10 Hz: tentative for 1 s, then confirmed/coasting alternating every 0.5 s for 20 s
    steps = [(k / 10, TrackStatus.TENTATIVE) for k in range(10)]
    steps += [(1.0 + k / 10, TrackStatus.CONFIRMED if (k // 5) % 2 == 0 else TrackStatus.COASTING)
              for k in range(200)]
    steps.append((21.0, TrackStatus.DELETED))
    flips = sum(1 for a, b in zip(steps, steps[1:], strict=False) if a[1] != b[1])
    assert flips == 41  # the old sink wrote one line per flip (and ArrayRunner a second)
    rows = _sink_lines(steps)
    assert STATUS_HOLD_S == 1.0
    assert [r["status"] for r in rows] == ["tentative", "deleted"]
    assert rows[1]["flaps"] == "40"  # the 40 confirmed/coasting changes that did not hold
    assert all(r["event"] == "track" and r["logger"] == "cuas.cues" for r in rows)


def test_steady_changes_are_logged_once_with_the_time_they_began() -> None:
    steps = [(k / 10, TrackStatus.TENTATIVE) for k in range(10)]
    steps += [(1.0 + k / 10, TrackStatus.CONFIRMED) for k in range(50)]
    steps += [(6.0 + k / 10, TrackStatus.COASTING) for k in range(3)]  # 0.3 s: does not hold
    steps += [(6.3 + k / 10, TrackStatus.CONFIRMED) for k in range(30)]
    steps += [(9.3 + k / 10, TrackStatus.COASTING) for k in range(15)]
    steps.append((10.8, TrackStatus.DELETED))
    rows = _sink_lines(steps)
    assert [(r["status"], float(r["t"]), int(r["flaps"])) for r in rows] == [
        ("tentative", 0.0, 0), ("confirmed", 1.0, 0), ("coasting", 9.3, 2), ("deleted", 10.8, 0)]


def test_the_final_status_is_logged_at_close() -> None:
    steps = [(k / 10, TrackStatus.TENTATIVE) for k in range(10)]
    steps += [(1.0 + k / 10, TrackStatus.CONFIRMED) for k in range(3)]  # stream ends: 0.3 s
    rows = _sink_lines(steps)
    assert [(r["status"], float(r["t"])) for r in rows] == [("tentative", 0.0),
                                                           ("confirmed", 1.0)]


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = simulate_session(SimConfig(scene="rooftop", duration_s=6.0, seed=5, array_id="rig1"))
    return write_session(s, tmp_path_factory.mktemp("logs") / "rooftop")


def _replay(session: Path, out: Path, *extra: str) -> list[str]:
    run = subprocess.run([sys.executable, "-m", "cuas.cli", "replay", str(session),
                          "--out", str(out), *extra], cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    # replay's tqdm bar shares stderr (no newline of its own): cut it out, check the rest
    text = _TQDM_BAR.sub("", run.stderr)
    return [ln for ln in text.splitlines() if ln.strip()]


def test_cuas_replay_logs_each_status_change_once_in_one_format(session: Path,
                                                                 tmp_path: Path) -> None:
    t0 = time.monotonic()
    lines = _replay(session, tmp_path / "a")
    rows = [parse_logfmt(ln) for ln in lines]  # every line, not only ours
    assert all(RFC3339_UTC.match(r["ts"]) for r in rows)
    tracks = [r for r in rows if r.get("event") == "track"]
    assert tracks, lines
    assert {r["logger"] for r in tracks} == {"cuas.cues"}
    keys = [(r["array"], r["track_id"], r["status"], r["t"]) for r in tracks]
    assert len(keys) == len(set(keys))  # each change once
    by_track: dict[tuple[str, str], list[str]] = {}
    for r in tracks:
        by_track.setdefault((r["array"], r["track_id"]), []).append(r["status"])
    for seq in by_track.values():
        assert all(a != b for a, b in zip(seq, seq[1:], strict=False)), seq  # no repeats
    assert any("confirmed" in seq for seq in by_track.values()), by_track
    as_json = [json.loads(ln) for ln in _replay(session, tmp_path / "b", "--log-format", "json")]
    json_tracks: list[dict[str, Any]] = [r for r in as_json if r.get("event") == "track"]
    assert [(r["array"], str(r["track_id"]), r["status"], r["t"]) for r in json_tracks] == \
        [(a, i, s, float(t)) for a, i, s, t in keys]
    assert time.monotonic() - t0 < 60.0
