"""Trajectory CSV uploads: runs name an upload (``trajectory_id``), never a server path.

``POST /trajectories?name=<label>`` with the CSV as the request body
(``Content-Type: text/csv``; at most ``max_upload_bytes``) stores a validated,
normalized copy (see :mod:`server.trajectories`); ``GET`` lists them and returns one
(metadata, or ``/csv`` for the text); ``DELETE`` removes one (runs keep their copy).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.responses import PlainTextResponse

from server import crud
from server.deps import CtxDep, DbDep, OperatorDep, ViewerDep
from server.schemas import DbId
from server.storage import utcnow
from server.trajectories import TrajectoryError, parse_trajectory_csv

router = APIRouter(prefix="/trajectories", tags=["trajectories"])

_META = "id, created, name, operator, sha256, n_rows, t_end_s"
_SELECT_ONE = ("SELECT id, created, name, operator, sha256, n_rows, t_end_s "
               "FROM trajectories WHERE id = ?")
_SELECT_ALL = ("SELECT id, created, name, operator, sha256, n_rows, t_end_s "
               "FROM trajectories ORDER BY id DESC")


@router.post("", status_code=status.HTTP_201_CREATED, openapi_extra={
    "requestBody": {"required": True, "content": {"text/csv": {"schema": {"type": "string"}}}}})
async def upload_trajectory(
    request: Request, ctx: CtxDep, who: OperatorDep,
    name: Annotated[str, Query(min_length=1, max_length=100,
                               pattern=r"^[A-Za-z0-9 _.:+()-]+$")] = "trajectory",
) -> dict[str, Any]:
    """Store a trajectory CSV (header ``t,theta[,push]``; θ in degrees, t in s)."""
    data = await request.body()
    s = ctx.settings
    try:
        text, info = parse_trajectory_csv(data, max_rows=s.max_trajectory_rows,
                                          max_t_s=s.max_duration_s)
    except TrajectoryError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, detail=str(exc)) from None

    def tx(db: Any) -> int:
        tid = int(db["trajectories"].insert({
            "created": utcnow(), "name": name, "operator": who.actor, "csv": text,
            **info}).last_pk)
        crud.audit(db, actor=who.actor, action="trajectory.upload", target=str(tid),
                   detail={"name": name, "n_rows": info["n_rows"], "sha256": info["sha256"]})
        return tid

    tid = ctx.storage.write(tx)
    return get_meta(ctx, tid)


def get_meta(ctx: Any, tid: int) -> dict[str, Any]:
    """One trajectory's metadata (no CSV text)."""
    with ctx.storage.reader() as db:
        row = db.execute(_SELECT_ONE, [tid]).fetchone()
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"trajectory {tid} not found")
    return dict(zip(_META.split(", "), row, strict=True))


@router.get("")
def list_trajectories(db: DbDep, _: ViewerDep) -> list[dict[str, Any]]:
    """Every uploaded trajectory's metadata, newest first."""
    cols = _META.split(", ")
    return [dict(zip(cols, r, strict=True))
            for r in db.execute(_SELECT_ALL)]


@router.get("/{trajectory_id}")
def get_trajectory(trajectory_id: DbId, ctx: CtxDep, _: ViewerDep) -> dict[str, Any]:
    """One trajectory's metadata."""
    return get_meta(ctx, trajectory_id)


@router.get("/{trajectory_id}/csv", response_class=PlainTextResponse)
def get_trajectory_csv(trajectory_id: DbId, db: DbDep, _: ViewerDep) -> PlainTextResponse:
    """The normalized CSV text."""
    row = db.execute("SELECT csv FROM trajectories WHERE id = ?", [trajectory_id]).fetchone()
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"trajectory {trajectory_id} not found")
    return PlainTextResponse(row[0], media_type="text/csv")


@router.delete("/{trajectory_id}")
def delete_trajectory(trajectory_id: DbId, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Delete an upload (runs that used it keep their own copy)."""
    def tx(db: Any) -> bool:
        cur = db.execute("DELETE FROM trajectories WHERE id = ?", [trajectory_id])
        if cur.rowcount:
            crud.audit(db, actor=who.actor, action="trajectory.delete",
                       target=str(trajectory_id))
        return bool(cur.rowcount)

    if not ctx.storage.write(tx):
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"trajectory {trajectory_id} not found")
    return {"deleted": trajectory_id}


def load_for_run(ctx: Any, trajectory_id: int) -> tuple[str, dict[str, Any]]:
    """The stored CSV text and its source record for a run (422 if unknown)."""
    with ctx.storage.reader() as db:
        row = db.execute("SELECT csv, sha256, name FROM trajectories WHERE id = ?",
                         [trajectory_id]).fetchone()
    if row is None:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"trajectory_id {trajectory_id} does not exist; "
                            "see GET /api/v1/trajectories")
    return row[0], {"upload": trajectory_id, "name": row[2], "sha256": row[1]}
