"""Session directories for the simulator: a thin re-export of `adapters.session`.

The format (DESIGN section 6) is read and written in one place,
`adapters/session.py`, because the runtime reads sessions too; the simulator
uses it through this module.
"""

from __future__ import annotations

from adapters.session import (
    AUDIO_FILE,
    META_FILE,
    SAMPLE_FORMATS,
    TRUTH_FILE,
    Session,
    SessionError,
    Site,
    Truth,
    read_audio_frames,
    read_meta,
    read_session,
    read_truth,
    write_session,
)

__all__ = [
    "AUDIO_FILE", "META_FILE", "SAMPLE_FORMATS", "TRUTH_FILE", "Session", "SessionError", "Site",
    "Truth", "read_audio_frames", "read_meta", "read_session", "read_truth", "write_session",
]
