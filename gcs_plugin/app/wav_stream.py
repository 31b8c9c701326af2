"""A RIFF/WAVE file written as audio arrives, its header kept true by `refresh()`.

libsndfile writes the sizes of a WAV header only when the file is closed, so
a writer killed with SIGKILL leaves `data` declared as 0 bytes. This writer
writes a canonical header itself and `refresh()` rewrites its sizes (RIFF
size, `fact` frames for float, `data` size) after flushing the frames to the
kernel; a process killed at any moment leaves a file whose header declares
the frames of the last refresh, and every reader (libsndfile, Python's wave,
sox) reads those; frames written after it are extra bytes past the `data`
chunk.

Layout (little endian):

- int16 / int32: `RIFF`, `fmt ` (16 bytes, tag 1 = PCM), `data`: 44-byte header;
- float32: `RIFF`, `fmt ` (18 bytes, tag 3 = IEEE float, cbSize 0), `fact`
  (frames), `data`: 58-byte header.

Glossary: M channels, n frames.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

import numpy as np

_FORMATS = {"int16": (1, 2, "<i2"), "int32": (1, 4, "<i4"), "float32": (3, 4, "<f4")}

# A `data` chunk may declare at most 2**32 - 1 bytes; stop short of it.
MAX_DATA_BYTES = 0xFFFFFFFF - 64


class WavStreamWriter:
    """Appends (n, M) frames to a WAV file; `refresh()` makes the header declare them.

    Args:
        path: the file (created, truncated).
        fs: sample rate, Hz. channels: M.
        sample_format: "int16", "int32" or "float32" (the PCM arrays `write` takes).
    """

    def __init__(self, path: str | Path, fs: int, channels: int, sample_format: str) -> None:
        if sample_format not in _FORMATS:
            raise ValueError(f"sample_format {sample_format!r} not one of {sorted(_FORMATS)}")
        if not 1 <= channels <= 65535 or not 1 <= fs <= 0xFFFFFFFF:
            raise ValueError(f"WAV needs 1..65535 channels and a positive fs, got "
                             f"channels={channels}, fs={fs}")
        self.path = Path(path)
        self.fs = int(fs)
        self.channels = int(channels)
        self.sample_format = sample_format
        tag, width, self._dtype = _FORMATS[sample_format]
        self.block_align = width * self.channels
        self.frames = 0
        self.declared_frames = 0
        self._fh: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        fmt = struct.pack("<HHIIHH", tag, self.channels, self.fs, self.fs * self.block_align,
                          self.block_align, 8 * width)
        if tag == 3:
            fmt += struct.pack("<H", 0)
        head = b"fmt " + struct.pack("<I", len(fmt)) + fmt
        self._fact_at: int | None = None
        if tag == 3:
            self._fact_at = 12 + len(head) + 8
            head += b"fact" + struct.pack("<I", 4) + struct.pack("<I", 0)
        self._data_size_at = 12 + len(head) + 4
        self.header_bytes = 12 + len(head) + 8
        self._fh.write(b"RIFF" + struct.pack("<I", self.header_bytes - 8) + b"WAVE" + head
                       + b"data" + struct.pack("<I", 0))
        self._fh.flush()

    @property
    def room_frames(self) -> int:
        """Frames that still fit under the 4 GiB `data` limit of RIFF."""
        return (MAX_DATA_BYTES - self.frames * self.block_align) // self.block_align

    def write(self, pcm: np.ndarray) -> None:
        """Append (n, M) frames of this file's sample format."""
        if self._fh is None:
            raise ValueError(f"{self.path}: write after close")
        a = np.ascontiguousarray(pcm, dtype=self._dtype)
        if a.ndim != 2 or a.shape[1] != self.channels:
            raise ValueError(f"{self.path}: frames must be (n, {self.channels}), got {a.shape}")
        if a.shape[0] > self.room_frames:
            raise ValueError(f"{self.path}: {a.shape[0]} frames exceed the 4 GiB WAV limit "
                             f"({self.room_frames} frames left)")
        self._fh.write(a.tobytes())
        self.frames += int(a.shape[0])

    def refresh(self) -> int:
        """Flush the frames to the OS and rewrite the header's sizes; returns the frames
        the header now declares."""
        if self._fh is None:
            return self.declared_frames
        fh = self._fh
        fh.flush()
        data = self.frames * self.block_align
        fh.seek(4)
        fh.write(struct.pack("<I", self.header_bytes - 8 + data))
        if self._fact_at is not None:
            fh.seek(self._fact_at)
            fh.write(struct.pack("<I", self.frames))
        fh.seek(self._data_size_at)
        fh.write(struct.pack("<I", data))
        fh.seek(0, 2)
        fh.flush()
        self.declared_frames = self.frames
        return self.frames

    def close(self) -> int:
        """Refresh and close (idempotent); returns the frames in the file."""
        if self._fh is None:
            return self.declared_frames
        n = self.refresh()
        self._fh.close()
        self._fh = None
        return n
