"""Microphone array presets (issue 2 item 3), shared by the runtime and the simulator.

Every preset is a (M, 3) float64 array of microphone positions in metres in the
array's local ENU frame (origin at the array reference point, z up), the frame
of `meta.toml` [array] mic_positions and of the MMAUD ground truth.

Glossary: M microphones.

- `mmaud-rig` (default): 4 microphones at the corners of a rig frame 0.6 m
  square, two corners raised and two lowered by 0.1 m so that the array is not
  coplanar and elevation is observable. The real MMAUD rig geometry is not
  published (Yuan et al., "MMAUD: A Comprehensive Multi-Modal Anti-UAV Dataset",
  ICRA 2024, give no mic coordinates); this is a stand-in of the right size.
- `compact-4`: a 4-microphone board 6.5 cm across (the diagonal), planar, like
  a ReSpeaker-class USB array (elevation is only weakly observable: up/down
  mirror ambiguity).
- `distributed-4`: 4 nodes on a baseline of about 3 m, at different heights.
"""

from __future__ import annotations

import numpy as np

_H = 0.3  # half side of the mmaud-rig square, m
_DZ = 0.1  # height offset of the raised/lowered corners, m
_C = 0.065 / 2 / np.sqrt(2.0)  # compact-4 half side: diagonal 6.5 cm

ARRAY_PRESETS: dict[str, np.ndarray] = {
    "mmaud-rig": np.array(
        [[_H, _H, _DZ], [-_H, _H, -_DZ], [-_H, -_H, _DZ], [_H, -_H, -_DZ]], dtype=np.float64
    ),
    "compact-4": np.array(
        [[_C, _C, 0.0], [-_C, _C, 0.0], [-_C, -_C, 0.0], [_C, -_C, 0.0]], dtype=np.float64
    ),
    "distributed-4": np.array(
        [[1.5, 1.5, 0.0], [-1.5, 1.5, 0.4], [-1.5, -1.5, 0.0], [1.5, -1.5, 0.8]],
        dtype=np.float64,
    ),
}
DEFAULT_ARRAY = "mmaud-rig"


def get_array(name: str) -> np.ndarray:
    """Mic positions of preset `name`: a fresh (M, 3) float64 array in metres.

    Raises:
        ValueError: unknown preset (the message lists the known ones).
    """
    if name not in ARRAY_PRESETS:
        raise ValueError(f"unknown array {name!r}; choose from {', '.join(ARRAY_PRESETS)}")
    return ARRAY_PRESETS[name].copy()
