"""Session directories: `meta.toml`, `audio.wav`, `truth.csv`.

A session is a directory that any audio tool can open. This module reads and
writes them, for the runtime and the simulator alike. Every
failure to read raises `SessionError` whose message names the file and the
problem.

Value checks: meta.toml's fs (1..1 000 000 Hz), mic count (up to the wire format's 256),
mic positions (finite), full_scale_pa (finite, > 0), site lat [-90, 90], lon [-180, 180],
alt_amsl [-500, 9000] m and yaw_deg [-360, 360]; every sample of audio.wav finite and
within MAX_ABS_SAMPLE (16) x full scale (the first bad one is named by frame, time and
channel); every truth.csv value finite (named by row and column). An audio.wav shorter
than meta.toml says ([recording] frames of `cuas record`, or [scene] duration_s of a
`cuas sim` session), or one whose data chunk was cut short, is an error, or with
`allow_short=True` a warning (logger "cuas.session") giving the real length, and the
frames that are there are read.

Glossary: M microphones, N samples, K truth rows.
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf
import tomli_w

from adapters.clock import DEFAULT_SESSION_UTC_START, Utc
from adapters.toml_file import read_toml
from adapters.types import ArrayGeometry
from adapters.wire import MAX_ABS_SAMPLE, MAX_CHANNELS, MAX_FS

_log = logging.getLogger("cuas.session")

META_FILE = "meta.toml"
AUDIO_FILE = "audio.wav"
TRUTH_FILE = "truth.csv"
SAMPLE_FORMATS = {"int16": "PCM_16", "float32": "FLOAT", "int32": "PCM_32"}
TRUTH_HEADER = ["t", "x", "y", "z", "present"]


class SessionError(ValueError):
    """A session directory is missing a part or a part is malformed (a ValueError: the
    command line turns it into one line `cuas COMMAND: error: PATH: problem`, exit 2)."""


@dataclass(frozen=True)
class Site:
    """Where the array stands: WGS84 lat/lon (deg), altitude AMSL (m) of the array origin,
    and yaw_deg, the compass bearing (deg clockwise from true north) of the array frame's +y axis
    (0 = the array frame is ENU). gcs_plugin.cues.geo converts with exactly this convention."""

    name: str
    lat: float
    lon: float
    alt_amsl: float
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Truth:
    """Ground truth of a session.

    One drone: K rows, one per time. Several drones: one row per drone per time, and
    `drone` says whose row it is (truth.csv's `drone` column); `for_drone(i)` is drone
    i's own one-drone Truth. `position_at`/`present_at` answer for a one-drone truth
    only (a truth of several drones raises ValueError naming `for_drone`).

    Attributes:
        t: (K,) float64 seconds since stream start (sample index / fs).
        pos: (K, 3) float64 ENU metres in the array frame.
        present: (K,) bool, whether the drone is there (audible) at t.
        drone: (K,) int64 drone index (>= 0) of each row, or None for a one-drone truth
            (the format without a `drone` column).
    """

    t: np.ndarray
    pos: np.ndarray
    present: np.ndarray
    drone: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.t.ndim != 1 or self.pos.shape != (self.t.shape[0], 3):
            raise ValueError(f"truth shapes disagree: t {self.t.shape}, pos {self.pos.shape}")
        if self.present.shape != self.t.shape:
            raise ValueError(f"truth present shape {self.present.shape} != t {self.t.shape}")
        if self.drone is not None:
            if self.drone.shape != self.t.shape:
                raise ValueError(f"truth drone shape {self.drone.shape} != t {self.t.shape}")
            if self.drone.size and int(np.min(self.drone)) < 0:
                raise ValueError(f"truth drone index {int(np.min(self.drone))} < 0")

    @property
    def drones(self) -> tuple[int, ...]:
        """The drone indices, ascending: (0,) for a one-drone truth."""
        if self.drone is None:
            return (0,)
        return tuple(int(v) for v in np.unique(self.drone))

    def for_drone(self, index: int) -> Truth:
        """Drone `index`'s rows as a one-drone Truth (itself for a one-drone truth and 0).

        Raises:
            ValueError: no such drone (the message lists the drones there are).
        """
        if index not in self.drones:
            raise ValueError(f"truth has no drone {index}; drones: {list(self.drones)}")
        if self.drone is None:
            return self
        rows = self.drone == index
        return Truth(t=self.t[rows].copy(), pos=self.pos[rows].copy(),
                     present=self.present[rows].copy())

    @classmethod
    def of_drones(cls, truths: list[Truth]) -> Truth:
        """One truth of several drones from each drone's one-drone truth (drone i =
        truths[i]), rows ordered by time, then drone. One truth is returned as it is."""
        if len(truths) == 1:
            return truths[0]
        if not truths or any(tr.drone is not None for tr in truths):
            raise ValueError("of_drones takes one or more one-drone truths")
        t = np.concatenate([tr.t for tr in truths])
        drone = np.concatenate([np.full(tr.t.size, i, dtype=np.int64)
                                for i, tr in enumerate(truths)])
        order = np.lexsort((drone, t))
        return cls(t=t[order], pos=np.concatenate([tr.pos for tr in truths])[order],
                   present=np.concatenate([tr.present for tr in truths])[order],
                   drone=drone[order])

    def _one(self, what: str) -> None:
        if self.drone is not None:
            raise ValueError(f"{what} of a truth of drones {list(self.drones)}: pick one "
                             "with for_drone(i)")

    def position_at(self, t: np.ndarray | float) -> np.ndarray:
        """Linearly interpolated truth position(s): (3,) for a scalar t, (T, 3) for (T,)."""
        self._one("position_at")
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.stack([np.interp(tt, self.t, self.pos[:, a]) for a in range(3)], axis=-1)
        return out[0] if np.ndim(t) == 0 else out

    def present_at(self, t: np.ndarray | float) -> np.ndarray:
        """Nearest-row presence flag(s) at t."""
        self._one("present_at")
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        idx = np.clip(np.searchsorted(self.t, tt), 0, len(self.t) - 1)
        prev = np.clip(idx - 1, 0, len(self.t) - 1)
        pick = np.where(np.abs(self.t[prev] - tt) < np.abs(self.t[idx] - tt), prev, idx)
        out = self.present[pick]
        return out[0] if np.ndim(t) == 0 else out


@dataclass(frozen=True)
class Session:
    """An in-memory session.

    Attributes:
        geometry: the array (positions, fs, id).
        audio: (M, N) float32 in digital full-scale units (1.0 = full scale).
        sample_format: "int16", "float32" or "int32" (how audio.wav stores it).
        full_scale_pa: pascals at digital full scale.
        site: the array's site.
        scene: the [scene] table (name, drone, trajectory, seed, ...).
        truth: ground truth, or None for a real recording without it.
        extra: any other top-level tables of meta.toml (kept on round trips).
        utc_start: UTC of sample 0 (meta.toml `[stream] utc_start`, RFC 3339), or None
            when the session records none (see `utc0`).
        simulated: the audio is simulated (`[stream] simulated`; a session without it is
            simulated when its [scene] has `sim_version`, as `cuas sim` writes).
    """

    geometry: ArrayGeometry
    audio: np.ndarray
    sample_format: str
    full_scale_pa: float
    site: Site
    scene: dict[str, Any] = field(default_factory=dict)
    truth: Truth | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    utc_start: Utc | None = None
    simulated: bool = False

    @property
    def fs(self) -> int:
        return self.geometry.fs

    @property
    def utc0(self) -> Utc:
        """UTC of sample 0: `utc_start`, or DEFAULT_SESSION_UTC_START (2025-01-01T00:00:00Z)
        for a session that records none."""
        return self.utc_start if self.utc_start is not None else DEFAULT_SESSION_UTC_START

    @property
    def duration_s(self) -> float:
        return float(self.audio.shape[1]) / self.fs


def write_session(session: Session, out_dir: str | Path) -> Path:
    """Write `session` into directory `out_dir` (created). Returns the directory path.

    Raises SessionError if the sample format is unknown or audio clips.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if session.sample_format not in SAMPLE_FORMATS:
        raise SessionError(
            f"{out / META_FILE}: sample_format {session.sample_format!r} not one of "
            f"{sorted(SAMPLE_FORMATS)}"
        )
    audio = np.asarray(session.audio, dtype=np.float32)
    if audio.ndim != 2 or audio.shape[0] != session.geometry.n_mics:
        raise SessionError(
            f"audio must be (M={session.geometry.n_mics}, N), got {audio.shape}"
        )
    meta: dict[str, Any] = dict(session.extra)
    meta["array"] = {
        "id": session.geometry.array_id,
        "fs": session.geometry.fs,
        "sample_format": session.sample_format,
        "mic_positions": session.geometry.mic_positions.tolist(),
        "full_scale_pa": float(session.full_scale_pa),
    }
    meta["site"] = {
        "name": session.site.name,
        "lat": float(session.site.lat),
        "lon": float(session.site.lon),
        "alt_amsl": float(session.site.alt_amsl),
        "yaw_deg": float(session.site.yaw_deg),
    }
    meta["scene"] = dict(session.scene)
    stream: dict[str, Any] = {"simulated": bool(session.simulated)}
    if session.utc_start is not None:
        stream["utc_start"] = session.utc_start.isoformat(9)
    meta["stream"] = stream
    (out / META_FILE).write_text(tomli_w.dumps(meta))
    if session.sample_format == "int16":
        pcm = np.clip(np.round(audio.T * 32768.0), -32768, 32767).astype(np.int16)
        sf.write(out / AUDIO_FILE, pcm, session.fs, subtype="PCM_16")
    elif session.sample_format == "int32":
        pcm32 = np.clip(np.round(audio.T.astype(np.float64) * 2147483648.0),
                        -2147483648, 2147483647).astype(np.int32)
        sf.write(out / AUDIO_FILE, pcm32, session.fs, subtype="PCM_32")
    else:
        sf.write(out / AUDIO_FILE, audio.T, session.fs, subtype="FLOAT")
    if session.truth is not None:
        write_truth(session.truth, out / TRUTH_FILE)
    elif (out / TRUTH_FILE).exists():
        (out / TRUTH_FILE).unlink()
    return out


