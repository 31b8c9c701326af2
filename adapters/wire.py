"""The audio chunk wire format (DESIGN section 5): a 40-byte header, then PCM.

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

then interleaved PCM `[n, M]`. Decoding validates every field and the payload
length and raises only `WireError` (naming the field and the bad value); it
never reads past the buffer.

Glossary: M channels, n frames in the chunk.
"""

from __future__ import annotations

import struct

import numpy as np

from adapters.types import AudioChunk

MAGIC = b"CUA1"
HEADER = struct.Struct("<4sHHIIQQIB3s")
HEADER_LEN = HEADER.size  # 40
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

REJECT_REASONS = ("length", "magic", "header_len", "channels", "fs", "frames",
                  "sample_format", "reserved", "first_sample", "samples")
"""Every `WireError.field` that `decode_chunk` can raise (counters are keyed by these)."""


class WireError(ValueError):
    """A malformed chunk payload.

    Attributes:
        field: the header field (or "length"/"samples") that is wrong; one of REJECT_REASONS.
        value: the offending value.
    """

    def __init__(self, field: str, value: object, message: str) -> None:
        super().__init__(f"wire field {field}={value!r}: {message}")
        self.field = field
        self.value = value


def encode_chunk(chunk: AudioChunk, sample_format: str = "int16") -> bytes:
    """Serialise `chunk` (data (M, n) float32 full-scale units) to a wire payload.

    Args:
        chunk: the chunk; seq is taken modulo 2^32.
        sample_format: "int16", "float32" or "int32". Integer formats round and clip
            to full scale (int16: x * 32768).

    Raises:
        ValueError: unknown sample format, bad shape or non-finite samples.
    """
    if sample_format not in FORMAT_CODES:
        raise ValueError(f"sample_format {sample_format!r} not one of {sorted(FORMAT_CODES)}")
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
    header = HEADER.pack(MAGIC, HEADER_LEN, m, int(chunk.fs), n, int(chunk.first_sample),
                         int(chunk.capture_time_ns), int(chunk.seq) % U32, code, b"\x00" * 3)
    return header + np.ascontiguousarray(pcm).tobytes()


def decode_chunk(payload: bytes | bytearray | memoryview,
                 expected_channels: int | None = None,
                 expected_fs: int | None = None,
                 array_id: str = "") -> AudioChunk:
    """Parse and validate one wire payload.

    Args:
        payload: the bytes as received.
        expected_channels: if given, M must equal it (field "channels").
        expected_fs: if given, the sample rate must equal it (field "fs").
        array_id: stored in the returned chunk.

    Returns:
        AudioChunk with data (M, n) float32 in full-scale units (int16 / 32768,
        int32 / 2^31, float32 as is); a fresh array, not a view of `payload`.

    Raises:
        WireError: the first malformed field; nothing else.
    """
    try:
        buf = memoryview(payload).cast("B")
    except (TypeError, ValueError) as exc:
        raise WireError("length", type(payload).__name__, f"not a byte buffer ({exc})") from None
    size = buf.nbytes
    if size < HEADER_LEN:
        raise WireError("length", size, f"payload shorter than the {HEADER_LEN}-byte header")
    (magic, hdr_len, m, fs, n, first_sample, capture_ns, seq, code,
     reserved) = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise WireError("magic", bytes(magic), f"expected {MAGIC!r}")
    if hdr_len != HEADER_LEN:
        raise WireError("header_len", hdr_len, f"expected {HEADER_LEN}")
    if not 1 <= m <= MAX_CHANNELS:
        raise WireError("channels", m, f"expected 1..{MAX_CHANNELS}")
    if expected_channels is not None and m != expected_channels:
        raise WireError("channels", m, f"expected {expected_channels} (configured array)")
    if not 1 <= fs <= MAX_FS:
        raise WireError("fs", fs, f"expected 1..{MAX_FS} Hz")
    if expected_fs is not None and fs != expected_fs:
        raise WireError("fs", fs, f"expected {expected_fs} Hz (configured array)")
    if not 1 <= n <= MAX_FRAMES:
        raise WireError("frames", n, f"expected 1..{MAX_FRAMES}")
    if code not in _DTYPES:
        raise WireError("sample_format", code, f"expected one of {sorted(FORMAT_NAMES)}")
    if reserved != b"\x00\x00\x00":
        raise WireError("reserved", bytes(reserved), "expected three zero bytes")
    if first_sample > MAX_FIRST_SAMPLE:
        raise WireError("first_sample", first_sample, f"expected <= {MAX_FIRST_SAMPLE}")
    dtype = _DTYPES[code]
    expected_size = HEADER_LEN + n * m * dtype.itemsize
    if size != expected_size:
        raise WireError("length", size,
                        f"expected {expected_size} bytes for n={n}, M={m}, {FORMAT_NAMES[code]}")
    pcm = np.frombuffer(buf, dtype=dtype, count=n * m, offset=HEADER_LEN).reshape(n, m)
    if code == 2:
        data = np.array(pcm.T, dtype=np.float32, order="C")
        if not np.all(np.isfinite(data)):
            bad = int(np.count_nonzero(~np.isfinite(data)))
            raise WireError("samples", bad, "float32 payload has NaN/Inf samples")
    else:
        data = np.ascontiguousarray(pcm.T, dtype=np.float32)
        data *= np.float32(1.0 / _SCALES[code])
    return AudioChunk(array_id=array_id, seq=int(seq), first_sample=int(first_sample),
                      capture_time_ns=int(capture_ns), fs=int(fs), data=data)
