"""Console login/logout with a session cookie (HttpOnly, SameSite=Strict) + CSRF."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status

from server import auth, crud
from server.auth import SESSION_COOKIE, Principal
from server.deps import CtxDep, get_principal
from server.schemas import LoginBody

router = APIRouter(prefix="/auth", tags=["auth"])


@router.post("/login")
def login(body: LoginBody, request: Request, response: Response, ctx: CtxDep) -> dict[str, Any]:
    """Exchange an API token for a session cookie; returns the CSRF token."""
    # The real peer (a header is trusted only from forwarded_allow_ips proxies, by
    # uvicorn), keyed per local user on loopback: see auth.login_source.
    client = request.client.host if request.client else "unknown"
    source = auth.login_source(request)
    wait = ctx.limiter.retry_after(source)
    if wait > 0:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            detail=f"too many failed logins; try again in {wait:.0f} s",
                            headers={"Retry-After": str(int(wait) + 1)})
    with ctx.storage.reader() as db:
        principal = auth.verify_token(db, body.token)
    if principal is None:
        ctx.limiter.failure(source)
        ctx.storage.submit(lambda db: crud.audit(db, actor="anonymous", action="auth.fail",
                                                 detail={"client": client, "source": source}),
                           urgent=False)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, detail="invalid or revoked token")
    ctx.limiter.success(source)
    ttl = ctx.settings.session_ttl_s
    secret = ctx.storage.write(lambda db: auth.create_session(
        db, token_id=principal.token_id, ttl_s=ttl))
    ctx.storage.submit(lambda db: crud.audit(db, actor=principal.actor, action="auth.login",
                                             detail={"client": client, "source": source}),
                                             urgent=False)
    response.set_cookie(SESSION_COOKIE, secret, max_age=int(ttl), httponly=True,
                        samesite="strict", secure=ctx.settings.cookie_secure, path="/")
    return {"name": principal.name, "role": principal.role,
            "csrf_token": auth.csrf_for(secret)}


@router.post("/logout")
def logout(request: Request, response: Response, ctx: CtxDep,
           principal: Annotated[Principal, Depends(get_principal)]) -> dict[str, Any]:
    """End the console session (the cookie is cleared)."""
    if principal.session_secret:
        secret = principal.session_secret
        ctx.storage.write(lambda db: auth.delete_session(db, secret))
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return {"logged_out": True}


@router.get("/me")
def me(principal: Annotated[Principal, Depends(get_principal)]) -> dict[str, Any]:
    """Who am I; for a cookie session also the CSRF token for mutating requests."""
    out: dict[str, Any] = {"token_id": principal.token_id, "name": principal.name,
                           "role": principal.role, "via": principal.via}
    if principal.session_secret:
        out["csrf_token"] = auth.csrf_for(principal.session_secret)
    return out