def _require(table: dict[str, Any], key: str, path: Path, section: str) -> Any:
    if key not in table:
        raise SessionError(f"{path}: [{section}] is missing key {key!r}")
    return table[key]


def read_meta(session_dir: str | Path) -> dict[str, Any]:
    """Parse meta.toml of a session directory; SessionError naming the file on failure."""
    d = Path(session_dir)
    path = d / META_FILE
    if not d.exists():
        raise SessionError(f"{d}: not a session directory (does not exist)")
    if not d.is_dir():
        raise SessionError(f"{d}: not a session directory (a file, not a directory)")
    if not path.is_file() and not (d / AUDIO_FILE).is_file():
        raise SessionError(f"{d}: not a session directory (no {META_FILE}, no {AUDIO_FILE})")
    if not path.is_file():
        raise SessionError(f"{path}: missing (a session needs meta.toml)")
    return read_toml(path, SessionError)


def check_wav_complete(path: Path, allow_short: bool = False) -> None:
    """SessionError if a RIFF/WAVE file holds fewer data bytes than its `data` chunk declares
    (a copy cut short, or a recorder killed mid-write); other containers are not checked
    (libsndfile reads a truncated WAV without complaint, as if it were shorter).
    `allow_short`: a warning with the frames held instead of the error."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return
        offset, block_align = 12, 0
        while offset + 8 <= size:
            fh.seek(offset)
            cid, n = fh.read(4), int.from_bytes(fh.read(4), "little")
            if cid == b"fmt " and n >= 14:
                block_align = int.from_bytes(fh.read(14)[12:14], "little")
            if cid == b"data":
                held = size - offset - 8
                if n not in (0, 0xFFFFFFFF) and held < n:
                    frames = f" ({held // block_align} of {n // block_align} frames)" \
                        if block_align else ""
                    msg = (f"{path}: truncated: the data chunk declares {n} bytes, "
                           f"the file holds {held}{frames}")
                    if not allow_short:
                        raise SessionError(msg + " (--allow-short reads what is there)")
                    _log.warning("%s; reading what is there (allow_short)", msg)
                return
            offset += 8 + n + (n & 1)


def write_truth(truth: Truth, path: Path) -> None:
    """Write truth.csv: `t,x,y,z,present` (6 decimals), plus a `drone` column only for a
    truth of several drones (`Truth.drone` not None)."""
    multi = truth.drone is not None
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRUTH_HEADER + (["drone"] if multi else []))
        for k in range(len(truth.t)):
            row = [f"{truth.t[k]:.6f}", f"{truth.pos[k, 0]:.6f}", f"{truth.pos[k, 1]:.6f}",
                   f"{truth.pos[k, 2]:.6f}", int(bool(truth.present[k]))]
            if truth.drone is not None:
                row.append(int(truth.drone[k]))
            w.writerow(row)


def read_truth(path: Path) -> Truth:
    """Read truth.csv (`t,x,y,z[,present[,drone]]`).

    Without a `drone` column: one drone, t strictly increasing. With it: one row per
    drone per time, each drone's t strictly increasing, drone a non-negative integer.
    """
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise SessionError(f"{path}: cannot read ({exc})") from exc
    if not rows:
        raise SessionError(f"{path}: empty (expected header t,x,y,z[,present[,drone]])")
    header = [h.strip() for h in rows[0]]
    if header[:4] != ["t", "x", "y", "z"]:
        raise SessionError(f"{path}: header {header} does not start with t,x,y,z")
    has_present = len(header) >= 5 and header[4] == "present"
    has_drone = has_present and len(header) >= 6 and header[5] == "drone"
    width = 6 if has_drone else 5 if has_present else 4
    try:
        body = np.array([[float(v) for v in r[:width]] for r in rows[1:] if r],
                        dtype=np.float64)
    except (ValueError, IndexError) as exc:
        raise SessionError(f"{path}: malformed row ({exc})") from exc
    if body.ndim != 2 or body.shape[0] < 1:
        raise SessionError(f"{path}: no data rows")
    if body.shape[1] != width:
        raise SessionError(f"{path}: rows have {body.shape[1]} values, header {header} "
                           f"needs {width}")
    if not np.all(np.isfinite(body)):
        r, c = (int(v) for v in np.argwhere(~np.isfinite(body))[0])
        raise SessionError(f"{path}: row {r + 2}, column {header[c]}: {body[r, c]} is not a "
                           "finite number")
    present = body[:, 4] > 0.5 if has_present else np.ones(body.shape[0], dtype=bool)
    if not has_drone:
        if np.any(np.diff(body[:, 0]) <= 0):
            raise SessionError(f"{path}: column t is not strictly increasing")
        return Truth(t=body[:, 0].copy(), pos=body[:, 1:4].copy(), present=present)
    dcol = body[:, 5]
    bad = np.flatnonzero((dcol < 0) | (dcol != np.round(dcol)))
    if bad.size:
        raise SessionError(f"{path}: row {int(bad[0]) + 2}, column drone: {dcol[bad[0]]} is "
                           "not a drone index (an integer >= 0)")
    drone = dcol.astype(np.int64)
    for i in np.unique(drone):
        if np.any(np.diff(body[drone == i, 0]) <= 0):
            raise SessionError(f"{path}: column t is not strictly increasing for drone {i}")
    return Truth(t=body[:, 0].copy(), pos=body[:, 1:4].copy(), present=present, drone=drone)


def _number(table: dict[str, Any], key: str, path: Path, section: str, lo: float, hi: float,
            default: Any = ...) -> float:
    """table[key] as a float in [lo, hi]; SessionError naming file, table, key and value."""
    v = table.get(key, default) if default is not ... else _require(table, key, path, section)
    if isinstance(v, bool) or not isinstance(v, int | float) or not (lo <= v <= hi) \
            or not math.isfinite(v):
        r = repr(v)
        r = r if len(r) <= 40 else f"{r[:20]}... ({len(r)} characters)"
        raise SessionError(f"{path}: [{section}] {key} = {r}: expected a number in "
                           f"[{lo:g}, {hi:g}]")
    return float(v)


def _expected_frames(meta: dict[str, Any], fs: int) -> tuple[int, str] | None:
    """How many frames meta.toml says audio.wav has, and where it says so (None: it does not)."""
    rec = meta.get("recording")
    if isinstance(rec, dict) and isinstance(rec.get("frames"), int) \
            and not isinstance(rec.get("frames"), bool):
        return int(rec["frames"]), "[recording] frames"
    scene = meta.get("scene")
    if isinstance(scene, dict) and "sim_version" in scene:
        dur = scene.get("duration_s")
        if isinstance(dur, int | float) and not isinstance(dur, bool) and 0 < dur < 1e7:
            return int(math.floor(float(dur) * fs + 1e-6)), "[scene] duration_s"
    return None


def check_audio_values(audio: np.ndarray, path: Path, fs: int, first_frame: int = 0) -> None:
    """SessionError naming the first frame (and its time) and channel of `audio` (M, n)
    whose sample is NaN, infinite or beyond MAX_ABS_SAMPLE x full scale."""
    bad = ~np.isfinite(audio)
    bad |= np.abs(np.where(bad, 0.0, audio)) > MAX_ABS_SAMPLE
    if not bad.any():
        return
    cols = np.flatnonzero(bad.any(axis=0))
    n = int(cols[0])
    ch = int(np.flatnonzero(bad[:, n])[0])
    v = float(audio[ch, n])
    what = "NaN" if math.isnan(v) else "infinite" if math.isinf(v) else \
        f"{v:.6g}, beyond {MAX_ABS_SAMPLE:g} x full scale"
    frame = first_frame + n
    raise SessionError(f"{path}: frame {frame} (t = {frame / fs:.6f} s), channel {ch}: sample "
                       f"is {what} (bad samples in {len(cols)} frame(s))")


def read_session(session_dir: str | Path, *, load_audio: bool = True,
                 allow_short: bool = False) -> Session:
    """Read a session directory.

    Args:
        session_dir: the directory.
        load_audio: if False, `audio` is an empty (M, 0) array (metadata and truth only;
            the samples are then not checked).
        allow_short: an audio.wav shorter than meta.toml says (or cut short inside its
            data chunk) is read as far as it goes, with a warning giving its real length,
            instead of an error (`cuas replay --allow-short`).

    Raises:
        SessionError: a part is missing or malformed or a value out of its range; the
            message names the file (and the key, row or frame) and the problem.
    """
    d = Path(session_dir)
    meta = read_meta(d)
    mpath = d / META_FILE
    arr = meta.get("array")
    if not isinstance(arr, dict):
        raise SessionError(f"{mpath}: missing table [array]")
    site_t = meta.get("site")
    if not isinstance(site_t, dict):
        raise SessionError(f"{mpath}: missing table [site]")
    fs = _require(arr, "fs", mpath, "array")
    if isinstance(fs, bool) or not isinstance(fs, int | float) or not 0 < fs <= MAX_FS \
            or fs != int(fs):
        raise SessionError(f"{mpath}: [array] fs = {fs!r}: expected a sample rate in Hz "
                           f"(an integer 1..{MAX_FS})")
    raw_pos = _require(arr, "mic_positions", mpath, "array")
    if isinstance(raw_pos, list) and len(raw_pos) > MAX_CHANNELS:
        raise SessionError(f"{mpath}: [array] mic_positions: {len(raw_pos)} mics, at most "
                           f"{MAX_CHANNELS} (the wire format's channel limit)")
    try:
        pos = np.asarray(raw_pos, dtype=float)
        if pos.ndim == 2 and not np.all(np.isfinite(pos)):
            raise ValueError("mic_positions must be finite numbers (metres)")
        geometry = ArrayGeometry(mic_positions=pos, fs=int(fs),
                                 array_id=str(_require(arr, "id", mpath, "array")))
    except (ValueError, TypeError, OverflowError) as exc:
        raise SessionError(f"{mpath}: [array] invalid ({exc})") from exc
    sample_format = str(_require(arr, "sample_format", mpath, "array"))
    if sample_format not in SAMPLE_FORMATS:
        raise SessionError(
            f"{mpath}: [array] sample_format {sample_format!r} not one of {sorted(SAMPLE_FORMATS)}"
        )
    full_scale_pa = _number(arr, "full_scale_pa", mpath, "array", 1e-6, 1e9)
    site = Site(
        name=str(_require(site_t, "name", mpath, "site")),
        lat=_number(site_t, "lat", mpath, "site", -90.0, 90.0),
        lon=_number(site_t, "lon", mpath, "site", -180.0, 180.0),
        alt_amsl=_number(site_t, "alt_amsl", mpath, "site", -500.0, 9000.0),
        yaw_deg=_number(site_t, "yaw_deg", mpath, "site", -360.0, 360.0, 0.0),
    )
    apath = d / AUDIO_FILE
    if not apath.is_file():
        raise SessionError(f"{apath}: missing (a session needs audio.wav)")
    try:
        info = sf.info(str(apath))
    except RuntimeError as exc:
        raise SessionError(f"{apath}: not a readable audio file ({exc})") from exc
    if info.channels != geometry.n_mics:
        raise SessionError(
            f"{apath}: has {info.channels} channels, meta.toml lists {geometry.n_mics} mics"
        )
    if info.samplerate != geometry.fs:
        raise SessionError(f"{apath}: sample rate {info.samplerate} Hz, "
                           f"meta.toml says {geometry.fs}")
    check_wav_complete(apath, allow_short)
    want = _expected_frames(meta, geometry.fs)
    if want is not None and info.frames < want[0]:
        msg = (f"{apath}: {info.frames} frames ({info.frames / geometry.fs:.3f} s), meta.toml "
               f"{want[1]} says {want[0]} ({want[0] / geometry.fs:.3f} s)")
        if not allow_short:
            raise SessionError(f"{msg}: shorter than recorded (--allow-short reads the "
                               f"{info.frames} frames)")
        _log.warning("%s: reading the %d frames there are (allow_short)", msg, info.frames)
    if load_audio:
        try:
            data, _ = sf.read(str(apath), dtype="float32", always_2d=True)
        except RuntimeError as exc:
            raise SessionError(f"{apath}: cannot decode ({exc})") from exc
        audio = np.ascontiguousarray(data.T)
        check_audio_values(audio, apath, geometry.fs)
    else:
        audio = np.zeros((geometry.n_mics, 0), dtype=np.float32)
    tpath = d / TRUTH_FILE
    truth = read_truth(tpath) if tpath.exists() else None
    scene = meta.get("scene", {})
    extra = {k: v for k, v in meta.items() if k not in ("array", "site", "scene", "stream")}
    utc_start, simulated = _read_stream(meta, mpath, scene)
    return Session(geometry=geometry, audio=audio, sample_format=sample_format,
                   full_scale_pa=full_scale_pa, site=site, scene=dict(scene), truth=truth,
                   extra=extra, utc_start=utc_start, simulated=simulated)


def _read_stream(meta: dict[str, Any], mpath: Path, scene: Any) -> tuple[Utc | None, bool]:
    """The [stream] table: (utc_start or None, simulated)."""
    stream = meta.get("stream", {})
    if not isinstance(stream, dict):
        raise SessionError(f"{mpath}: [stream] must be a table, got {stream!r}")
    utc_start = None
    if "utc_start" in stream:
        try:
            utc_start = Utc.parse(str(stream["utc_start"]))
        except ValueError as exc:
            raise SessionError(f"{mpath}: [stream] utc_start: {exc}") from None
    simulated = stream.get("simulated", isinstance(scene, dict) and "sim_version" in scene)
    if not isinstance(simulated, bool):
        raise SessionError(f"{mpath}: [stream] simulated must be true or false, "
                           f"got {simulated!r}")
    return utc_start, simulated


def read_audio_frames(session_dir: str | Path, start: int, stop: int) -> np.ndarray:
    """Read frames [start, stop) of audio.wav as (M, n) float32 without loading the whole file."""
    apath = Path(session_dir) / AUDIO_FILE
    try:
        data, fs = sf.read(str(apath), start=start, stop=stop, dtype="float32",
                           always_2d=True)
    except RuntimeError as exc:
        raise SessionError(f"{apath}: cannot read frames {start}:{stop} ({exc})") from exc
    out = np.ascontiguousarray(data.T)
    check_audio_values(out, apath, int(fs), first_frame=start)
    return out
