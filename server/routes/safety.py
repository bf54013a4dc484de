"""Safety: e-stop (any state, any operator), resume after safe hold / e-stop."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server import crud
from server.deps import CtxDep, OperatorDep, ViewerDep

router = APIRouter(prefix="/safety", tags=["safety"])


@router.get("")
def safety_state(ctx: CtxDep, _: ViewerDep) -> dict[str, Any]:
    """The safety state: normal, estop or safe_hold."""
    return {"safety": ctx.supervisor.status()["safety"]}


@router.post("/estop")
def estop(ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Emergency stop: every trial stops now; new trials wait for resume."""
    out = ctx.supervisor.estop(actor=who.actor)
    ctx.storage.write(lambda db: crud.audit(db, actor=who.actor, action="safety.estop",
                                            detail=out))
    return out


@router.post("/resume")
def resume(ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Leave e-stop / safe hold (409 if the state is already normal)."""
    out = ctx.supervisor.resume(actor=who.actor)
    ctx.storage.write(lambda db: crud.audit(db, actor=who.actor, action="safety.resume"))
    return out
