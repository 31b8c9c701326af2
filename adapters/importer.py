"""Field recordings -> sessions (adapters.session): audio files from any recorder, an
array preset or measured geometry, and optional truth.

Audio: one multichannel WAV / FLAC / RF64 (anything libsndfile reads), or one mono
file per mic in mic order. Several files must agree in rate and length; a mismatch
is refused with one line naming the file. The mics are taken from the recording's
channels by, in this order: an explicit 0-based channel list; the identity when the
file has exactly M channels; the preset's channel map when the file has all of the
device's channels (e.g. the 6 channels of a ReSpeaker USB array -> channels 1-4).

The session's sample format follows the file: 16-bit PCM -> int16, 24/32-bit PCM
-> int32, float -> float32 (a 16-bit file therefore imports sample for sample).

Truth CSV (optional), one header row, then one row per fix, times increasing:

- time column, one of
  `t`   seconds since the recording's first sample (sample index / fs), or
  `utc` an RFC 3339 UTC time ("2026-05-01T10:00:03.250Z"); needs the recording's
        UTC start (`start_utc`), and t = utc - start_utc;
- position, one of
  `x,y,z`            metres in the array frame (ENU when the site's yaw is 0, z up,
                     origin at the array reference point), or
  `lat,lon,alt_amsl` WGS84 degrees and metres above mean sea level (e.g. a GPS log),
                     converted with pymap3d.geodetic2enu at the site's position and
                     rotated into the array frame by the site's yaw (the compass
                     bearing of the array's +y axis, as gcs_plugin.cues.geo);
- optional `present` (1/0): whether the drone is there; default 1.

Glossary: C channels in the recording, M microphones, N frames, K truth rows.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import soundfile as sf

from adapters.arrays import ArrayPreset
from adapters.clock import Utc
from adapters.session import Session, Site, Truth
from adapters.types import ArrayGeometry

_SUBTYPE_FORMAT = {"PCM_16": "int16", "PCM_S8": "int16", "PCM_U8": "int16",
                   "PCM_24": "int32", "PCM_32": "int32", "FLOAT": "float32",
                   "DOUBLE": "float32"}


class RecordingError(ValueError):
    """A recording or truth file cannot become a session (one line, naming the file)."""


def _info(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recording not found")
    try:
        return sf.info(str(path))
    except RuntimeError as exc:
        raise RecordingError(f"{path}: not an audio file libsndfile can read "
                           f"({str(exc).splitlines()[0]})") from None


def read_recording(paths: Sequence[str | Path]) -> tuple[np.ndarray, int, str]:
    """Read one multichannel file or one mono file per mic.

    Returns:
        (audio (C, N) float32 full-scale units, fs Hz, sample format for the session).

    Raises:
        FileNotFoundError / RecordingError: a file is missing, unreadable, or (several
        files) not mono, or its rate, length or sample type differs from the first's.
    """
    ps = [Path(p) for p in paths]
    if not ps:
        raise RecordingError("no recording given")
    infos = [_info(p) for p in ps]
    first = infos[0]
    if len(ps) > 1:
        for p, inf in zip(ps, infos, strict=True):
            if inf.channels != 1:
                raise RecordingError(f"{p}: has {inf.channels} channels; one file per mic must "
                                   "be mono (or give one multichannel file)")
            if inf.samplerate != first.samplerate:
                raise RecordingError(f"{p}: sample rate {inf.samplerate} Hz, {ps[0]} has "
                                   f"{first.samplerate} Hz (all mics must share one rate)")
            if inf.frames != first.frames:
                raise RecordingError(f"{p}: {inf.frames} frames, {ps[0]} has {first.frames} "
                                   "(the files of one recording must be equally long)")
            if inf.subtype != first.subtype:
                raise RecordingError(f"{p}: sample type {inf.subtype}, {ps[0]} has "
                                   f"{first.subtype}")
    if first.frames < 1:
        raise RecordingError(f"{ps[0]}: holds no frames")
    fmt = _SUBTYPE_FORMAT.get(first.subtype)
    if fmt is None:
        raise RecordingError(f"{ps[0]}: sample type {first.subtype} is not PCM or float "
                           f"(supported: {sorted(_SUBTYPE_FORMAT)})")
    cols = []
    for p in ps:
        data, _ = sf.read(str(p), dtype="float32", always_2d=True)
        cols.append(data.T)
    audio = np.ascontiguousarray(np.concatenate(cols, axis=0), dtype=np.float32)
    return audio, int(first.samplerate), fmt


def select_mics(audio: np.ndarray, array: ArrayPreset, channels: Sequence[int] | None = None,
                source: str = "recording") -> np.ndarray:
    """(C, N) recording -> (M, N) mics of `array` (see the module docstring for the rule).

    Raises:
        RecordingError: the channel count fits neither M nor the device, or a channel is
        out of range.
    """
    C = audio.shape[0]
    M = array.n_mics
    if channels is not None:
        chans = [int(c) for c in channels]
        if len(chans) != M:
            raise RecordingError(f"--channels {chans}: {len(chans)} channels for the {M} mics "
                               f"of {array.name!r}")
    elif C == M:
        chans = list(range(M))
    elif array.device_channels == C:
        chans = list(array.channels)
    else:
        dev = "" if array.device_channels is None else \
            f" or the device's {array.device_channels}"
        raise RecordingError(f"{source}: {C} channels, but {array.name!r} has {M} mics{dev}; "
                           "give --channels to say which channel carries each mic")
    bad = [c for c in chans if not 0 <= c < C]
    if bad:
        raise RecordingError(f"channels {bad} do not exist in {source} ({C} channels, 0-based)")
    return np.ascontiguousarray(audio[chans])


def geodetic_to_array(lat: np.ndarray, lon: np.ndarray, alt_amsl: np.ndarray,
                      site: Site) -> np.ndarray:
    """WGS84 (deg, deg, m AMSL) -> (K, 3) metres in the array frame of `site` (its yaw)."""
    e, n, u = pymap3d.geodetic2enu(np.asarray(lat, float), np.asarray(lon, float),
                                   np.asarray(alt_amsl, float), site.lat, site.lon,
                                   site.alt_amsl)
    yaw = math.radians(site.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    # inverse of gcs_plugin.cues.geo: e = x c + y s, n = -x s + y c
    x = np.asarray(e) * c - np.asarray(n) * s
    y = np.asarray(e) * s + np.asarray(n) * c
    return np.stack([x, y, np.asarray(u, float)], axis=-1)


def read_truth_csv(path: str | Path, site: Site, start_utc: Utc | None) -> Truth:
    """Read a truth CSV in any of the conventions of the module docstring.

    Raises:
        FileNotFoundError / RecordingError naming the file, the row or the column.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: truth CSV not found")
    with open(p, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and any(v.strip() for v in r)]
    if len(rows) < 2:
        raise RecordingError(f"{p}: needs a header and at least one row")
    header = [h.strip() for h in rows[0]]
    col = {h: i for i, h in enumerate(header)}
    if "t" in col:
        tkey = "t"
    elif "utc" in col:
        tkey = "utc"
        if start_utc is None:
            raise RecordingError(f"{p}: times are UTC; give the recording's start (--start-utc)")
    else:
        raise RecordingError(f"{p}: header {header} has no time column (t or utc)")
    if all(k in col for k in ("x", "y", "z")):
        pkeys = ("x", "y", "z")
    elif all(k in col for k in ("lat", "lon", "alt_amsl")):
        pkeys = ("lat", "lon", "alt_amsl")
    else:
        raise RecordingError(f"{p}: header {header} has neither x,y,z nor lat,lon,alt_amsl")
    t, pos, present = [], [], []
    for k, r in enumerate(rows[1:], start=2):
        try:
            if tkey == "t":
                t.append(float(r[col["t"]]))
            else:
                assert start_utc is not None
                t.append(Utc.parse(r[col["utc"]]).seconds_since(start_utc))
            pos.append([float(r[col[q]]) for q in pkeys])
            present.append(float(r[col["present"]]) > 0.5 if "present" in col else True)
        except (ValueError, IndexError) as exc:
            raise RecordingError(f"{p}: row {k}: {exc}") from None
    ta = np.asarray(t, dtype=np.float64)
    pa = np.asarray(pos, dtype=np.float64)
    if not (np.all(np.isfinite(ta)) and np.all(np.isfinite(pa))):
        raise RecordingError(f"{p}: non-finite values")
    if np.any(np.diff(ta) <= 0):
        k = int(np.argmax(np.diff(ta) <= 0)) + 3
        raise RecordingError(f"{p}: row {k}: time does not increase")
    if pkeys[0] == "lat":
        pa = geodetic_to_array(pa[:, 0], pa[:, 1], pa[:, 2], site)
    return Truth(t=ta, pos=pa, present=np.asarray(present, dtype=bool))


