"""API tokens (admin): create (shown once), list (never hashes), revoke."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, status

from server import auth, crud
from server.deps import AdminDep, CtxDep, DbDep
from server.schemas import DbId, TokenCreate

router = APIRouter(prefix="/tokens", tags=["tokens"])


@router.get("")
def list_tokens(db: DbDep, _: AdminDep) -> list[dict[str, Any]]:
    """Every token's id, name, role, creation and revocation time."""
    return auth.list_tokens(db)


@router.post("", status_code=status.HTTP_201_CREATED)
def create_token(body: TokenCreate, ctx: CtxDep, who: AdminDep) -> dict[str, Any]:
    """Create a token; the response is the only time the token is shown."""
    def tx(db: Any) -> tuple[int, str]:
        tid, tok = auth.create_token(db, role=body.role, name=body.name, created_by=who.actor)
        crud.audit(db, actor=who.actor, action="token.create", target=str(tid),
                   detail={"role": body.role, "name": body.name})
        return tid, tok

    tid, token = ctx.storage.write(tx)
    return {"id": tid, "name": body.name, "role": body.role, "token": token}


@router.delete("/{token_id}")
def revoke_token(token_id: DbId, ctx: CtxDep, who: AdminDep) -> dict[str, Any]:
    """Revoke a token (and end its console sessions)."""
    def tx(db: Any) -> bool:
        ok = auth.revoke_token(db, token_id)
        if ok:
            crud.audit(db, actor=who.actor, action="token.revoke", target=str(token_id))
        return ok

    if not ctx.storage.write(tx):
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"no live token with id {token_id} (unknown or revoked)")
    return {"id": token_id, "revoked": True}
