"""Read a TOML file with one error on bad content: `read_toml(path, error)`.

Every TOML file the project reads (session and site-session meta.toml, array geometry
files, site layouts, drone scenarios) goes through it, so "not valid TOML" reads the same
everywhere: `<path>: not valid TOML (<what tomllib said>)`, raised as `error` (ValueError,
or SessionError for sessions, which is a ValueError too).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

__all__ = ["read_toml"]


def read_toml(path: str | Path, error: type[ValueError] = ValueError) -> dict[str, Any]:
    """The parsed TOML document at `path`; `error` naming the file when it is not valid TOML
    or not UTF-8 (OSError, e.g. a missing file, passes through)."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{p}: not valid TOML ({exc})") from None
