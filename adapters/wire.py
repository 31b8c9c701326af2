"""The audio chunk wire format (docs/live.md, "Zenoh keys and the wire format"): a header,
then PCM.

Two versions share one layout; the header length says which:

- version 1: the 40-byte header below, no checksum. Still read, so existing nodes keep
  working; a receiver counts such chunks `unchecked`.
- version 2: the same 40 bytes (header length 44) followed by a CRC-32 (u32 LE, zlib's
  polynomial) of header bytes 0..40 and of the PCM. Every node of this project publishes
  version 2 (adapters.zenoh_publisher); a single flipped bit anywhere is rejected ("crc").

Layout (little endian):

    offset size field
    0      4    magic b"CUA1"
    4      2    header length in bytes (40)
    6      2    channels M
    8      4    sample rate, Hz
    12     4    frames n in this chunk
    16     8    first_sample: absolute index of the chunk's first frame
    24     8    capture_time_ns: UTC ns of that frame on the node's clock
    32     4    seq: chunk counter (u32, wraps)
    36     1    sample format: 1 = int16, 2 = float32, 3 = int32
    37     3    reserved, zero
    40     4    version 2 only: CRC-32 of bytes 0..40 and the PCM

then interleaved PCM `[n, M]` at offset 40 (v1) or 44 (v2). Decoding validates every
field and the payload length and raises only `WireError` (naming the field and the bad
value); it never reads past the buffer. A declared size is checked against the payload
length before any sample is touched, so a huge declared size costs O(1). Samples: a
float32 payload with NaN/Inf ("samples", kind "nonfinite") or with a magnitude beyond
`MAX_ABS_SAMPLE` x full scale ("samples", kind "range") is rejected; integer formats
cannot exceed full scale. `decode_chunk(max_frames=...)` rejects a chunk longer than a
receiver's bound ("frames") before allocating anything.

Glossary: M channels, n frames in the chunk.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

from adapters.types import AudioChunk

MAGIC = b"CUA1"
HEADER = struct.Struct("<4sHHIIQQIB3s")
HEADER_LEN = HEADER.size  # 40: version 1
CRC = struct.Struct("<I")
HEADER_LEN_V2 = HEADER_LEN + CRC.size  # 44: version 2 (CRC-32 after the v1 fields)
HEADER_LENS: dict[int, int] = {1: HEADER_LEN, 2: HEADER_LEN_V2}
VERSIONS: dict[int, int] = {v: k for k, v in HEADER_LENS.items()}
WIRE_VERSION = 2
"""The version nodes publish (adapters.zenoh_publisher)."""
FORMAT_CODES: dict[str, int] = {"int16": 1, "float32": 2, "int32": 3}
FORMAT_NAMES: dict[int, str] = {v: k for k, v in FORMAT_CODES.items()}
_DTYPES: dict[int, np.dtype] = {
    1: np.dtype("<i2"),
    2: np.dtype("<f4"),
    3: np.dtype("<i4"),
}
_SCALES: dict[int, float] = {1: 32768.0, 2: 1.0, 3: 2147483648.0}
MAX_CHANNELS = 256
MAX_FS = 1_000_000
MAX_FRAMES = 1 << 20
MAX_FIRST_SAMPLE = (1 << 62)  # far beyond any stream; keeps first_sample + n in int64
U32 = 1 << 32
MAX_ABS_SAMPLE = 16.0
"""A float32 sample beyond this multiple of full scale (+24 dB) is absurd: rejected."""

REJECT_REASONS = ("length", "magic", "header_len", "channels", "fs", "frames",
                  "sample_format", "reserved", "first_sample", "crc", "samples")
"""Every `WireError.field` that `decode_chunk` can raise (counters are keyed by these)."""


class WireError(ValueError):
    """A malformed chunk payload.

    Attributes:
        field: the header field (or "length"/"crc"/"samples") that is wrong; one of
            REJECT_REASONS.
        value: the offending value.
        kind: for "samples": "nonfinite" (NaN/Inf) or "range" (beyond MAX_ABS_SAMPLE);
            else "".
    """

    def __init__(self, field: str, value: object, message: str, kind: str = "") -> None:
        super().__init__(f"wire field {field}={value!r}: {message}")
        self.field = field
        self.value = value
        self.kind = kind


@dataclass(frozen=True)
class WireHeader:
    """The validated header of a payload (no sample touched).

    Attributes:
        version: 1 (no checksum) or 2 (CRC-32 checked when the header was validated).
        channels: M. fs: Hz. frames: n. first_sample, capture_time_ns, seq: as on the wire.
        sample_format: "int16", "float32" or "int32".
    """

    version: int
    channels: int
    fs: int
    frames: int
    first_sample: int
    capture_time_ns: int
    seq: int
    sample_format: str


@dataclass(frozen=True)
class DecodedChunk:
    """`decode_payload`'s result: the chunk and the wire version it came in (1: unchecked)."""

    chunk: AudioChunk
    version: int


