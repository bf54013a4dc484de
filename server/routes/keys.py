"""Keys: per node group/epoch/fingerprint (never a secret), rotation, schedule, audit."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server import crud
from server.deps import CtxDep, DbDep, OperatorDep, ViewerDep
from server.schemas import RotateBody, ScheduleBody

router = APIRouter(prefix="/keys", tags=["keys"])


@router.get("")
def key_status(ctx: CtxDep, db: DbDep, _: ViewerDep) -> dict[str, Any]:
    """Current public-key info per node (live from the nodes if a trial runs)."""
    active = ctx.supervisor.status()["active_realtime"]
    # While a real-time trial runs, only its nodes' keys count (empty until they report).
    nodes = ctx.supervisor.realtime.key_status() if active is not None else \
        crud.list_keys(db, current_only=True)
    return {"active_run": active, "nodes": nodes,
            "rotation_interval_s": ctx.supervisor.key_rotation_interval_s}


@router.get("/history")
def key_history(db: DbDep, _: ViewerDep) -> list[dict[str, Any]]:
    """Every recorded key epoch (newest first)."""
    return crud.list_keys(db)


@router.get("/rotations")
def rotations(db: DbDep, _: ViewerDep) -> list[dict[str, Any]]:
    """Audit of past rotations and schedule changes."""
    return crud.list_audit(db, action_prefix="keys.")


@router.post("/rotate")
def rotate(body: RotateBody, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Rotate the active real-time trial's keys now (409 if none is active)."""
    infos = ctx.supervisor.rotate_keys(body.node, actor=who.actor)
    ctx.storage.write(lambda db: crud.audit(db, actor=who.actor, action="keys.rotate",
                                            target=body.node, detail={"new": infos}))
    return {"node": body.node, "keys": infos}


@router.put("/schedule")
def schedule(body: ScheduleBody, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Set (or clear with ``null``) periodic rotation of the active real-time trial."""
    ctx.supervisor.key_rotation_interval_s = body.interval_s
    ctx.storage.write(lambda db: (crud.set_state(db, "key_rotation_interval_s", body.interval_s),
                                  crud.audit(db, actor=who.actor, action="keys.schedule",
                                             detail={"interval_s": body.interval_s})))
    return {"rotation_interval_s": body.interval_s}
