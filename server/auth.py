"""API tokens, roles, console sessions, CSRF and the failed-login limiter.

**Tokens** are ``ebt_`` + 43 URL-safe characters from :func:`secrets.token_urlsafe`
(256 bits). Only ``SHA-256(token)`` is stored. A slow password hash (bcrypt, scrypt,
argon2) protects *low-entropy* human passwords against offline guessing; a 256-bit
random token cannot be guessed from its hash (2^256 work), so one fast SHA-256 is
enough and keeps per-request verification cheap. Lookup is by the hash (indexed), and
the stored hash is compared again with :func:`hmac.compare_digest` (constant time).

**Roles** (ordered): ``viewer`` (read) < ``operator`` (trials, keys, e-stop, models)
< ``admin`` (tokens, delete).

**Sessions** for the browser console: ``POST /api/v1/auth/login`` with a token sets an
HttpOnly, SameSite=Strict cookie holding a random session secret (only its hash is
stored). Mutating requests authenticated by that cookie must send the header
``X-CSRF-Token`` whose value, derived from the session secret, the login response and
``GET /api/v1/auth/me`` return.

Example::

    >>> tok = new_token()
    >>> tok.startswith("ebt_") and len(hash_token(tok)) == 64
    True
    >>> role_allows("admin", "operator"), role_allows("viewer", "operator")
    (True, False)
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any, Literal

import sqlite_utils

from server.storage import utcnow

__all__ = [
    "CSRF_HEADER",
    "ROLES",
    "SESSION_COOKIE",
    "LoginLimiter",
    "Principal",
    "Role",
    "create_session",
    "create_token",
    "csrf_for",
    "hash_token",
    "list_tokens",
    "login_source",
    "new_token",
    "revoke_token",
    "role_allows",
    "verify_session",
    "verify_token",
]

Role = Literal["viewer", "operator", "admin"]
ROLES: tuple[Role, ...] = ("viewer", "operator", "admin")
SESSION_COOKIE = "encbilat_session"
CSRF_HEADER = "X-CSRF-Token"
TOKEN_PREFIX = "ebt_"  # noqa: S105 - a public prefix, not a secret


@dataclass(frozen=True)
class Principal:
    """Who is calling: token id and name, role, and how they authenticated."""

    token_id: int
    name: str
    role: Role
    via: Literal["bearer", "cookie"]
    session_secret: str | None = None

    def __repr__(self) -> str:  # never show the session secret
        return f"Principal(token_id={self.token_id}, name={self.name!r}, role={self.role!r})"

    @property
    def actor(self) -> str:
        """Name used in the audit log and run ``operator`` field."""
        return f"{self.name}#{self.token_id}"


def role_allows(have: str, need: str) -> bool:
    """``True`` if role ``have`` includes the rights of role ``need``."""
    if need not in ROLES:
        raise ValueError(f"unknown role {need!r}; expected one of {ROLES}")
    return have in ROLES and ROLES.index(have) >= ROLES.index(need)


def new_token() -> str:
    """A fresh 256-bit API token (show it once; store only :func:`hash_token`)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """SHA-256 hex digest of a token or session secret."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def csrf_for(session_secret: str) -> str:
    """The CSRF header value belonging to a session (derived, so not stored)."""
    return hashlib.sha256(b"encbilat-csrf:" + session_secret.encode("utf-8")).hexdigest()


# -- token rows (run on the writer for writes, on a reader for verify) -------------------
def create_token(db: sqlite_utils.Database, *, role: str, name: str,
                 created_by: str) -> tuple[int, str]:
    """Insert a token row; returns ``(id, token)`` — the only time the token exists."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
    if not name or len(name) > 100:
        raise ValueError("token name must be 1-100 characters")
    token = new_token()
    pk = db["tokens"].insert({"name": name, "role": role, "token_hash": hash_token(token),
                              "created": utcnow(), "created_by": created_by,
                              "last_used": None, "revoked": None}).last_pk
    return int(pk), token


