"""Wire format (DESIGN section 5): round trips, every rejection, property tests."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.types import AudioChunk
from adapters.wire import HEADER_LEN, REJECT_REASONS, WireError, decode_chunk, encode_chunk


def _chunk(m: int = 4, n: int = 960, seed: int = 0, first: int = 1920, seq: int = 2) -> AudioChunk:
    rng = np.random.default_rng(seed)
    q = rng.integers(-32768, 32768, size=(m, n)).astype(np.float32) / 32768.0
    return AudioChunk("rig1", seq, first, 1_700_000_000_123_456_789, 48000, q)


@pytest.mark.parametrize("fmt", ["int16", "float32", "int32"])
def test_round_trip_every_format(fmt: str) -> None:
    c = _chunk()
    payload = encode_chunk(c, fmt)
    itemsize = {"int16": 2, "float32": 4, "int32": 4}[fmt]
    assert len(payload) == HEADER_LEN + 4 * 960 * itemsize
    d = decode_chunk(payload, expected_channels=4, expected_fs=48000, array_id="rig1")
    assert (d.seq, d.first_sample, d.capture_time_ns, d.fs) == (2, 1920, c.capture_time_ns, 48000)
    assert d.data.dtype == np.float32 and d.data.shape == (4, 960)
    np.testing.assert_array_equal(d.data, c.data)  # int16-quantised input survives every format


def test_header_layout_matches_design() -> None:
    payload = encode_chunk(_chunk(m=2, n=3, seq=7, first=99), "int16")
    assert payload[:4] == b"CUA1"
    hdr = struct.unpack_from("<HHIIQQIB3s", payload, 4)
    assert hdr == (40, 2, 48000, 3, 99, 1_700_000_000_123_456_789, 7, 1, b"\0\0\0")
    # interleaved [n, M]: frame 0 channel 0, frame 0 channel 1, frame 1 channel 0, ...
    pcm = np.frombuffer(payload, "<i2", offset=40).reshape(3, 2)
    c = _chunk(m=2, n=3)
    np.testing.assert_array_equal(pcm.T, np.round(c.data * 32768).astype(np.int16))


def test_seq_wraps_on_encode() -> None:
    c = _chunk()
    c2 = AudioChunk(c.array_id, (1 << 32) + 5, c.first_sample, c.capture_time_ns, c.fs, c.data)
    assert decode_chunk(encode_chunk(c2)).seq == 5


def _patch(payload: bytes, offset: int, fmt: str, value: object) -> bytes:
    b = bytearray(payload)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@pytest.mark.parametrize(
    ("offset", "fmt", "value", "field"),
    [
        (0, "<4s", b"CUA2", "magic"),
        (4, "<H", 48, "header_len"),
        (6, "<H", 0, "channels"),
        (8, "<I", 0, "fs"),
        (12, "<I", 0, "frames"),
        (12, "<I", 959, "length"),
        (36, "<B", 9, "sample_format"),
        (37, "<B", 1, "reserved"),
        (16, "<Q", (1 << 64) - 1, "first_sample"),
    ],
)
def test_each_bad_field_is_named(offset: int, fmt: str, value: object, field: str) -> None:
    bad = _patch(encode_chunk(_chunk()), offset, fmt, value)
    with pytest.raises(WireError) as ei:
        decode_chunk(bad)
    assert ei.value.field == field
    assert field in str(ei.value)


def test_expected_channels_and_fs() -> None:
    payload = encode_chunk(_chunk(m=3))
    with pytest.raises(WireError) as ei:
        decode_chunk(payload, expected_channels=4)
    assert (ei.value.field, ei.value.value) == ("channels", 3)
    with pytest.raises(WireError) as ei:
        decode_chunk(payload, expected_fs=44100)
    assert (ei.value.field, ei.value.value) == ("fs", 48000)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_float32_rejected(bad: float) -> None:
    payload = bytearray(encode_chunk(_chunk(), "float32"))
    struct.pack_into("<f", payload, HEADER_LEN + 4 * 17, bad)
    with pytest.raises(WireError) as ei:
        decode_chunk(bytes(payload))
    assert ei.value.field == "samples" and ei.value.value == 1


def test_encode_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="sample_format"):
        encode_chunk(_chunk(), "int8")
    c = _chunk()
    d = c.data.copy()
    d[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        encode_chunk(AudioChunk("a", 0, 0, 0, 48000, d))


def test_decode_accepts_memoryview_and_copies() -> None:
    payload = bytearray(encode_chunk(_chunk()))
    d = decode_chunk(memoryview(payload))
    before = d.data.copy()
    payload[HEADER_LEN:] = bytes(len(payload) - HEADER_LEN)
    np.testing.assert_array_equal(d.data, before)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=4096))
def test_random_bytes_only_wire_error(data: bytes) -> None:
    try:
        c = decode_chunk(data)
    except WireError as exc:
        assert exc.field in REJECT_REASONS
    else:
        assert c.data.shape[0] >= 1 and np.all(np.isfinite(c.data))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["int16", "float32", "int32"]), st.integers(1, 6), st.integers(1, 50),
       st.data())
def test_truncations_and_extensions_rejected(fmt: str, m: int, n: int, data: st.DataObject) -> None:
    payload = encode_chunk(_chunk(m=m, n=n), fmt)
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(WireError) as ei:
        decode_chunk(payload[:cut])
    assert ei.value.field == "length"
    extra = data.draw(st.binary(min_size=1, max_size=16))
    with pytest.raises(WireError) as ei:
        decode_chunk(payload + extra)
    assert ei.value.field == "length"


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_single_byte_corruption_never_crashes(data: st.DataObject) -> None:
    payload = bytearray(encode_chunk(_chunk(m=2, n=8), "float32"))
    pos = data.draw(st.integers(0, len(payload) - 1))
    payload[pos] = data.draw(st.integers(0, 255))
    try:
        c = decode_chunk(bytes(payload))
    except WireError as exc:
        assert exc.field in REJECT_REASONS
    else:
        assert np.all(np.isfinite(c.data))


# -- version 2: CRC-32 ---------------------------------------------------------------------

def test_v2_round_trip_and_version() -> None:
    from adapters.wire import HEADER_LEN_V2, check_header, decode_payload

    c = _chunk(m=3, n=17, seq=9, first=123)
    for fmt in ("int16", "float32", "int32"):
        p = encode_chunk(c, fmt, version=2)
        assert len(p) == HEADER_LEN_V2 + len(encode_chunk(c, fmt)) - HEADER_LEN
        d = decode_payload(p, expected_channels=3, array_id="a")
        assert d.version == 2 and d.chunk.seq == 9 and d.chunk.first_sample == 123
        np.testing.assert_array_equal(d.chunk.data, decode_chunk(encode_chunk(c, fmt)).data)
        assert check_header(p).version == 2
    assert decode_payload(encode_chunk(c)).version == 1


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_v2_any_single_bit_flip_rejected(data: st.DataObject) -> None:
    payload = bytearray(encode_chunk(_chunk(m=2, n=8), "int16", version=2))
    pos = data.draw(st.integers(0, len(payload) - 1))
    payload[pos] ^= 1 << data.draw(st.integers(0, 7))
    with pytest.raises(WireError) as ei:
        decode_chunk(bytes(payload))
    assert ei.value.field in REJECT_REASONS


@pytest.mark.parametrize("offset,field", [(16, "first_sample"), (24, "capture_time_ns"),
                                          (32, "seq"), (60, "pcm")])
def test_v2_flips_in_stream_fields_fail_the_crc(offset: int, field: str) -> None:
    payload = bytearray(encode_chunk(_chunk(), "int16", version=2))
    payload[offset] ^= 0x01
    with pytest.raises(WireError) as ei:
        decode_chunk(bytes(payload))
    assert ei.value.field == "crc", field


def test_absurd_float_samples_rejected_with_their_kind() -> None:
    from adapters.wire import MAX_ABS_SAMPLE

    payload = bytearray(encode_chunk(_chunk(), "float32", version=2))
    struct.pack_into("<f", payload, 44 + 4 * 3, 1e37)
    with pytest.raises(WireError) as ei:  # CRC first: the value was changed after encoding
        decode_chunk(bytes(payload))
    assert ei.value.field == "crc"
    p1 = bytearray(encode_chunk(_chunk(), "float32"))
    struct.pack_into("<f", p1, HEADER_LEN + 4 * 3, 1e37)
    struct.pack_into("<f", p1, HEADER_LEN + 4 * 4, -2 * MAX_ABS_SAMPLE)
    with pytest.raises(WireError) as ei:
        decode_chunk(bytes(p1))
    assert (ei.value.field, ei.value.value, ei.value.kind) == ("samples", 2, "range")
    struct.pack_into("<f", p1, HEADER_LEN + 4 * 4, float("nan"))
    with pytest.raises(WireError) as ei:
        decode_chunk(bytes(p1))
    assert (ei.value.field, ei.value.kind) == ("samples", "nonfinite")
    struct.pack_into("<f", p1, HEADER_LEN + 4 * 3, MAX_ABS_SAMPLE)
    struct.pack_into("<f", p1, HEADER_LEN + 4 * 4, -1.5)
    assert decode_chunk(bytes(p1)).data.max() == MAX_ABS_SAMPLE  # within the bound: kept


def test_max_frames_bound_rejects_before_touching_samples() -> None:
    big = HEADER_LEN  # a header that declares 2^20 frames but carries none: O(1) rejection
    hdr = bytearray(encode_chunk(_chunk(m=4, n=1)))[:big]
    struct.pack_into("<I", hdr, 12, 1 << 20)
    with pytest.raises(WireError) as ei:
        decode_chunk(bytes(hdr), max_frames=48000)
    assert (ei.value.field, ei.value.value) == ("frames", 1 << 20)
    ok = encode_chunk(_chunk(m=1, n=100))
    with pytest.raises(WireError) as ei:
        decode_chunk(ok, max_frames=99)
    assert ei.value.field == "frames"
    assert decode_chunk(ok, max_frames=100).n_frames == 100