def encode_chunk(chunk: AudioChunk, sample_format: str = "int16", version: int = 1) -> bytes:
    """Serialise `chunk` (data (M, n) float32 full-scale units) to a wire payload.

    Args:
        chunk: the chunk; seq is taken modulo 2^32.
        sample_format: "int16", "float32" or "int32". Integer formats round and clip
            to full scale (int16: x * 32768).
        version: 1 (40-byte header, no checksum; the default, for tools and tests that
            write raw payloads) or 2 (with CRC-32; what nodes publish, WIRE_VERSION).

    Raises:
        ValueError: unknown sample format or version, bad shape or non-finite samples.
    """
    if sample_format not in FORMAT_CODES:
        raise ValueError(f"sample_format {sample_format!r} not one of {sorted(FORMAT_CODES)}")
    if version not in HEADER_LENS:
        raise ValueError(f"wire version {version!r} not one of {sorted(HEADER_LENS)}")
    data = np.asarray(chunk.data)
    if data.ndim != 2 or data.shape[0] < 1 or data.shape[1] < 1:
        raise ValueError(f"chunk data must be (M>=1, n>=1), got {data.shape}")
    m, n = data.shape
    if m > MAX_CHANNELS or n > MAX_FRAMES:
        raise ValueError(f"chunk (M={m}, n={n}) exceeds M<={MAX_CHANNELS}, n<={MAX_FRAMES}")
    if not 0 < chunk.fs <= MAX_FS:
        raise ValueError(f"fs {chunk.fs} Hz outside 1..{MAX_FS}")
    if not 0 <= chunk.first_sample <= MAX_FIRST_SAMPLE:
        raise ValueError(f"first_sample {chunk.first_sample} outside 0..{MAX_FIRST_SAMPLE}")
    if not 0 <= chunk.capture_time_ns < (1 << 64):
        raise ValueError(f"capture_time_ns {chunk.capture_time_ns} outside u64")
    if not np.all(np.isfinite(data)):
        raise ValueError("chunk data contains NaN or Inf")
    code = FORMAT_CODES[sample_format]
    inter = data.T.astype(np.float64)  # (n, M) interleaved
    if code == 1:
        pcm = np.clip(np.round(inter * 32768.0), -32768, 32767).astype("<i2")
    elif code == 3:
        pcm = np.clip(np.round(inter * 2147483648.0), -2147483648, 2147483647).astype("<i4")
    else:
        pcm = inter.astype("<f4")
    header = HEADER.pack(MAGIC, HEADER_LENS[version], m, int(chunk.fs), n,
                         int(chunk.first_sample), int(chunk.capture_time_ns),
                         int(chunk.seq) % U32, code, b"\x00" * 3)
    body = np.ascontiguousarray(pcm).tobytes()
    if version == 1:
        return header + body
    return header + CRC.pack(zlib.crc32(body, zlib.crc32(header))) + body


def _buffer(payload: bytes | bytearray | memoryview) -> memoryview:
    try:
        return memoryview(payload).cast("B")
    except (TypeError, ValueError) as exc:
        raise WireError("length", type(payload).__name__, f"not a byte buffer ({exc})") from None


