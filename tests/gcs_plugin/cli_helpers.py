"""Running `cuas` as a real process from a test: the command line and its environment."""

from __future__ import annotations

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def cuas_cmd(*args: str) -> list[str]:
    """`python -m cuas.cli ARGS` with this interpreter."""
    return [sys.executable, "-m", "cuas.cli", *args]


def cuas_env() -> dict[str, str]:
    """This environment with the repository first on PYTHONPATH and unbuffered output (so a
    test reading a child's stderr line by line sees each line as it is written)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if "PYTHONPATH" in env
                                     else "")
    env["PYTHONUNBUFFERED"] = "1"
    return env
