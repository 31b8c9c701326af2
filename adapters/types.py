"""Types shared by every part that touches audio: array geometry and audio chunks.

They live in `adapters` (the lowest layer) because the wire format, the zenoh
source and the session reader produce them (imported from here, never through gcs_plugin).

Glossary: M microphones, n frames in a chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ArrayGeometry:
    """A microphone array.

    Attributes:
        mic_positions: (M, 3) float64, metres, in the array's local ENU frame
            (origin at the array reference point, z up).
        fs: sample rate, Hz.
        array_id: the array's configured name (e.g. "rig1").
    """

    mic_positions: np.ndarray
    fs: int
    array_id: str

    def __post_init__(self) -> None:
        pos = np.asarray(self.mic_positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 2:
            raise ValueError(f"mic_positions must have shape (M>=2, 3), got {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise ValueError("mic_positions must be finite")
        if int(self.fs) <= 0:
            raise ValueError(f"fs must be a positive integer in Hz, got {self.fs!r}")
        if not self.array_id:
            raise ValueError("array_id must be a non-empty string")
        pos.setflags(write=False)
        object.__setattr__(self, "mic_positions", pos)
        object.__setattr__(self, "fs", int(self.fs))

    @property
    def n_mics(self) -> int:
        """M, the number of microphones."""
        return int(self.mic_positions.shape[0])

    def to_json_dict(self) -> dict[str, object]:
        """JSON-ready dict (used by the zenoh `info` queryable and meta.toml)."""
        return {
            "array_id": self.array_id,
            "fs": self.fs,
            "mic_positions": self.mic_positions.tolist(),
        }

    @classmethod
    def from_json_dict(cls, d: dict[str, object]) -> ArrayGeometry:
        """Inverse of `to_json_dict`; raises ValueError naming a missing key."""
        for key in ("array_id", "fs", "mic_positions"):
            if key not in d:
                raise ValueError(f"array geometry is missing key {key!r}")
        return cls(
            mic_positions=np.asarray(d["mic_positions"], dtype=np.float64),
            fs=int(d["fs"]),  # type: ignore[call-overload]
            array_id=str(d["array_id"]),
        )


@dataclass(frozen=True)
class AudioChunk:
    """A contiguous block of multichannel audio from one array.

    Attributes:
        array_id: the array it came from.
        seq: chunk counter (u32, wraps).
        first_sample: absolute index n of the first frame since the stream started;
            its time on the array clock is first_sample / fs seconds.
        capture_time_ns: UTC capture time of the first frame, ns, on the node's clock.
        fs: sample rate, Hz.
        data: (M, n) float32, in digital full-scale units (1.0 = full scale).
    """

    array_id: str
    seq: int
    first_sample: int
    capture_time_ns: int
    fs: int
    data: np.ndarray

    @property
    def n_frames(self) -> int:
        """n, frames in this chunk."""
        return int(self.data.shape[1])

    @property
    def n_channels(self) -> int:
        """M, channels in this chunk."""
        return int(self.data.shape[0])

    @property
    def end_sample(self) -> int:
        """One past the absolute index of the last frame."""
        return self.first_sample + self.n_frames
