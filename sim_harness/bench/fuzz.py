"""`make fuzz`: a long fuzz of the two parsers that take bytes from outside.

    python -m sim_harness.bench.fuzz [--wire N] [--config N] [--seed S] [--case-limit-s T]

1. The wire decoder (adapters.wire.decode_chunk): N inputs (default 1 000 000), each one of
   - a mutation of a valid payload (version 1 and version 2, every sample format, 1-8
     channels, 1-64 frames): bit flips, byte overwrites, header fields set to edge values
     (0, 1, 2^k - 1, 2^k, 2^31, 2^32 - 1, 2^63, 2^64 - 1), truncation, extension, or
     the CRC recomputed over a mutated header (so that version 2 checks the rest), or
   - random bytes (0-300 long, some starting with the magic),
   decoded with and without the receiver's bounds (expected channels/fs, max_frames).
   Only `WireError` may come out.
2. site.toml (gcs_plugin.app.config.load_config): N mutations (default 10 000) of the example
   and of a fuller config ([mavlink] with interceptor, [[cameras]], [sbs], [log]): a
   value replaced by an edge value (huge and 400-digit numbers, nan, inf, deep arrays,
   long strings, wrong types), lines deleted, duplicated or swapped, keys renamed, random
   bytes inserted, the file cut short. Only ValueError (the one-line config error) may come
   out, and no case may take longer than `--case-limit-s` (default 2 s; SIGALRM).

Prints one JSON object: inputs, seconds, exceptions found (type and a sample message)
per target; exit 1 if anything but the documented errors was found.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import struct
import sys
import tempfile
import time
import traceback
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from adapters.types import AudioChunk
from adapters.wire import HEADER, HEADER_LEN, MAGIC, WireError, decode_chunk, encode_chunk
from gcs_plugin.app.config import EXAMPLE_TOML, load_config

EDGE_INTS = [0, 1, 2, 3, 7, 8, 15, 16, 255, 256, 257, 1023, 1024, 65535, 65536, 1 << 20,
             (1 << 20) + 1, (1 << 31) - 1, 1 << 31, (1 << 32) - 1, 1 << 62, (1 << 63) - 1,
             1 << 63, (1 << 64) - 1]
"""Edge values written into header fields (masked to the field's width)."""

# offset, struct format of each header field (adapters.wire HEADER "<4sHHIIQQIB3s")
FIELDS = [(4, "<H"), (6, "<H"), (8, "<I"), (12, "<I"), (16, "<Q"), (24, "<Q"), (32, "<I"),
          (36, "<B")]

FULL_TOML = EXAMPLE_TOML.replace("enabled = false", "enabled = true") + """
[mavlink.interceptor]
follow_target = true
virtual_systems = true
virtual_sysid_base = 210
virtual_sysid_count = 10
rate_hz = 4.0

[[cameras]]
name = "ptz1"
lat = 47.3978
lon = 8.5457
alt_amsl = 490.0
mount_yaw_deg = 10.0
rate_hz = 5.0
latency_s = 0.1
mode = "pitchyaw"

[log]
tracks_csv = "tracks.csv"
"""

EDGE_VALUES = ["0", "-1", "1e308", "-1e308", "1e400", "nan", "inf", "-inf", "+nan", "-0.0",
               "9" * 400, "-" + "9" * 400, "0x7fffffffffffffff", "18446744073709551616",
               "true", "false", '""', '"' + "A" * 5000 + '"', '"\\u0000"', '"../../etc/passwd"',
               "[]", "[[]]", "[1, 2]", "{}", "{a = 1}", "[" * 300 + "]" * 300,
               "[" * 3000 + "]" * 3000, "1979-05-27T07:32:00Z", '"udpin:0.0.0.0:14550"',
               '"tcp/0.0.0.0:7447"', "[[0, 0, 0], [0, 0, 0], [0, 0, 0]]",
               "[" + ", ".join(["[0.1, 0.2, 0.3]"] * 300) + "]"]


def _valid_payloads(rng: random.Random) -> list[bytes]:
    """Valid v1 and v2 payloads of every sample format, 1-8 channels, 1-64 frames."""
    out = []
    nrng = np.random.default_rng(rng.randrange(1 << 30))
    for version in (1, 2):
        for fmt in ("int16", "float32", "int32"):
            for m, n in ((1, 1), (4, 16), (8, 64), (2, 33)):
                data = np.clip(0.3 * nrng.standard_normal((m, n)), -1, 1).astype(np.float32)
                ch = AudioChunk("rig1", rng.randrange(1 << 32), rng.randrange(1 << 40),
                                rng.randrange(1 << 62), 48000, data)
                out.append(encode_chunk(ch, fmt, version=version))
    return out


def _recrc(buf: bytearray) -> None:
    """Recompute a version-2 payload's CRC-32 over its (mutated) header and PCM."""
    if len(buf) >= HEADER_LEN + 4 and struct.unpack_from("<H", buf, 4)[0] == HEADER_LEN + 4:
        crc = zlib.crc32(bytes(buf[HEADER_LEN + 4:]), zlib.crc32(bytes(buf[:HEADER_LEN])))
        struct.pack_into("<I", buf, HEADER_LEN, crc)


def mutate_payload(seed: bytes, rng: random.Random) -> bytes:
    """One mutation of a valid payload (see the module docstring)."""
    buf = bytearray(seed)
    for _ in range(rng.choice((1, 1, 1, 2, 3, 8))):
        op = rng.randrange(7)
        if op == 0 and buf:  # bit flip
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:  # byte overwrite
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif op == 2 and len(buf) >= HEADER.size:  # header field set to an edge value
            off, fmt = rng.choice(FIELDS)
            width = struct.calcsize(fmt) * 8
            struct.pack_into(fmt, buf, off, rng.choice(EDGE_INTS) & ((1 << width) - 1))
        elif op == 3:  # truncate
            del buf[rng.randrange(len(buf) + 1):]
        elif op == 4:  # extend
            buf += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
        elif op == 5 and len(buf) >= HEADER_LEN + 4:  # float samples set to edge floats
            i = HEADER_LEN + 4 * rng.randrange((len(buf) - HEADER_LEN) // 4)
            struct.pack_into("<f", buf, i, rng.choice([float("nan"), float("inf"), -1e37,
                                                       3.4e38, 17.0, -16.5, 1e-45]))
        else:  # the magic kept, the rest random
            buf[:4] = MAGIC
    if rng.random() < 0.5:
        _recrc(buf)
    return bytes(buf)


def random_payload(rng: random.Random) -> bytes:
    n = rng.randrange(301)
    b = bytes(rng.getrandbits(8) for _ in range(n))
    return MAGIC + b if rng.random() < 0.3 else b


def fuzz_wire(n: int, seed: int) -> dict[str, Any]:
    """`n` decoder inputs; returns figures and the unexpected exceptions."""
    rng = random.Random(seed)
    seeds = _valid_payloads(rng)
    found: dict[str, str] = {}
    counts = {"decoded": 0, "wire_error": 0, "unexpected": 0}
    slowest = 0.0
    t0 = time.perf_counter()
    for k in range(n):
        p = random_payload(rng) if k % 8 == 0 else mutate_payload(rng.choice(seeds), rng)
        bounds = {} if rng.random() < 0.5 else {
            "expected_channels": rng.choice((1, 4, 8, 256)), "expected_fs": 48000,
            "max_frames": rng.choice((1, 48, 48000))}
        c0 = time.perf_counter()
        try:
            decode_chunk(p, array_id="rig1", **bounds)
            counts["decoded"] += 1
        except WireError:
            counts["wire_error"] += 1
        except Exception as exc:  # noqa: BLE001 - what the fuzz is looking for
            counts["unexpected"] += 1
            found.setdefault(type(exc).__name__, f"{exc!r} on {p[:64].hex()}")
        slowest = max(slowest, time.perf_counter() - c0)
    return {"inputs": n, "seconds": round(time.perf_counter() - t0, 1), **counts,
            "slowest_case_ms": round(1000 * slowest, 2), "exceptions": found}


def mutate_toml(text: str, rng: random.Random) -> str:
    """One mutation of a site.toml text (see the module docstring)."""
    lines = text.splitlines()
    for _ in range(rng.choice((1, 1, 2, 3))):
        op = rng.randrange(8)
        values = [i for i, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
        if op <= 2 and values:  # a value replaced by an edge value
            i = rng.choice(values)
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {rng.choice(EDGE_VALUES)}"
        elif op == 3 and lines:
            del lines[rng.randrange(len(lines))]
        elif op == 4 and lines:
            i = rng.randrange(len(lines))
            lines.insert(rng.randrange(len(lines) + 1), lines[i])
        elif op == 5 and len(lines) > 1:
            i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == 6 and values:  # a key renamed
            i = rng.choice(values)
            key, val = lines[i].split("=", 1)
            lines[i] = f"{key.strip()}{rng.choice(['x', '_', '.a', ''])}{rng.randrange(3)} ={val}"
        else:  # random bytes (as text) inserted, or the file cut short
            s = "\n".join(lines)
            i = rng.randrange(len(s) + 1)
            if rng.random() < 0.5:
                junk = "".join(chr(rng.randrange(1, 0x2FF)) for _ in range(rng.randrange(1, 9)))
                s = s[:i] + junk + s[i:]
            else:
                s = s[:i]
            lines = s.splitlines()
    return "\n".join(lines) + "\n"


class _CaseTimeoutError(Exception):
    pass


def _alarm(_sig: int, _frame: Any) -> None:
    raise _CaseTimeoutError


def fuzz_config(n: int, seed: int, case_limit_s: float) -> dict[str, Any]:
    """`n` site.toml mutations through load_config; figures and unexpected exceptions."""
    rng = random.Random(seed + 1)
    found: dict[str, str] = {}
    counts = {"accepted": 0, "value_error": 0, "unexpected": 0, "timeouts": 0,
              "multi_line_messages": 0}
    slowest = 0.0
    old = signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cuas-fuzz-") as tmp:
        path = Path(tmp) / "site.toml"
        for _ in range(n):
            text = mutate_toml(rng.choice((EXAMPLE_TOML, FULL_TOML)), rng)
            path.write_text(text, encoding="utf-8", errors="surrogatepass")
            c0 = time.perf_counter()
            signal.setitimer(signal.ITIMER_REAL, case_limit_s)
            try:
                load_config(path)
                counts["accepted"] += 1
            except _CaseTimeoutError:
                counts["timeouts"] += 1
                found.setdefault("timeout", text[:300])
            except ValueError as exc:
                counts["value_error"] += 1
                if "\n" in str(exc):
                    counts["multi_line_messages"] += 1
                    found.setdefault("multi-line ValueError", str(exc)[:300])
            except Exception as exc:  # noqa: BLE001 - what the fuzz is looking for
                counts["unexpected"] += 1
                tb = traceback.format_exception(exc)[-2].strip().splitlines()[0]
                found.setdefault(type(exc).__name__, f"{exc!r} at {tb}")
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            slowest = max(slowest, time.perf_counter() - c0)
    signal.signal(signal.SIGALRM, old)
    return {"inputs": n, "seconds": round(time.perf_counter() - t0, 1), **counts,
            "slowest_case_ms": round(1000 * slowest, 2), "case_limit_s": case_limit_s,
            "exceptions": found}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Fuzz the wire decoder and the site.toml parser.")
    ap.add_argument("--wire", type=int, default=1_000_000, help="decoder inputs")
    ap.add_argument("--config", type=int, default=10_000, help="site.toml mutations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--case-limit-s", type=float, default=2.0,
                    help="longest a site.toml case may take, s")
    a = ap.parse_args(argv)
    wire = fuzz_wire(a.wire, a.seed)
    print(json.dumps({"wire": wire}), flush=True)
    cfg = fuzz_config(a.config, a.seed, a.case_limit_s)
    out = {"seed": a.seed, "wire": wire, "config": cfg}
    print(json.dumps(out), flush=True)
    bad = wire["unexpected"] + cfg["unexpected"] + cfg["timeouts"] + cfg["multi_line_messages"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