def list_tokens(db: sqlite_utils.Database) -> list[dict[str, Any]]:
    """Token metadata (never the hash)."""
    return list(db.query("SELECT id, name, role, created, created_by, last_used, revoked "
                         "FROM tokens ORDER BY id"))


def revoke_token(db: sqlite_utils.Database, token_id: int) -> bool:
    """Revoke a token and its sessions; ``False`` if no such live token."""
    cur = db.execute("UPDATE tokens SET revoked = ? WHERE id = ? AND revoked IS NULL",
                     [utcnow(), token_id])
    db.execute("DELETE FROM sessions WHERE token_id = ?", [token_id])
    return cur.rowcount > 0


def verify_token(db: sqlite_utils.Database, token: str) -> Principal | None:
    """The principal for a bearer token, or ``None`` (unknown, revoked, malformed)."""
    if not token.startswith(TOKEN_PREFIX) or len(token) > 200:
        return None
    digest = hash_token(token)
    row = db.execute("SELECT id, name, role, token_hash, revoked FROM tokens "
                     "WHERE token_hash = ?", [digest]).fetchone()
    if row is None or not hmac.compare_digest(row[3], digest) or row[4] is not None:
        return None
    return Principal(int(row[0]), str(row[1]), row[2], "bearer")


def create_session(db: sqlite_utils.Database, *, token_id: int, ttl_s: float) -> str:
    """Start a console session for a token; returns the cookie value (session secret)."""
    secret = secrets.token_urlsafe(32)
    now = datetime.now(UTC)
    db.execute("DELETE FROM sessions WHERE expires < ?", [now.isoformat()])
    db["sessions"].insert({"session_hash": hash_token(secret), "token_id": token_id,
                           "created": now.isoformat(),
                           "expires": (now + timedelta(seconds=ttl_s)).isoformat()})
    return secret


def delete_session(db: sqlite_utils.Database, secret: str) -> None:
    """End a session (logout)."""
    db.execute("DELETE FROM sessions WHERE session_hash = ?", [hash_token(secret)])


def verify_session(db: sqlite_utils.Database, secret: str) -> Principal | None:
    """The principal of a live session cookie, or ``None``."""
    if not secret or len(secret) > 200:
        return None
    digest = hash_token(secret)
    row = db.execute(
        "SELECT s.session_hash, s.expires, t.id, t.name, t.role, t.revoked FROM sessions s "
        "JOIN tokens t ON t.id = s.token_id WHERE s.session_hash = ?", [digest]).fetchone()
    if row is None or not hmac.compare_digest(row[0], digest) or row[5] is not None:
        return None
    if row[1] < datetime.now(UTC).isoformat():
        return None
    return Principal(int(row[2]), str(row[3]), row[4], "cookie", session_secret=secret)


