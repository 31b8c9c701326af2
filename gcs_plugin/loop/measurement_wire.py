"""The wire format of an edge node's step reports: one JSON object per array step.

An edge node (`cuas run --role edge`) runs arrays' pipelines and, for every step, puts one
report on `cuas/<site>/array/<array>/measurements` (adapters.zenoh_keys.measurements_key);
the fusion node (`--role fusion`) decodes them into `gcs_plugin.loop.site_fusion.SiteFusion`.
A step that localized carries its `Measurement`; one that did not is a `tick` (the array's
clock moved on without a bearing: SiteFusion.tick), so the fusion releases scans exactly
as `--role all`, which feeds the steps themselves.

Version 1, UTF-8 JSON (strict: NaN and Infinity literals are refused; times are integer
nanoseconds since the Unix epoch):

    v                  1 (WIRE_VERSION)
    kind               "measurement" | "tick"
    array              array id (the key's <array> chunk; must match it)
    t_k                step time, s on the array's stream clock
    utc_ns             t_k in UTC, int ns
    simulated          true/false: the array's audio is simulated (its mic node's `info`);
                       null: not known yet
    -- kind "measurement" only (gcs_plugin.types.Measurement, every field):
    u                  [e, n, u] unit vector towards the source, site ENU
    origin             [e, n, u] the array's origin in the site frame, m
    sigma_u_rad        > 0, rad
    range_m            > 0, m; null: no range
    sigma_log_range    > 0; null: inf (no range, or a range not to be used)
    W, alpha           window s (> 0), feature weight
    score              optional: the multi-source front-end's detection score (Measurement.
                       detection_score); absent or null: NaN (not a detection)
    cues               {"kind": "probe", "Q", "D", "C_clo", "tau": [P], "q": [P]} (ProbeCues)
                       or {"kind": "state", "Q", "D", "C_clo", "xi_bar"} (AcousticState);
                       a cue number may be null (NaN: the step's own cue was undefined)
    extra              optional, kind "measurement" only: the step's further sources (a
                       multi-source front-end, gcs_plugin.loop.measurement.
                       measurements_from_step), a list of at most MAX_EXTRA objects
                       {"source_index": int >= 1, "u": [e, n, u], "sigma_u_rad": > 0,
                       "score": optional as above};
                       each is a bearing-only Measurement sharing the rest of the fields
                       with the dominant one (range null, sigma_log_range null). Absent:
                       none. A reader that predates the field ignores it (and sees the
                       dominant source only), and this reader reads reports without it.

`decode_report` never raises anything but `ReportError`, whose `reason` names what was
wrong (REASONS), so a receiver can drop and count any payload.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from adapters.clock import Utc
from gcs_plugin.types import AcousticState, Measurement, ProbeCues

__all__ = ["MAX_EXTRA", "MAX_REPORT_BYTES", "REASONS", "WIRE_VERSION", "ReportError", "StepReport",
           "decode_report", "encode_report"]

WIRE_VERSION = 1
MAX_REPORT_BYTES = 2 << 20
"""A report larger than this is refused before parsing (a 256-mic array's probe cues, 32640
pairs of tau and q, take ~1.3 MB)."""
MAX_EXTRA = 16
"""The most further sources one report may carry."""
MAX_PAIRS = 256 * 255 // 2
"""The most microphone pairs a ProbeCues may carry (the wire's 256 channels)."""
REASONS = ("too_big", "json", "version", "kind", "field", "value")
"""Why a report was refused: larger than MAX_REPORT_BYTES; not strict UTF-8 JSON (NaN or
Infinity literals included); another version; an unknown kind; a missing or mistyped field;
a value out of its range (e.g. u not a unit vector, sigma <= 0)."""


class ReportError(ValueError):
    """A report that cannot be decoded; `reason` is one of REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class StepReport:
    """One array step as an edge node reports it.

    Attributes:
        array_id: the array. t_k: step time, s on its stream clock. utc: t_k in UTC.
        measurement: the step's measurement, or None (a tick: the step did not localize).
        simulated: whether the array's audio is simulated (None: not known).
        extra: the step's further sources' measurements (source_index >= 1, bearings only,
            the same array, t_k, utc, origin, W, alpha and cues as `measurement`); only
            with a measurement.
    """

    array_id: str
    t_k: float
    utc: Utc
    measurement: Measurement | None = None
    simulated: bool | None = None
    extra: tuple[Measurement, ...] = ()

    @property
    def measurements(self) -> list[Measurement]:
        """The dominant measurement then the extras ([] for a tick)."""
        return [] if self.measurement is None else [self.measurement, *self.extra]


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _cues_dict(c: ProbeCues | AcousticState) -> dict[str, Any]:
    base = {"Q": _num(c.Q), "D": _num(c.D), "C_clo": _num(c.C_clo)}
    if isinstance(c, ProbeCues):
        return {"kind": "probe", **base,
                "tau": [_num(v) for v in np.asarray(c.tau, dtype=np.float64).reshape(-1)],
                "q": [_num(v) for v in np.asarray(c.q, dtype=np.float64).reshape(-1)]}
    if isinstance(c, AcousticState):
        return {"kind": "state", **base, "xi_bar": _num(c.xi_bar)}
    raise TypeError(f"cues must be ProbeCues or AcousticState, got {type(c).__name__}")


def encode_report(report: StepReport) -> bytes:
    """The JSON payload of a report (see the module docstring)."""
    d: dict[str, Any] = {"v": WIRE_VERSION,
                         "kind": "tick" if report.measurement is None else "measurement",
                         "array": report.array_id, "t_k": float(report.t_k),
                         "utc_ns": int(report.utc.ns), "simulated": report.simulated}
    m = report.measurement
    if m is not None:
        if m.array_id != report.array_id:
            raise ValueError(f"report of {report.array_id!r} carries a measurement of "
                             f"{m.array_id!r}")
        d |= {"u": [float(v) for v in m.u], "origin": [float(v) for v in m.origin],
              "sigma_u_rad": m.sigma_u_rad,
              "range_m": _num(m.range_m), "sigma_log_range": _num(m.sigma_log_range),
              "W": m.W, "alpha": m.alpha, "cues": _cues_dict(m.cues)}
        if math.isfinite(m.detection_score):
            d["score"] = m.detection_score
    if report.extra:
        if m is None:
            raise ValueError(f"report of {report.array_id!r}: extra sources need the "
                             "dominant measurement")
        if len(report.extra) > MAX_EXTRA:
            raise ValueError(f"report of {report.array_id!r}: {len(report.extra)} extra "
                             f"sources, at most {MAX_EXTRA}")
        for e in report.extra:
            if e.source_index < 1 or e.has_range or e.array_id != m.array_id \
                    or e.utc != m.utc:
                raise ValueError(f"report of {report.array_id!r}: extra source "
                                 f"{e.source_index} is not a bearing-only further source "
                                 "of the same array and step")
        d["extra"] = [{"source_index": e.source_index, "u": [float(v) for v in e.u],
                       "sigma_u_rad": e.sigma_u_rad}
                      | ({"score": e.detection_score} if math.isfinite(e.detection_score)
                         else {})
                      for e in report.extra]
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def _refuse_constant(name: str) -> float:
    raise ReportError("json", f"{name} is not a JSON number")


def _field(d: dict[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise ReportError("field", f"{where}: missing field {key!r}")
    return d[key]


def _real(d: dict[str, Any], key: str, where: str, nullable: bool = False) -> float:
    v = _field(d, key, where)
    if v is None and nullable:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ReportError("field", f"{where}: {key} = {str(v)[:40]!r} is not a number")
    try:
        f = float(v)
    except OverflowError:  # an integer too large for a float
        f = math.inf
    if not math.isfinite(f):
        raise ReportError("value", f"{where}: {key} is not a finite number")
    return f


def _reals(d: dict[str, Any], key: str, where: str, n: int | None, nullable: bool = False
           ) -> np.ndarray:
    v = _field(d, key, where)
    if not isinstance(v, list) or (n is not None and len(v) != n) or len(v) > MAX_PAIRS:
        want = f"{n} numbers" if n is not None else f"at most {MAX_PAIRS} numbers"
        raise ReportError("field", f"{where}: {key} is not a list of {want}")
    return np.array([_real({"x": x}, "x", f"{where}.{key}", nullable) for x in v],
                    dtype=np.float64)


def _cues(v: Any, where: str) -> ProbeCues | AcousticState:
    if not isinstance(v, dict):
        raise ReportError("field", f"{where}: cues is not an object")
    kind = v.get("kind")
    Q, D, C = (_real(v, k, f"{where}.cues", nullable=True) for k in ("Q", "D", "C_clo"))
    if kind == "probe":
        tau = _reals(v, "tau", f"{where}.cues", None, nullable=True)
        q = _reals(v, "q", f"{where}.cues", len(tau), nullable=True)
        return ProbeCues(Q=Q, D=D, C_clo=C, tau=tau, q=q)
    if kind == "state":
        return AcousticState(Q=Q, D=D, C_clo=C, xi_bar=_real(v, "xi_bar", f"{where}.cues",
                                                              nullable=True))
    raise ReportError("kind", f"{where}: cues kind {str(kind)[:40]!r} is not probe or state")


def decode_report(payload: bytes, array_id: str | None = None) -> StepReport:
    """Decode one report; `array_id`: the array its key names (the report must agree).

    Raises:
        ReportError: anything wrong, with its `reason` (REASONS) and a one-line message.
    """
    if len(payload) > MAX_REPORT_BYTES:
        raise ReportError("too_big", f"report of {len(payload)} bytes, at most "
                          f"{MAX_REPORT_BYTES}")
    try:
        d = json.loads(payload.decode("utf-8"), parse_constant=_refuse_constant)
    except ReportError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ReportError("json", f"not JSON ({str(exc)[:80]})") from None
    if not isinstance(d, dict):
        raise ReportError("json", "a report is a JSON object")
    if d.get("v") != WIRE_VERSION or isinstance(d.get("v"), bool):
        raise ReportError("version", f"version {str(d.get('v'))[:20]!r}, this node reads "
                          f"{WIRE_VERSION}")
    kind = d.get("kind")
    if kind not in ("measurement", "tick"):
        raise ReportError("kind", f"kind {str(kind)[:40]!r} is not measurement or tick")
    aid = _field(d, "array", "report")
    if not isinstance(aid, str) or not aid:
        raise ReportError("field", "report: array is not a non-empty string")
    if array_id is not None and aid != array_id:
        raise ReportError("value", f"report names array {aid[:40]!r} on the key of "
                          f"{array_id!r}")
    where = f"report of {aid!r}"
    t_k = _real(d, "t_k", where)
    ns = _field(d, "utc_ns", where)
    if isinstance(ns, bool) or not isinstance(ns, int) or not 0 <= ns < 1 << 63:
        raise ReportError("field", f"{where}: utc_ns is not an integer ns in [0, 2^63)")
    sim = d.get("simulated")
    if sim is not None and not isinstance(sim, bool):
        raise ReportError("field", f"{where}: simulated is not true, false or null")
    utc = Utc(ns)
    if kind == "tick":
        return StepReport(aid, t_k, utc, None, sim)
    try:
        srange = _real(d, "sigma_log_range", where, nullable=True)
        m = Measurement(array_id=aid, t_k=t_k, utc=utc, u=_reals(d, "u", where, 3),
                        origin=_reals(d, "origin", where, 3),
                        sigma_u_rad=_real(d, "sigma_u_rad", where),
                        range_m=_real(d, "range_m", where, nullable=True),
                        sigma_log_range=math.inf if math.isnan(srange) else srange,
                        W=_real(d, "W", where), alpha=_real(d, "alpha", where),
                        cues=_cues(_field(d, "cues", where), where),
                        detection_score=_score(d, where))
    except ReportError:
        raise
    except (ValueError, TypeError) as exc:
        raise ReportError("value", f"{where}: {str(exc)[:160]}") from None
    return StepReport(aid, t_k, utc, m, sim, _extra(d, m, where))


def _score(d: dict[str, Any], where: str) -> float:
    """The optional "score" (absent or null: NaN)."""
    if d.get("score") is None:
        return math.nan
    return _real(d, "score", where)


def _extra(d: dict[str, Any], m: Measurement, where: str) -> tuple[Measurement, ...]:
    v = d.get("extra")
    if v is None:
        return ()
    if not isinstance(v, list) or len(v) > MAX_EXTRA:
        raise ReportError("field", f"{where}: extra is not a list of at most {MAX_EXTRA} "
                          "objects")
    out = []
    for k, e in enumerate(v):
        w = f"{where}.extra[{k}]"
        if not isinstance(e, dict):
            raise ReportError("field", f"{w}: not an object")
        si = _field(e, "source_index", w)
        if isinstance(si, bool) or not isinstance(si, int) or not 1 <= si <= MAX_EXTRA:
            raise ReportError("field", f"{w}: source_index is not an integer in "
                              f"[1, {MAX_EXTRA}]")
        try:
            out.append(replace(m, u=_reals(e, "u", w, 3),
                               sigma_u_rad=_real(e, "sigma_u_rad", w), range_m=math.nan,
                               sigma_log_range=math.inf, source_index=si,
                               detection_score=_score(e, w)))
        except ReportError:
            raise
        except (ValueError, TypeError) as exc:
            raise ReportError("value", f"{w}: {str(exc)[:160]}") from None
    return tuple(out)
