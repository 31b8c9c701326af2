"""Microphone array presets: re-exported from `adapters.arrays`, where they live.

The presets are pure data that both the runtime (`gcs_plugin.app.config`, a site's
`preset = "..."`) and the simulator need; they sit in `adapters` so that the
import direction stays `gcs_plugin -> adapters` and `sim_harness -> adapters`.
"""

from __future__ import annotations

from adapters.arrays import ARRAY_PRESETS, DEFAULT_ARRAY, get_array

__all__ = ["ARRAY_PRESETS", "DEFAULT_ARRAY", "get_array"]
