"""Keys: per node group/epoch/fingerprint (never a secret), rotation, schedule, audit."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query

from server import crud
from server.deps import CtxDep, DbDep, OperatorDep, ViewerDep
from server.schemas import MAX_DB_ID, RotateBody, ScheduleBody

router = APIRouter(prefix="/keys", tags=["keys"])


@router.get("")
def key_status(ctx: CtxDep, db: DbDep, _: ViewerDep) -> dict[str, Any]:
    """The active real-time run's keys per node, or none when no run is active.

    Keys belong to a run and are retired when it ends, so nothing of a past run shows.
    """
    active = ctx.supervisor.status()["active_realtime"]
    nodes: list[dict[str, Any]] = []
    if active is not None:
        live = {k["node"]: dict(k) for k in ctx.supervisor.realtime.key_status()}
        for row in crud.list_keys(db, current_only=True, run_id=active):
            live.setdefault(row["node"], row)  # reported before the live view had it
        nodes = [{**v, "run_id": active} for _, v in sorted(live.items())]
    return {"active_run": active, "nodes": nodes,
            "rotation_interval_s": ctx.supervisor.key_rotation_interval_s}


@router.get("/history")
def key_history(db: DbDep, _: ViewerDep,
                run_id: Annotated[int | None, Query(ge=1, le=MAX_DB_ID)] = None
                ) -> list[dict[str, Any]]:
    """Every recorded key epoch (newest first); ``?run_id=`` for one run's keys."""
    return crud.list_keys(db, run_id=run_id)


@router.get("/rotations")
def rotations(db: DbDep, _: ViewerDep,
              run_id: Annotated[int | None, Query(ge=1, le=MAX_DB_ID)] = None
              ) -> list[dict[str, Any]]:
    """Audit of past rotations and schedule changes (``?run_id=``: one run's rotations)."""
    rows = crud.list_audit(db, action_prefix="keys.")
    if run_id is not None:
        rows = [r for r in rows if (r.get("detail") or {}).get("run_id") == run_id]
    return rows


@router.post("/rotate")
def rotate(body: RotateBody, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Rotate the active real-time trial's keys now (409 if none is active)."""
    rid = ctx.supervisor.status()["active_realtime"]
    infos = ctx.supervisor.rotate_keys(body.node, actor=who.actor)
    ctx.storage.write(lambda db: crud.audit(db, actor=who.actor, action="keys.rotate",
                                            target=body.node,
                                            detail={"run_id": rid, "new": infos}))
    return {"node": body.node, "run_id": rid, "keys": infos}


@router.put("/schedule")
def schedule(body: ScheduleBody, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Set (or clear with ``null``) periodic rotation of the active real-time trial."""
    ctx.supervisor.key_rotation_interval_s = body.interval_s
    ctx.storage.write(lambda db: (crud.set_state(db, "key_rotation_interval_s", body.interval_s),
                                  crud.audit(db, actor=who.actor, action="keys.schedule",
                                             detail={"interval_s": body.interval_s})))
    return {"rotation_interval_s": body.interval_s}