class LoginLimiter:
    """Per-source failed-login backoff.

    Each source (see :func:`login_source`) may fail ``max_failures`` times per
    ``window_s``; after that it waits ``window_s``, and every further failure after a
    wait doubles the wait, up to ``max_backoff_s``. A good login clears the source.
    The state is per source only, so one source cannot lock out another: on a shared
    machine the source of a loopback client is its **local user id**, not the address
    every local client shares.

    Example::

        >>> lim = LoginLimiter(max_failures=2, window_s=60)
        >>> lim.failure("a"); lim.failure("a")
        >>> lim.retry_after("a") > 0, lim.retry_after("b")
        (True, 0.0)
    """

    def __init__(self, *, max_failures: int = 5, window_s: float = 60.0,
                 max_backoff_s: float = 900.0, max_sources: int = 10_000) -> None:
        self.max_failures, self.window_s = max_failures, window_s
        self.max_backoff_s = max(max_backoff_s, window_s)
        self.max_sources = max_sources
        self._fails: dict[str, deque[float]] = {}
        self._blocked: dict[str, tuple[float, int]] = {}  # source -> (until, level)
        self._lock = threading.Lock()

    def _prune(self, key: str, now: float) -> deque[float]:
        q = self._fails.setdefault(key, deque())
        while q and now - q[0] > self.window_s:
            q.popleft()
        return q

    def retry_after(self, key: str) -> float:
        """Seconds until ``key`` may try again (0 if it may now)."""
        now = time.monotonic()
        with self._lock:
            until, _ = self._blocked.get(key, (0.0, 0))
            return max(0.0, until - now)

    def failure(self, key: str) -> None:
        """Record one failed attempt (may start or lengthen the source's backoff)."""
        now = time.monotonic()
        with self._lock:
            if len(self._fails) > self.max_sources:  # bounded memory under a spray
                stale = [k for k, q in self._fails.items()
                         if not q or now - q[-1] > self.window_s]
                for k in stale:
                    self._fails.pop(k, None)
            q = self._prune(key, now)
            q.append(now)
            until, level = self._blocked.get(key, (0.0, 0))
            if level > 0 and now >= until:
                # A failure right after a wait: double it (the source keeps guessing).
                level += 1
            elif len(q) >= self.max_failures:
                level = max(level, 1)
            else:
                return
            wait = min(self.window_s * 2 ** (level - 1), self.max_backoff_s)
            self._blocked[key] = (now + wait, level)
            q.clear()

    def success(self, key: str) -> None:
        """Forget the failures of ``key`` after a good login."""
        with self._lock:
            self._fails.pop(key, None)
            self._blocked.pop(key, None)


def _loopback_peer_uid(host: str, port: int, server: tuple[str, int] | None) -> int | None:
    """The local user id owning the client end of a loopback TCP connection.

    Read from ``/proc/net/tcp{,6}``: the row whose local address is the client's
    (host, port) and whose remote port is the server's. None if not found (not Linux,
    or the connection is gone).
    """
    import ipaddress

    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return None
    want_port = f"{port:04X}"
    server_port = f"{server[1]:04X}" if server else None
    candidates: list[tuple[str, str]] = []
    if ip.version == 4:
        packed = ip.packed[::-1].hex().upper()  # /proc prints the u32 in host order (LE)
        candidates.append(("/proc/net/tcp", packed))
        v6 = ipaddress.IPv6Address("::ffff:" + host).packed
        candidates.append(("/proc/net/tcp6", "".join(
            v6[i:i + 4][::-1].hex().upper() for i in range(0, 16, 4))))
    else:
        candidates.append(("/proc/net/tcp6", "".join(
            ip.packed[i:i + 4][::-1].hex().upper() for i in range(0, 16, 4))))
    for path, addr in candidates:
        try:
            with open(path, encoding="ascii") as fh:
                next(fh, None)
                for line in fh:
                    cols = line.split()
                    if len(cols) < 8:
                        continue
                    if cols[1] != f"{addr}:{want_port}":
                        continue
                    if server_port is not None and not cols[2].endswith(f":{server_port}"):
                        continue
                    return int(cols[7])
        except OSError:
            continue
    return None


def login_source(conn: Any) -> str:
    """The limiter's key for a connection: the real peer, never a header.

    ``conn.client`` is the TCP peer (uvicorn replaces it from ``X-Forwarded-For`` only
    for proxies listed in the ``forwarded_allow_ips`` setting). A loopback peer is
    keyed by its local user id (``uid:1000``), so local users cannot lock each other
    out; any other peer by its address (IPv6 by its /64).
    """
    import ipaddress

    client = conn.client  # None for a client without a TCP peer (ASGI test clients)
    host = client.host if client else "unknown"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return f"host:{host}"
    if ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped and ip.ipv4_mapped.is_loopback):
        server = conn.scope.get("server") if hasattr(conn, "scope") else None
        uid = _loopback_peer_uid(host, int(client.port), server)
        if uid is not None:
            return f"uid:{uid}"
        return f"ip:{host}"
    if ip.version == 6:
        return f"ip6:{ipaddress.IPv6Network(f'{host}/64', strict=False).network_address}/64"
    return f"ip:{host}"