def check_header(payload: bytes | bytearray | memoryview,
                 expected_channels: int | None = None,
                 expected_fs: int | None = None,
                 max_frames: int | None = None) -> WireHeader:
    """Validate a payload's header, its length and (version 2) its CRC-32; no sample
    is decoded and nothing of the payload's size is allocated.

    Args:
        payload: the bytes as received.
        expected_channels: if given, M must equal it (field "channels").
        expected_fs: if given, the sample rate must equal it (field "fs").
        max_frames: if given, n must not exceed it (field "frames"; a receiver's bound,
            e.g. 1 s of audio), besides the format's own MAX_FRAMES.

    Raises:
        WireError: the first malformed field; nothing else.
    """
    buf = _buffer(payload)
    size = buf.nbytes
    if size < HEADER_LEN:
        raise WireError("length", size, f"payload shorter than the {HEADER_LEN}-byte header")
    (magic, hdr_len, m, fs, n, first_sample, capture_ns, seq, code,
     reserved) = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise WireError("magic", bytes(magic), f"expected {MAGIC!r}")
    if hdr_len not in VERSIONS:
        raise WireError("header_len", hdr_len,
                        f"expected {HEADER_LEN} (version 1) or {HEADER_LEN_V2} (version 2)")
    if not 1 <= m <= MAX_CHANNELS:
        raise WireError("channels", m, f"expected 1..{MAX_CHANNELS}")
    if expected_channels is not None and m != expected_channels:
        raise WireError("channels", m, f"expected {expected_channels} (configured array)")
    if not 1 <= fs <= MAX_FS:
        raise WireError("fs", fs, f"expected 1..{MAX_FS} Hz")
    if expected_fs is not None and fs != expected_fs:
        raise WireError("fs", fs, f"expected {expected_fs} Hz (configured array)")
    limit = MAX_FRAMES if max_frames is None else min(MAX_FRAMES, int(max_frames))
    if not 1 <= n <= limit:
        raise WireError("frames", n, f"expected 1..{limit}")
    if code not in _DTYPES:
        raise WireError("sample_format", code, f"expected one of {sorted(FORMAT_NAMES)}")
    if reserved != b"\x00\x00\x00":
        raise WireError("reserved", bytes(reserved), "expected three zero bytes")
    if first_sample > MAX_FIRST_SAMPLE:
        raise WireError("first_sample", first_sample, f"expected <= {MAX_FIRST_SAMPLE}")
    expected_size = hdr_len + n * m * _DTYPES[code].itemsize
    if size != expected_size:
        raise WireError("length", size,
                        f"expected {expected_size} bytes for n={n}, M={m}, {FORMAT_NAMES[code]}"
                        f", header {hdr_len}")
    version = VERSIONS[hdr_len]
    if version == 2:
        (crc,) = CRC.unpack_from(buf, HEADER_LEN)
        actual = zlib.crc32(buf[HEADER_LEN_V2:], zlib.crc32(buf[:HEADER_LEN]))
        if crc != actual:
            raise WireError("crc", crc, f"CRC-32 of header and PCM is {actual:#010x}")
    return WireHeader(version=version, channels=int(m), fs=int(fs), frames=int(n),
                      first_sample=int(first_sample), capture_time_ns=int(capture_ns),
                      seq=int(seq), sample_format=FORMAT_NAMES[code])


def decode_payload(payload: bytes | bytearray | memoryview,
                   expected_channels: int | None = None,
                   expected_fs: int | None = None,
                   array_id: str = "",
                   max_frames: int | None = None) -> DecodedChunk:
    """Parse and validate one wire payload (either version); see `check_header` for the
    arguments. Returns the chunk (as `decode_chunk`) and its wire version.

    Raises:
        WireError: the first malformed field; nothing else.
    """
    h = check_header(payload, expected_channels, expected_fs, max_frames)
    buf = _buffer(payload)
    m, n = h.channels, h.frames
    code = FORMAT_CODES[h.sample_format]
    pcm = np.frombuffer(buf, dtype=_DTYPES[code], count=n * m,
                        offset=HEADER_LENS[h.version]).reshape(n, m)
    if code == 2:
        data = np.array(pcm.T, dtype=np.float32, order="C")
        finite = np.isfinite(data)
        if not finite.all():
            bad = int(np.count_nonzero(~finite))
            raise WireError("samples", bad, "float32 payload has NaN/Inf samples", "nonfinite")
        big = np.abs(data) > MAX_ABS_SAMPLE
        if big.any():
            raise WireError("samples", int(np.count_nonzero(big)),
                            f"float32 samples beyond {MAX_ABS_SAMPLE} x full scale", "range")
    else:
        data = np.ascontiguousarray(pcm.T, dtype=np.float32)
        data *= np.float32(1.0 / _SCALES[code])
    return DecodedChunk(AudioChunk(array_id=array_id, seq=h.seq, first_sample=h.first_sample,
                                   capture_time_ns=h.capture_time_ns, fs=h.fs, data=data),
                        h.version)


def decode_chunk(payload: bytes | bytearray | memoryview,
                 expected_channels: int | None = None,
                 expected_fs: int | None = None,
                 array_id: str = "",
                 max_frames: int | None = None) -> AudioChunk:
    """Parse and validate one wire payload (version 1 or 2).

    Args:
        payload: the bytes as received.
        expected_channels: if given, M must equal it (field "channels").
        expected_fs: if given, the sample rate must equal it (field "fs").
        array_id: stored in the returned chunk.
        max_frames: if given, n must not exceed it (field "frames").

    Returns:
        AudioChunk with data (M, n) float32 in full-scale units (int16 / 32768,
        int32 / 2^31, float32 as is); a fresh array, not a view of `payload`.

    Raises:
        WireError: the first malformed field; nothing else.
    """
    return decode_payload(payload, expected_channels, expected_fs, array_id, max_frames).chunk
