"""`cuas import RECORDING... --array PRESET|--geometry FILE --out DIR`: a field recording
becomes a session that replays, evaluates and plots like a simulated one.

    cuas import field/day1.wav --array uma16 --out sessions/day1 \\
        --start-utc 2026-05-01T10:00:00Z --site field1,47.3977,8.5456,488.0,0 \\
        --truth field/day1_gps.csv

RECORDING is one multichannel WAV/FLAC/RF64, or one mono file per mic in mic order.
The truth CSV conventions (t or utc; x,y,z in the array frame or lat,lon,alt_amsl)
are those of adapters.importer. Prints one line saying what was written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from adapters.arrays import PRESETS, resolve_array
from adapters.clock import Utc
from adapters.importer import import_recording
from adapters.session import Site, write_session
from adapters.zenoh_keys import check_key_name
from gcs_plugin.app.config import load_config


def _channels(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0-based channels like 1,2,3,4"
                                         ) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, nargs="+",
                        help="one multichannel WAV/FLAC/RF64, or one mono file per mic")
    g = parser.add_mutually_exclusive_group(required=True)
    g.add_argument("--array", choices=sorted(PRESETS), help="array preset")
    g.add_argument("--geometry", type=Path, metavar="FILE",
                   help="measured array (TOML, see adapters.arrays.load_geometry_file)")
    parser.add_argument("--out", type=Path, required=True, help="session directory to write")
    parser.add_argument("--channels", type=_channels, default=None, metavar="LIST",
                        help="0-based recording channel of each mic, e.g. 1,2,3,4 "
                             "(default: all when the file has M channels, else the preset's map)")
    parser.add_argument("--start-utc", type=Utc.parse, default=None, metavar="T",
                        help="UTC of the first sample, RFC 3339 (e.g. 2026-05-01T10:00:00Z)")
    parser.add_argument("--truth", type=Path, default=None, metavar="CSV",
                        help="truth: t|utc, x,y,z|lat,lon,alt_amsl[, present]")
    parser.add_argument("--config", type=Path, default=None,
                        help="site.toml: take [site] (and the array's full_scale_pa) from it")
    parser.add_argument("--site", default=None, metavar="NAME,LAT,LON,ALT[,YAW]",
                        help="where the array stood (deg WGS84, m AMSL, yaw deg of the array's "
                             "+y axis from north); default: --config's, else 'field',0,0,0")
    parser.add_argument("--array-id", default=None,
                        help="the session's array id (default: the preset's or file's name)")
    parser.add_argument("--full-scale-pa", type=float, default=None,
                        help="pascals at the recorder's digital full scale (default 20)")
    parser.add_argument("--fs", type=int, default=None,
                        help="accept this rate where the preset usually runs at another")


def _parse_site(text: str) -> Site:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (4, 5):
        raise ValueError(f"--site {text!r}: expected NAME,LAT,LON,ALT[,YAW]")
    try:
        nums = [float(v) for v in parts[1:]]
    except ValueError:
        raise ValueError(f"--site {text!r}: LAT,LON,ALT[,YAW] must be numbers") from None
    if not (-90 <= nums[0] <= 90 and -180 <= nums[1] <= 180):
        raise ValueError(f"--site {text!r}: latitude/longitude out of range")
    return Site(check_key_name("site", parts[0]), nums[0], nums[1], nums[2],
                nums[3] if len(nums) == 4 else 0.0)


def run(args: argparse.Namespace) -> int:
    array = resolve_array(args.array, args.geometry)
    site = Site("field", 0.0, 0.0, 0.0, 0.0)
    full_scale = 20.0
    array_id = args.array_id or array.name
    if args.config is not None:
        cfg = load_config(args.config)
        site = cfg.site
        match = [a for a in cfg.arrays if a.array_id == array_id]
        if match:
            site, full_scale = match[0].site, match[0].full_scale_pa
    if args.site is not None:
        site = _parse_site(args.site)
    if args.full_scale_pa is not None:
        if not args.full_scale_pa > 0:
            raise ValueError(f"--full-scale-pa {args.full_scale_pa}: expected > 0 Pa")
        full_scale = args.full_scale_pa
    check_key_name("array", array_id)
    session = import_recording(args.recording, array, array_id=array_id, site=site,
                               full_scale_pa=full_scale, channels=args.channels,
                               start_utc=args.start_utc, truth_csv=args.truth,
                               fs_override=args.fs)
    out = write_session(session, args.out)
    truth = "no truth" if session.truth is None else f"truth {len(session.truth.t)} rows"
    print(f"wrote {out}: {session.duration_s:.2f} s, {session.geometry.n_mics} mics "
          f"({array.name}), {session.fs} Hz {session.sample_format}, {truth}", file=sys.stderr)
    return 0
