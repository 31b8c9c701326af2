"""`--out` directories of the commands that write files: no silent overwrite.

`cuas replay`, `cuas sim`, `cuas record` and `cuas eval` call
`prepare_output_dir(out, command, force)` before writing anything:

- `out` missing or empty (or holding only a marker: a run that failed before
  writing): created, and a marker file `.cuas-output.json`
  (`{"command": "replay"}`: no time stamp, so that the same run gives the same
  bytes) is written into it, so that a later run knows the directory is that
  command's own previous output;
- `out` a session directory (it holds meta.toml or audio.wav): refused, even
  with `--force`, unless it is the command's own previous output and
  `sessions_ok` (only `cuas sim`, whose output is a session, passes it);
- `out` non-empty and the command's own previous output (its marker, or what
  `is_own` recognises: `cuas eval`'s manifest.json of a run made before markers
  existed): refused unless `force`; `resumable` commands (`cuas eval`) go on
  without it;
- `out` non-empty and not the command's own output: refused unless `force`.

Every refusal is one `OutputDirError` (a ValueError: the dispatcher prints it
as one line `cuas COMMAND: error: ...`, exit 2) naming the directory and the flag.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from adapters.session import AUDIO_FILE, META_FILE

OUTPUT_MARKER = ".cuas-output.json"


class OutputDirError(ValueError):
    """An `--out` directory a command refuses to write into."""


def is_session_dir(path: Path) -> bool:
    """True if `path` is a directory holding meta.toml or audio.wav (a session)."""
    return path.is_dir() and ((path / META_FILE).exists() or (path / AUDIO_FILE).exists())


def marker_command(path: Path) -> str | None:
    """The command named by `path`'s marker file, None without a readable one."""
    try:
        doc = json.loads((path / OUTPUT_MARKER).read_text())
    except (OSError, ValueError):
        return None
    cmd = doc.get("command") if isinstance(doc, dict) else None
    return cmd if isinstance(cmd, str) else None


def _listing(path: Path, limit: int = 3) -> str:
    names = sorted(p.name for p in path.iterdir() if p.name != OUTPUT_MARKER)
    more = f", ... ({len(names)} entries)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def prepare_output_dir(out: str | Path, command: str, force: bool, *,
                       resumable: bool = False, sessions_ok: bool = False,
                       is_own: Callable[[Path], bool] | None = None) -> Path:
    """Check that `command` may write into `out`, create it and mark it as its output.

    Args:
        out: the `--out` directory.
        command: the command name ("replay", "sim", "record", "eval").
        force: `--force` was given.
        resumable: the command continues its own previous output (no `--force` needed).
        sessions_ok: the command's own output is a session directory (`cuas sim`).
        is_own: recognises the command's own output written before markers existed.

    Returns:
        The directory (created).

    Raises:
        OutputDirError: `out` is a file, a session directory, or a non-empty directory the
            command may not write into (the message names it and the flag).
    """
    d = Path(out)
    if d.exists() and not d.is_dir():
        raise OutputDirError(f"--out {d}: exists and is not a directory")
    nonempty = d.is_dir() and any(p.name != OUTPUT_MARKER for p in d.iterdir())
    own = nonempty and (marker_command(d) == command or (is_own is not None and is_own(d)))
    if is_session_dir(d) and not (own and sessions_ok):
        raise OutputDirError(
            f"--out {d}: is a session directory (holds {META_FILE} or {AUDIO_FILE}); "
            f"cuas {command} never writes into one, even with --force: choose another --out")
    if nonempty and not force:
        if own and resumable:
            return d
        if own:
            raise OutputDirError(f"--out {d}: holds the output of an earlier cuas {command}; "
                                 "pass --force to overwrite it, or choose another --out")
        raise OutputDirError(f"--out {d}: is not empty ({_listing(d)}) and is not the output "
                             f"of cuas {command}; pass --force to write into it anyway, or "
                             "choose another --out")
    d.mkdir(parents=True, exist_ok=True)
    if marker_command(d) != command:
        (d / OUTPUT_MARKER).write_text(json.dumps({"command": command}) + "\n")
    return d
