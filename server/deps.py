"""FastAPI dependencies: the app context, a reader connection, the current operator.

Works for HTTP requests and WebSockets alike (``HTTPConnection``), so other routers
(e.g. the Viser relay) can reuse :func:`get_principal` / :func:`require_role`.

Authentication, in order: ``Authorization: Bearer <token>`` (scripts), else the
console's session cookie; a cookie-authenticated request with a mutating method
(POST/PUT/PATCH/DELETE) must carry a matching ``X-CSRF-Token`` header.
"""

from __future__ import annotations

import contextlib
import hmac
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any

import sqlite_utils
from fastapi import Depends, HTTPException, status
from starlette.requests import HTTPConnection

from server import auth, crud
from server.auth import CSRF_HEADER, SESSION_COOKIE, Principal
from server.storage import utcnow

if TYPE_CHECKING:
    from server.live import LiveHub
    from server.settings import Settings
    from server.storage import Storage
    from server.supervisor import Supervisor
    from server.trials import TrialBackend

__all__ = ["AdminDep", "AppContext", "CtxDep", "DbDep", "OperatorDep", "ViewerDep",
           "get_ctx", "get_db", "get_principal", "require_role"]

_SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}


@dataclass
class AppContext:
    """Everything a request may need; one per app (``app.state.ctx``)."""

    settings: Settings
    storage: Storage
    supervisor: Supervisor
    hub: LiveHub
    backend: TrialBackend
    limiter: auth.LoginLimiter
    started_monotonic: float = field(default_factory=time.monotonic)
    extra: dict[str, Any] = field(default_factory=dict)


def get_ctx(conn: HTTPConnection) -> AppContext:
    """The app's :class:`AppContext`."""
    return conn.app.state.ctx  # type: ignore[no-any-return]


CtxDep = Annotated[AppContext, Depends(get_ctx)]


def get_db(ctx: CtxDep) -> Iterator[sqlite_utils.Database]:
    """A reader connection of its own for this request."""
    with ctx.storage.reader() as db:
        yield db


DbDep = Annotated[sqlite_utils.Database, Depends(get_db)]


def _unauthorized(msg: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail=msg,
                         headers={"WWW-Authenticate": "Bearer"})


_TOUCH_EVERY_S = 30.0
"""``tokens.last_used`` is refreshed at most this often per token (one queued write)."""


def _touch(ctx: AppContext, principal: Principal) -> Principal:
    """Record the token's use in ``tokens.last_used`` (throttled, off the request path)."""
    now = time.monotonic()
    seen = ctx.extra.setdefault("token_touched", {})
    last = seen.get(principal.token_id)
    if last is None or now - last >= _TOUCH_EVERY_S:
        seen[principal.token_id] = now

        stamp, tid = utcnow(), principal.token_id
        with contextlib.suppress(Exception):  # shutting down: not worth failing the request
            ctx.storage.submit(lambda db: db.execute(
                "UPDATE tokens SET last_used = ? WHERE id = ?", [stamp, tid]), urgent=False)
    return principal


def get_principal(conn: HTTPConnection, ctx: CtxDep) -> Principal:
    """Authenticate the caller (bearer token or session cookie + CSRF)."""
    header = conn.headers.get("authorization")
    if header:
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise _unauthorized("Authorization header must be 'Bearer <token>'")
        with ctx.storage.reader() as db:
            principal = auth.verify_token(db, token.strip())
        if principal is None:
            raise _unauthorized("invalid or revoked token; create one with "
                                "'encbilat token create --role viewer'")
        return _touch(ctx, principal)
    cookie = conn.cookies.get(SESSION_COOKIE)
    if cookie:
        with ctx.storage.reader() as db:
            principal = auth.verify_session(db, cookie)
        if principal is None:
            raise _unauthorized("session expired or revoked; log in again")
        method = conn.scope.get("method", "GET")
        if method not in _SAFE_METHODS:
            sent = conn.headers.get(CSRF_HEADER, "")
            if not hmac.compare_digest(sent.encode(), auth.csrf_for(cookie).encode()):
                raise HTTPException(status.HTTP_403_FORBIDDEN,
                                    detail=f"missing or wrong {CSRF_HEADER} header; a cookie "
                                    "session must send the csrf_token from /api/v1/auth/me")
        return _touch(ctx, principal)
    raise _unauthorized("authentication required: send 'Authorization: Bearer <token>' "
                        "or log in at /api/v1/auth/login")


def require_role(role: auth.Role) -> Callable[..., Principal]:
    """A dependency that authenticates and requires at least ``role``."""

    def dep(principal: Annotated[Principal, Depends(get_principal)]) -> Principal:
        if not auth.role_allows(principal.role, role):
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                detail=f"this needs the {role!r} role; your token has "
                                f"{principal.role!r}")
        return principal

    dep.__name__ = f"require_{role}"
    return dep


ViewerDep = Annotated[Principal, Depends(require_role("viewer"))]
OperatorDep = Annotated[Principal, Depends(require_role("operator"))]
AdminDep = Annotated[Principal, Depends(require_role("admin"))]


def run_not_found(run_id: int) -> HTTPException:
    """The API's 404 for a run id that is not in the database."""
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"run {run_id} not found")


def require_run(db: sqlite_utils.Database, run_id: int) -> dict[str, Any]:
    """The run ``run_id`` (:func:`server.crud.get_run`), or the API's 404."""
    from_db = crud.get_run(db, run_id)
    if from_db is None:
        raise run_not_found(run_id)
    return from_db
