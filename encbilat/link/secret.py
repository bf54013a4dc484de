"""The per-session link secret and the per-direction MAC keys derived from it.

Both nodes of a session receive the same 32-byte *link secret* out of band (from the
supervisor over a local pipe, or from a ``0600`` file for a two-host lab run). The
packet MAC never uses it directly: each direction gets its own key

.. math::

    K_{a \\to b} = \\mathrm{HKDF\\text{-}SHA256}(\\text{salt} = \\text{session id},\\;
                  \\text{IKM} = \\text{link secret},\\;
                  \\text{info} = \\texttt{"encbilat v1 a->b"},\\; L = 32)

(RFC 5869), so a packet sent leader→follower does not verify when reflected back to
the leader, and a packet from one session does not verify in another.

Example:
    >>> secret = new_link_secret()
    >>> keys = derive_direction_keys(secret, b"\\x00" * 16)
    >>> keys.leader_to_follower != keys.follower_to_leader
    True
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from encbilat.errors import ConfigError
from encbilat.types import Role

__all__ = [
    "LINK_SECRET_BYTES",
    "SESSION_ID_BYTES",
    "DirectionKeys",
    "derive_direction_keys",
    "direction_label",
    "hkdf_expand",
    "hkdf_extract",
    "hkdf_sha256",
    "load_link_secret",
    "new_link_secret",
    "new_session_id",
    "write_link_secret",
]

LINK_SECRET_BYTES = 32
"""Length of the link secret in bytes."""

SESSION_ID_BYTES = 16
"""Length of the session id in bytes (random, public, carried in every packet)."""

_HASH_LEN = 32


def new_link_secret() -> bytes:
    """A fresh 32-byte link secret from :mod:`secrets`.

    Example:
        >>> len(new_link_secret())
        32
    """
    return secrets.token_bytes(LINK_SECRET_BYTES)


def new_session_id() -> bytes:
    """A fresh random 16-byte session id (public; the HKDF salt).

    Example:
        >>> len(new_session_id())
        16
    """
    return secrets.token_bytes(SESSION_ID_BYTES)


def hkdf_extract(salt: bytes, ikm: bytes) -> bytes:
    """RFC 5869 HKDF-Extract with SHA-256: ``PRK = HMAC(salt, IKM)``.

    An empty salt is replaced by 32 zero bytes, as the RFC specifies.
    """
    if not salt:
        salt = b"\x00" * _HASH_LEN
    return hmac.new(salt, ikm, hashlib.sha256).digest()


def hkdf_expand(prk: bytes, info: bytes, length: int) -> bytes:
    """RFC 5869 HKDF-Expand with SHA-256.

    Raises:
        ConfigError: if ``length`` is not in 1..8160 (255 hash blocks) or the PRK is
            shorter than the hash.
    """
    if not 1 <= length <= 255 * _HASH_LEN:
        raise ConfigError(
            f"HKDF output length must be 1..{255 * _HASH_LEN} bytes, got {length}"
        )
    if len(prk) < _HASH_LEN:
        raise ConfigError(f"HKDF PRK must be at least {_HASH_LEN} bytes, got {len(prk)}")
    out = b""
    block = b""
    counter = 1
    while len(out) < length:
        block = hmac.new(prk, block + info + bytes([counter]), hashlib.sha256).digest()
        out += block
        counter += 1
    return out[:length]


def hkdf_sha256(ikm: bytes, *, salt: bytes, info: bytes, length: int = 32) -> bytes:
    """HKDF-SHA256 (extract then expand), RFC 5869.

    Example (RFC 5869 test case 1):
        >>> okm = hkdf_sha256(bytes([0x0B] * 22), salt=bytes(range(13)),
        ...                   info=bytes(range(0xF0, 0xFA)), length=42)
        >>> okm.hex()[:16]
        '3cb25f25faacd57a'
    """
    return hkdf_expand(hkdf_extract(salt, ikm), info, length)


def direction_label(sender: Role) -> bytes:
    """The HKDF info label of the direction *from* ``sender`` to its peer.

    Example:
        >>> direction_label("leader")
        b'encbilat v1 leader->follower'
    """
    if sender == "leader":
        return b"encbilat v1 leader->follower"
    if sender == "follower":
        return b"encbilat v1 follower->leader"
    raise ConfigError(f"role must be 'leader' or 'follower', got {sender!r}")


@dataclass(frozen=True, slots=True, repr=False)
class DirectionKeys:
    """The two 32-byte MAC keys of a session (secret: never printed)."""

    leader_to_follower: bytes
    follower_to_leader: bytes

    def sending(self, role: Role) -> bytes:
        """The key ``role`` uses to MAC what it sends."""
        return self.leader_to_follower if role == "leader" else self.follower_to_leader

    def receiving(self, role: Role) -> bytes:
        """The key ``role`` uses to verify what it receives from its peer."""
        return self.follower_to_leader if role == "leader" else self.leader_to_follower

    def __repr__(self) -> str:
        return "DirectionKeys(<secret>)"


def _check_secret(secret: bytes) -> None:
    if not isinstance(secret, bytes | bytearray) or len(secret) != LINK_SECRET_BYTES:
        actual = len(secret) if isinstance(secret, bytes | bytearray) else type(secret).__name__
        raise ConfigError(
            f"link secret must be exactly {LINK_SECRET_BYTES} bytes, got {actual}; "
            "create one with encbilat.link.new_link_secret()"
        )


def derive_direction_keys(secret: bytes, session_id: bytes) -> DirectionKeys:
    """Derive both per-direction MAC keys from the link secret and the session id.

    Raises:
        ConfigError: if the secret is not 32 bytes or the session id not 16 bytes.
    """
    _check_secret(secret)
    if not isinstance(session_id, bytes) or len(session_id) != SESSION_ID_BYTES:
        raise ConfigError(
            f"session id must be {SESSION_ID_BYTES} bytes, got {session_id!r:.40}; "
            "create one with encbilat.link.new_session_id()"
        )
    prk = hkdf_extract(session_id, bytes(secret))
    return DirectionKeys(
        leader_to_follower=hkdf_expand(prk, direction_label("leader"), 32),
        follower_to_leader=hkdf_expand(prk, direction_label("follower"), 32),
    )


def load_link_secret(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte link secret from a file only its owner can read.

    The file holds the raw 32 bytes (or 64 hex digits, optionally followed by a
    newline). It is refused if it cannot be read, has the wrong length, is not a
    regular file, or is accessible by group or others (``mode & 0o077 != 0``).

    Raises:
        ConfigError: with the path, what was expected and how to fix it.

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp()
        >>> p = write_link_secret(os.path.join(d, "link.key"), new_link_secret())
        >>> len(load_link_secret(p))
        32
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as exc:
        raise ConfigError(
            f"cannot read link secret file {str(p)!r}: {exc.strerror or exc}; "
            "expected a readable regular file (not a symlink) of 32 bytes with mode 0600"
        ) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(
                f"link secret {str(p)!r} is not a regular file; expected a 0600 file"
            )
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise ConfigError(
                f"link secret file {str(p)!r} has mode {mode:04o}, readable or writable "
                f"by group/others; expected 0600. Fix: chmod 600 {str(p)!r}"
            )
        size = st.st_size
        data = os.read(fd, 4 * LINK_SECRET_BYTES) if size <= 4 * LINK_SECRET_BYTES else b""
    except OSError as exc:
        raise ConfigError(
            f"cannot read link secret file {str(p)!r}: {exc.strerror or exc}"
        ) from None
    finally:
        os.close(fd)
    if len(data) != LINK_SECRET_BYTES:
        text = data.strip()
        if len(text) == 2 * LINK_SECRET_BYTES:
            try:
                data = bytes.fromhex(text.decode("ascii"))
            except (UnicodeDecodeError, ValueError):
                pass
    if len(data) != LINK_SECRET_BYTES:
        raise ConfigError(
            f"link secret file {str(p)!r} holds {size} bytes; expected exactly "
            f"{LINK_SECRET_BYTES} raw bytes or {2 * LINK_SECRET_BYTES} hex digits. "
            "Fix: write a new one with encbilat.link.write_link_secret()"
        )
    return data


def write_link_secret(path: str | os.PathLike[str], secret: bytes) -> Path:
    """Write ``secret`` (raw bytes) to a new file created with mode 0600.

    Refuses to overwrite an existing file.

    Raises:
        ConfigError: if the secret is not 32 bytes or the file exists / cannot be made.
    """
    _check_secret(secret)
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise ConfigError(
            f"cannot create link secret file {str(p)!r}: {exc.strerror or exc}; "
            "expected a new path (existing files are never overwritten)"
        ) from None
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, bytes(secret))
    finally:
        os.close(fd)
    return p
