"""Microphone array presets, shared by the runtime, the capture node and the simulator.

Every preset's `mic_positions` is an (M, 3) float64 array in metres in the array's
local ENU frame (origin at the array reference point, z up), the frame of
`meta.toml` [array] mic_positions and of the MMAUD ground truth. Row i is mic i of
the stream the plugin sees, i.e. after the capture node's channel selection
(`channels`, 0-based device channels, row i <- device channel channels[i]).

Glossary: M microphones, C device channels (C >= M).

Simulator presets (no real device):

- `mmaud-rig` (default): 4 microphones at the corners of a rig frame 0.6 m
  square, two corners raised and two lowered by 0.1 m so that the array is not
  coplanar and elevation is observable. The real MMAUD rig geometry is not
  published (Yuan et al., "MMAUD: A Comprehensive Multi-Modal Anti-UAV Dataset",
  ICRA 2024, give no mic coordinates); this is a stand-in of the right size.
- `compact-4`: a 4-microphone board 6.5 cm across (the diagonal), planar.
- `distributed-4`: 4 nodes on a baseline of about 3 m, at different heights.

Arrays people buy (each with its source; see also README "Use your own microphones"):

- `uma16`: miniDSP UMA-16 (v2), 16 MEMS microphones in a 4 x 4 grid of 42 mm pitch
  (aperture 126 mm side, 178 mm diagonal), 16 USB channels, 48 kHz. Coordinates of
  acoular's `acoular/xml/minidsp_uma-16.xml` (acoular/acoular; "Sensor positions were
  corrected in x-direction after Acoular version 24.03 due to GitHub Issue #63",
  issue "Wrong coordinates in supplied UMA16 mic layout file"): x, y seen from the
  array towards the sources, which is our z-up frame for an array lying face up.
  The miniDSP product page gives the 4 x 4 layout but no coordinate table; the
  42 mm pitch agrees with the same grid in introlab/odas issue #57 ("Increase the
  silence") and acoupipe's "UMA aperture: 0.178 m".
- `respeaker-usb`: Seeed ReSpeaker USB Mic Array v2.0 (XMOS XVF-3000), 4 mics on a
  circle of radius 32 mm, 16 kHz. With the 6-channel firmware (`6_channels_firmware.bin`)
  the USB stream has 6 channels: 0 processed audio for ASR, 1-4 mic 1-4 raw, 5
  merged playback (respeaker/usb_4_mic_array README.md, firmware table), so
  `channels = [1, 2, 3, 4]`. Coordinates of introlab/odas
  `config/odaslive/respeaker_usb_4_mic_array.cfg` (mics 2-5 of its map (2, 3, 4, 5),
  1-based) and respeaker/usb_4_mic_array `odas.cfg` (the same numbers).
- `respeaker-4mic-pi`: Seeed ReSpeaker 4-Mic Array for Raspberry Pi (AC108), 4 mics
  on a circle of radius 40.5 mm (a square of 57.3 mm side), 4 channels, 16 kHz.
  Coordinates of introlab/odas `config/odaslive/respeaker_4_mic_array.cfg`; the
  81 mm diagonal agrees with respeaker/mic_array `mic_array.py` (MIC_DISTANCE_4 =
  0.08127 m, opposite mics).
- `respeaker-6mic`: Seeed ReSpeaker 6-Mic Circular Array kit for Raspberry Pi (2 x AC108),
  6 mics on a circle of radius 46.3 mm, 60 degrees apart, 8 channels, 16 kHz: "The first
  6 input channel are MIC recording data, the rest 2 input channel are echo channel of
  playback" (respeaker/seeed-voicecard README.md), so `channels = [0, ..., 5]`.
  Coordinates of introlab/odas `config/odaslive/respeaker_6_mic_array.cfg`
  ("Circular shape, R = 0.0463m").
- `custom`: not a table here: measured coordinates in a geometry file
  (`load_geometry_file`, TOML, see its docstring) or `mic_positions` in site.toml.

All the bought arrays are planar (z = 0): azimuth is observable, elevation only as
its magnitude (up/down mirror; the classical localizer takes the source above the
plane), and a board of 6-13 cm sees range only from the received level.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adapters.toml_file import read_toml

_H = 0.3  # half side of the mmaud-rig square, m
_DZ = 0.1  # height offset of the raised/lowered corners, m
_C = 0.065 / 2 / np.sqrt(2.0)  # compact-4 half side: diagonal 6.5 cm
_UMA_PITCH = 0.042  # UMA-16 grid pitch, m


@dataclass(frozen=True)
class ArrayPreset:
    """An array model: geometry, how its device delivers the mics, and where that came from.

    Attributes:
        name: preset name (`preset = "..."` in site.toml, `--array` of `cuas sim/import`).
        mic_positions: (M, 3) float64 m, array ENU frame; row i = stream channel i.
        fs: the device's usual sample rate, Hz (None: a simulator preset, any rate).
        device_channels: C, channels the device delivers (None: simulator preset).
        channels: (M,) 0-based device channels that carry mics 0..M-1, in order.
        source: where the coordinates and the channel map come from.
    """

    name: str
    mic_positions: np.ndarray
    fs: int | None
    device_channels: int | None
    channels: tuple[int, ...]
    source: str

    def __post_init__(self) -> None:
        pos = np.asarray(self.mic_positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 3:
            raise ValueError(f"array {self.name!r}: mic_positions must be (M>=3, 3) metres, "
                             f"got shape {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise ValueError(f"array {self.name!r}: mic_positions must be finite")
        if len(self.channels) != pos.shape[0]:
            raise ValueError(f"array {self.name!r}: {len(self.channels)} channels for "
                             f"{pos.shape[0]} mics")
        if len(set(self.channels)) != len(self.channels) or min(self.channels) < 0:
            raise ValueError(f"array {self.name!r}: channels {list(self.channels)} must be "
                             "distinct 0-based indices")
        if self.device_channels is not None and max(self.channels) >= self.device_channels:
            raise ValueError(f"array {self.name!r}: channel {max(self.channels)} does not exist "
                             f"on a {self.device_channels}-channel device")
        if not np.linalg.matrix_rank(pos - pos.mean(0), tol=1e-4) >= 2:
            raise ValueError(f"array {self.name!r}: the mics are collinear (a direction needs "
                             "at least 3 mics not on one line)")
        pos.setflags(write=False)
        object.__setattr__(self, "mic_positions", pos)
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))

    @property
    def n_mics(self) -> int:
        """M."""
        return int(self.mic_positions.shape[0])

    @property
    def planar(self) -> bool:
        """All mics in one plane: azimuth observable, elevation only up to its sign."""
        centred = self.mic_positions - self.mic_positions.mean(0)
        return bool(np.linalg.svd(centred, compute_uv=False)[-1] < 1e-4)


def _circle(radius_m: float, angles_deg: list[float]) -> np.ndarray:
    a = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    return np.round(np.stack([radius_m * np.cos(a), radius_m * np.sin(a), 0.0 * a], -1), 6)


# UMA-16 channel k (0-based) at grid column/row (in pitches from the centre, x then y):
# acoular minidsp_uma-16.xml Points 1..16.
_UMA_GRID = [(0.5, -1.5), (1.5, -1.5), (0.5, -0.5), (1.5, -0.5), (0.5, 0.5), (1.5, 0.5),
             (0.5, 1.5), (1.5, 1.5), (-1.5, 1.5), (-0.5, 1.5), (-1.5, 0.5), (-0.5, 0.5),
             (-1.5, -0.5), (-0.5, -0.5), (-1.5, -1.5), (-0.5, -1.5)]

PRESETS: dict[str, ArrayPreset] = {p.name: p for p in (
    ArrayPreset("mmaud-rig", np.array([[_H, _H, _DZ], [-_H, _H, -_DZ], [-_H, -_H, _DZ],
                                       [_H, -_H, -_DZ]]), None, None, (0, 1, 2, 3),
                "simulator stand-in for the MMAUD rig (no published coordinates)"),
    ArrayPreset("compact-4", np.array([[_C, _C, 0.0], [-_C, _C, 0.0], [-_C, -_C, 0.0],
                                       [_C, -_C, 0.0]]), None, None, (0, 1, 2, 3),
                "simulator: a planar 4-mic board, 6.5 cm diagonal"),
    ArrayPreset("distributed-4", np.array([[1.5, 1.5, 0.0], [-1.5, 1.5, 0.4],
                                           [-1.5, -1.5, 0.0], [1.5, -1.5, 0.8]]),
                None, None, (0, 1, 2, 3), "simulator: 4 nodes on a ~3 m baseline"),
    ArrayPreset("uma16", np.array([[gx * _UMA_PITCH, gy * _UMA_PITCH, 0.0]
                                   for gx, gy in _UMA_GRID]), 48000, 16, tuple(range(16)),
                "acoular/acoular acoular/xml/minidsp_uma-16.xml (corrected after acoular "
                "24.03, issue #63); miniDSP UMA-16 v2: 4 x 4 MEMS grid, 42 mm pitch"),
    ArrayPreset("respeaker-usb", _circle(0.032, [180.0, 270.0, 0.0, 90.0]), 16000, 6,
                (1, 2, 3, 4),
                "introlab/odas config/odaslive/respeaker_usb_4_mic_array.cfg (mics); "
                "respeaker/usb_4_mic_array README.md (6-channel firmware: 0 processed, "
                "1-4 raw mics, 5 playback)"),
    ArrayPreset("respeaker-4mic-pi", _circle(0.0405, [180.0, 90.0, 0.0, 270.0]), 16000, 4,
                (0, 1, 2, 3),
                "introlab/odas config/odaslive/respeaker_4_mic_array.cfg; respeaker/mic_array "
                "mic_array.py (MIC_DISTANCE_4 = 0.08127 m)"),
    ArrayPreset("respeaker-6mic", np.array([[-0.0232, 0.0401, 0.0], [-0.0463, 0.0, 0.0],
                                            [-0.0232, -0.0401, 0.0], [0.0232, -0.0401, 0.0],
                                            [0.0463, 0.0, 0.0], [0.0232, 0.0401, 0.0]]),
                16000, 8, (0, 1, 2, 3, 4, 5),
                "introlab/odas config/odaslive/respeaker_6_mic_array.cfg (R = 0.0463 m); "
                "respeaker/seeed-voicecard README.md (8 channels: 6 mics, 2 playback echo)"),
)}

SIMULATOR_PRESETS = ("mmaud-rig", "compact-4", "distributed-4")
"""Presets with no real device behind them."""

ARRAY_PRESETS: dict[str, np.ndarray] = {name: p.mic_positions for name, p in PRESETS.items()}
"""Name -> (M, 3) mic positions (read-only), for code that needs the geometry only."""

DEFAULT_ARRAY = "mmaud-rig"
CUSTOM = "custom"


def get_array(name: str) -> np.ndarray:
    """Mic positions of preset `name`: a fresh (M, 3) float64 array in metres.

    Raises:
        ValueError: unknown preset (the message lists the known ones).
    """
    return get_preset(name).mic_positions.copy()


def get_preset(name: str) -> ArrayPreset:
    """The preset `name`.

    Raises:
        ValueError: unknown name (listing the known ones), or `custom` (which needs a file).
    """
    if name == CUSTOM:
        raise ValueError("array 'custom' has no built-in coordinates: give a geometry file "
                         "(--geometry FILE, see adapters.arrays.load_geometry_file) or "
                         "mic_positions in site.toml")
    if name not in PRESETS:
        raise ValueError(f"unknown array {name!r}; choose from {', '.join(PRESETS)} "
                         f"(or {CUSTOM} with a geometry file)")
    return PRESETS[name]


def load_geometry_file(path: str | Path) -> ArrayPreset:
    """Read a measured array (`custom`) from a TOML file.

    Format (metres in the array's ENU frame, z up, origin at the reference point;
    one row per mic in stream order)::

        name = "my-array"              # optional, default the file's stem
        fs = 48000                     # optional: the device's rate, Hz
        device_channels = 8            # optional: channels the device delivers
        channels = [0, 1, 2, 3]        # optional: 0-based device channel of each mic
        mic_positions = [[0.10, 0.0, 0.0], [0.0, 0.10, 0.0], [-0.10, 0.0, 0.02],
                         [0.0, -0.10, 0.0]]

    Raises:
        FileNotFoundError: no such file. ValueError: a key is missing or wrong (named).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: geometry file not found")
    doc = read_toml(p)
    allowed = {"name", "fs", "device_channels", "channels", "mic_positions"}
    extra = sorted(set(doc) - allowed)
    if extra:
        raise ValueError(f"{p}: unknown key(s) {extra} (expected some of {sorted(allowed)})")
    if "mic_positions" not in doc:
        raise ValueError(f"{p}: mic_positions missing (a list of [x, y, z] in metres)")
    try:
        pos = np.array(doc["mic_positions"], dtype=np.float64)
    except (ValueError, TypeError):
        raise ValueError(f"{p}: mic_positions must be a list of [x, y, z] in metres") from None
    fs = doc.get("fs")
    if fs is not None and (isinstance(fs, bool) or not isinstance(fs, int) or fs <= 0):
        raise ValueError(f"{p}: fs = {fs!r}: expected a positive integer rate in Hz")
    dev = doc.get("device_channels")
    if dev is not None and (isinstance(dev, bool) or not isinstance(dev, int) or dev <= 0):
        raise ValueError(f"{p}: device_channels = {dev!r}: expected a positive integer")
    n = pos.shape[0] if pos.ndim == 2 else 0
    chans = doc.get("channels", list(range(n)))
    if not isinstance(chans, list) or not all(isinstance(c, int) and not isinstance(c, bool)
                                              for c in chans):
        raise ValueError(f"{p}: channels = {chans!r}: expected a list of 0-based integers")
    try:
        return ArrayPreset(str(doc.get("name", p.stem)), pos, fs, dev, tuple(chans),
                           f"measured ({p.name})")
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


def resolve_array(preset: str | None = None, geometry_file: str | Path | None = None
                  ) -> ArrayPreset:
    """A preset by name, or a measured array from `geometry_file` (exactly one of them;
    `preset = "custom"` with a file is allowed)."""
    if geometry_file is not None:
        if preset not in (None, CUSTOM):
            raise ValueError(f"array {preset!r} and a geometry file: give one of them")
        return load_geometry_file(geometry_file)
    if preset is None:
        raise ValueError("give a preset name or a geometry file")
    return get_preset(preset)