def import_recording(paths: Sequence[str | Path], array: ArrayPreset, *, array_id: str,
                     site: Site, full_scale_pa: float, channels: Sequence[int] | None = None,
                     start_utc: Utc | None = None, truth_csv: str | Path | None = None,
                     fs_override: int | None = None) -> Session:
    """Build a session from a recording (see the module docstring).

    Args:
        paths: one multichannel file, or one mono file per mic in mic order.
        array: the preset or measured array; its rate, if it has one, must match.
        array_id: the session's array id.
        site: where the array stood.
        full_scale_pa: pascals at digital full scale of the recorder.
        channels: 0-based recording channel of each mic (None: the module's rule).
        start_utc: UTC of the recording's first sample (None: not recorded).
        truth_csv: optional truth file.
        fs_override: accept a recording whose rate differs from the preset's usual one.

    Raises:
        RecordingError / FileNotFoundError with one line naming the file and the problem.
    """
    audio, fs, fmt = read_recording(paths)
    src = str(paths[0]) if len(paths) == 1 else f"{len(paths)} files"
    mics = select_mics(audio, array, channels, src)
    if array.fs is not None and fs != array.fs and fs_override != fs:
        raise RecordingError(f"{src}: sample rate {fs} Hz, {array.name!r} runs at {array.fs} Hz "
                           f"(pass --fs {fs} if the device was set to {fs} Hz)")
    truth = None if truth_csv is None else read_truth_csv(truth_csv, site, start_utc)
    scene: dict[str, Any] = {"name": "recording", "source": "cuas import",
                             "files": [Path(p).name for p in paths], "array_preset": array.name}
    extra: dict[str, Any] = {"recording": {"first_sample": 0, "frames": int(mics.shape[1])}}
    if start_utc is not None:
        extra["recording"] |= {"utc_start": start_utc.isoformat(9),
                               "capture_time_ns": int(start_utc.ns)}
    return Session(geometry=ArrayGeometry(array.mic_positions, fs, array_id), audio=mics,
                   sample_format=fmt, full_scale_pa=float(full_scale_pa), site=site,
                   scene=scene, truth=truth, extra=extra)
