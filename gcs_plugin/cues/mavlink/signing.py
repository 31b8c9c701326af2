"""MAVLink 2 message signing: key files and how a MAVLink object is set up.

A key is 32 bytes. A key file holds either the 32 raw bytes or 64 hex
characters (whitespace ignored). MAVProxy (`signing setup PASSPHRASE`) and
Mission Planner derive the key as SHA-256 of a passphrase:
`key_from_passphrase` gives the same key, so the three can share one link.

Outgoing messages are signed with the key. Incoming messages are verified by
pymavlink; a badly signed message (wrong key, old or replayed timestamp) is always
rejected by the parser (it comes out as BAD_DATA and is dropped and counted by our
link); an unsigned one too when signing is required (the default with a key:
[mavlink] require_signed), otherwise unsigned messages are accepted.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["KEY_BYTES", "SigningConfig", "apply_signing", "key_from_passphrase",
           "load_signing_key", "write_signing_key"]

KEY_BYTES = 32
_EPOCH_2015_S = 1420070400


@dataclass(frozen=True)
class SigningConfig:
    """Signing of one link.

    Attributes:
        key: 32-byte secret key.
        require_signed: reject incoming messages without a valid signature (False: accept
            unsigned ones; a wrong signature is rejected either way).
        link_id: link id written into outgoing signatures (0..255).
    """

    key: bytes
    require_signed: bool = True
    link_id: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link_id must be in [0, 255], got {self.link_id}")


def key_from_passphrase(passphrase: str) -> bytes:
    """SHA-256 of the passphrase, as MAVProxy's `signing setup` and Mission Planner do."""
    if not passphrase:
        raise ValueError("signing passphrase must not be empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_signing_key(path: str | Path) -> bytes:
    """Read a key file: 32 raw bytes, or 64 hex characters.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file holds neither form.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such signing key file")
    raw = p.read_bytes()
    if len(raw) == KEY_BYTES:
        return raw
    text = b"".join(raw.split())
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"{p}: a signing key file must hold {KEY_BYTES} raw bytes or "
                     f"{2 * KEY_BYTES} hex characters, got {len(raw)} bytes")


def write_signing_key(path: str | Path, key: bytes) -> Path:
    """Write `key` as 32 raw bytes (mode 0600)."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
    p = Path(path)
    p.write_bytes(key)
    p.chmod(0o600)
    return p


class _UnsignedOnly:
    """allow_unsigned_callback of `require_signed = false`: accepts an unsigned message but
    not one whose signature failed. pymavlink calls it for both, having just counted a
    failed signature in `signing.badsig_count`; a change of that count marks the call."""

    def __init__(self) -> None:
        self._bad = 0

    def __call__(self, mav: Any, _msg_id: int) -> bool:
        bad = int(mav.signing.badsig_count)
        if bad != self._bad:
            self._bad = bad
            return False
        return True


def _reject_unsigned(_mav: Any, _msg_id: int) -> bool:
    return False


def apply_signing(mav: Any, cfg: SigningConfig, now_unix_s: float | None = None) -> None:
    """Set up signing on a pymavlink MAVLink (v2) object.

    Args:
        mav: a `pymavlink.dialects.v20.*.MAVLink` instance.
        cfg: the key and policy.
        now_unix_s: wall time for the initial signing timestamp (10 us units since
            2015-01-01, as the MAVLink spec defines); default time.time().
    """
    now = time.time() if now_unix_s is None else now_unix_s
    mav.signing.secret_key = cfg.key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = cfg.link_id
    mav.signing.allow_unsigned_callback = _reject_unsigned if cfg.require_signed \
        else _UnsignedOnly()
    mav.signing.timestamp = int(max(now - _EPOCH_2015_S, 0.0) * 100_000)
