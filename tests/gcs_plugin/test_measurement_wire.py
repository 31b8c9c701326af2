"""The edge nodes' step reports on the wire: round trip of every field, hostile payloads."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from adapters.clock import Utc
from gcs_plugin.loop.measurement_wire import (
    MAX_REPORT_BYTES,
    REASONS,
    ReportError,
    StepReport,
    decode_report,
    encode_report,
)
from gcs_plugin.types import AcousticState, Measurement, ProbeCues

UTC = Utc.parse("2025-01-01T00:00:01.234567891Z")


def _measurement(ranged: bool = True, cues: ProbeCues | AcousticState | None = None
                 ) -> Measurement:
    u = np.array([0.3, 0.4, math.sqrt(1 - 0.25)])
    if cues is None:
        cues = ProbeCues(Q=0.8, D=0.1, C_clo=0.95, tau=np.array([1e-4, -2e-4, math.nan]),
                         q=np.array([0.9, 0.7, 0.5]))
    return Measurement(array_id="b", t_k=1.25, utc=UTC, u=u, origin=np.array([14.0, 14.5, 1.5]),
                       sigma_u_rad=0.0123, range_m=23.4 if ranged else math.nan,
                       sigma_log_range=0.31 if ranged else math.inf, W=0.23, alpha=0.4,
                       cues=cues)


def _same(a: Measurement, b: Measurement) -> None:
    for k in ("array_id", "t_k", "utc", "sigma_u_rad", "W", "alpha"):
        assert getattr(a, k) == getattr(b, k), k
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.origin, b.origin)
    assert (a.range_m == b.range_m) or (math.isnan(a.range_m) and math.isnan(b.range_m))
    assert a.sigma_log_range == b.sigma_log_range
    assert type(a.cues) is type(b.cues)
    for k in ("Q", "D", "C_clo"):
        assert getattr(a.cues, k) == getattr(b.cues, k)
    if isinstance(a.cues, ProbeCues):
        np.testing.assert_array_equal(a.cues.tau, b.cues.tau)  # NaN == NaN here
        np.testing.assert_array_equal(a.cues.q, b.cues.q)
    else:
        assert a.cues.xi_bar == b.cues.xi_bar


@pytest.mark.parametrize("ranged", [True, False])
@pytest.mark.parametrize("state", [False, True])
def test_measurement_round_trips_every_field_exactly(ranged: bool, state: bool) -> None:
    cues = AcousticState(Q=0.7, D=0.2, C_clo=0.9, xi_bar=0.6) if state else None
    m = _measurement(ranged, cues)
    payload = encode_report(StepReport("b", m.t_k, m.utc, m, simulated=True))
    got = decode_report(payload, "b")
    assert (got.array_id, got.t_k, got.utc, got.simulated) == ("b", 1.25, UTC, True)
    assert got.utc.ns == UTC.ns  # integer ns, no float rounding
    assert got.measurement is not None
    _same(m, got.measurement)
    assert got.measurement.has_range is ranged


def test_tick_round_trips() -> None:
    got = decode_report(encode_report(StepReport("a", 3.5, UTC, None, None)))
    assert got == StepReport("a", 3.5, UTC, None, None)


def _good() -> dict:
    m = _measurement()
    return json.loads(encode_report(StepReport("b", m.t_k, m.utc, m, False)))


def _bad_cases() -> list[tuple[str, bytes]]:
    def mod(**kw: object) -> bytes:
        d = _good() | kw
        return json.dumps(d).encode()

    nan_u = json.dumps(_good()).replace('"sigma_u_rad":', '"sigma_u_rad": NaN, "x":').encode()
    return [
        ("json", b"\xff\xfe not utf-8"),
        ("json", b"{\"v\": 1, "),
        ("json", b"[1, 2, 3]"),
        ("json", nan_u),                                   # a NaN literal
        ("json", mod(W="Infinity").replace(b'"Infinity"', b"Infinity")),
        ("json", b"[" * 100_000),
        ("version", mod(v=2)),
        ("version", mod(v=True)),
        ("kind", mod(kind="bearing")),
        ("kind", mod(cues={"kind": "other", "Q": 1, "D": 0, "C_clo": 1})),
        ("field", mod(array=7)),
        ("field", mod(u=[1.0, 0.0])),
        ("field", mod(u=["1", 0, 0])),
        ("field", mod(u=[None, 0.0, 1.0])),                # null where NaN is not allowed
        ("field", mod(utc_ns=1.5)),
        ("field", mod(utc_ns=-1)),
        ("field", mod(sigma_u_rad=None)),
        ("field", mod(t_k=True)),
        ("field", mod(simulated="yes")),
        ("field", {k: v for k, v in _good().items() if k != "origin"} and
         json.dumps({k: v for k, v in _good().items() if k != "origin"}).encode()),
        ("value", mod(u=[1.0, 1.0, 0.0])),                 # not a unit vector
        ("value", mod(sigma_u_rad=0.0)),
        ("value", mod(range_m=-3.0)),
        ("value", mod(range_m=None)),                      # no range with a finite sigma
        ("value", mod(W=0.0)),
        ("value", mod(t_k=10 ** 400)),
        ("value", mod(array="c")),                         # not the key's array
        ("too_big", b" " * (MAX_REPORT_BYTES + 1)),
    ]


def test_hostile_reports_are_refused_with_their_reason() -> None:
    seen = set()
    for reason, payload in _bad_cases():
        with pytest.raises(ReportError) as exc:
            decode_report(payload, "b")
        assert exc.value.reason == reason, (reason, payload[:120], exc.value)
        assert reason in REASONS
        seen.add(reason)
    assert seen == set(REASONS)


def test_random_corruptions_raise_only_report_error() -> None:
    rng = np.random.default_rng(3)
    good = bytearray(encode_report(StepReport("b", 1.25, UTC, _measurement(), False)))
    outcomes = {"ok": 0, **{r: 0 for r in REASONS}}
    for _ in range(2000):
        b = bytearray(good)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
            b[i] = int(rng.integers(0, 256))
        try:
            decode_report(bytes(b), "b")
            outcomes["ok"] += 1
        except ReportError as exc:
            outcomes[exc.reason] += 1
    assert outcomes["json"] > 0 and sum(outcomes.values()) == 2000


def _extra(m: Measurement, index: int, u: np.ndarray, sigma: float) -> Measurement:
    return Measurement(array_id=m.array_id, t_k=m.t_k, utc=m.utc, u=u, origin=m.origin,
                       sigma_u_rad=sigma, range_m=math.nan, sigma_log_range=math.inf,
                       W=m.W, alpha=m.alpha, cues=m.cues, source_index=index)


def test_further_sources_round_trip_and_old_reports_still_read() -> None:
    m = _measurement()
    e1 = _extra(m, 1, np.array([0.0, 0.6, 0.8]), 0.021)
    e2 = _extra(m, 2, np.array([-0.6, 0.0, 0.8]), 0.05)
    payload = encode_report(StepReport("b", m.t_k, m.utc, m, simulated=True, extra=(e1, e2)))
    got = decode_report(payload, "b")
    assert [x.source_index for x in got.measurements] == [0, 1, 2]
    for a, b in zip((m, e1, e2), got.measurements, strict=True):
        _same(a, b)
    # a report without the field (every report before it) reads with no extras, and an
    # old reader's view of the new one is the dominant measurement exactly
    d = json.loads(payload)
    assert len(d.pop("extra")) == 2
    old = decode_report(json.dumps(d).encode(), "b")
    assert old.extra == () and old.measurements == [old.measurement]
    _same(old.measurement, got.measurement)
    # no extras: the payload is what it was before the field existed
    plain = encode_report(StepReport("b", m.t_k, m.utc, m, simulated=True))
    assert b"extra" not in plain


@pytest.mark.parametrize("extra, reason", [
    ("x", "field"),
    ([1], "field"),
    ([{"u": [0, 0, 1], "sigma_u_rad": 0.1}], "field"),
    ([{"source_index": 0, "u": [0, 0, 1], "sigma_u_rad": 0.1}], "field"),
    ([{"source_index": True, "u": [0, 0, 1], "sigma_u_rad": 0.1}], "field"),
    ([{"source_index": 1, "u": [0, 0, 2], "sigma_u_rad": 0.1}], "value"),
    ([{"source_index": 1, "u": [0, 0, 1], "sigma_u_rad": -0.1}], "value"),
    ([{"source_index": 1, "u": [0, 1], "sigma_u_rad": 0.1}], "field"),
    ([{"source_index": 1, "u": [0, 0, 1], "sigma_u_rad": 0.1}] * 17, "field"),
])
def test_bad_further_sources_are_refused_with_a_reason(extra: object, reason: str) -> None:
    m = _measurement()
    d = json.loads(encode_report(StepReport("b", m.t_k, m.utc, m)))
    d["extra"] = extra
    with pytest.raises(ReportError) as err:
        decode_report(json.dumps(d).encode(), "b")
    assert err.value.reason == reason


def test_extras_must_be_bearing_only_further_sources_of_the_step() -> None:
    m = _measurement()
    with pytest.raises(ValueError, match="need the dominant"):
        encode_report(StepReport("b", m.t_k, m.utc, None, extra=(_extra(m, 1, m.u, 0.1),)))
    with pytest.raises(ValueError, match="bearing-only"):
        encode_report(StepReport("b", m.t_k, m.utc, m, extra=(m,)))


def test_detection_scores_round_trip_and_absent_ones_read_as_nan() -> None:
    m = replace(_measurement(), detection_score=14.5)
    e1 = replace(_extra(m, 1, np.array([0.0, 0.6, 0.8]), 0.021), detection_score=11.25)
    got = decode_report(encode_report(StepReport("b", m.t_k, m.utc, m, simulated=True,
                                                 extra=(e1,))), "b")
    assert [x.detection_score for x in got.measurements] == [14.5, 11.25]
    plain = decode_report(encode_report(StepReport("b", m.t_k, m.utc, _measurement(),
                                                   simulated=True)), "b")
    assert math.isnan(plain.measurement.detection_score)
    d = json.loads(encode_report(StepReport("b", m.t_k, m.utc, m, simulated=True)))
    d["score"] = "high"
    with pytest.raises(ReportError) as err:
        decode_report(json.dumps(d).encode(), "b")
    assert err.value.reason == "field"
