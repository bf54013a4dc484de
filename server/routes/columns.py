"""Column metadata (name, unit, label, joint, side): the one table every view uses."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status

from encbilat.plant.presets import ARMS
from encbilat.record import column_meta, node_columns, trial_record_columns
from server import crud
from server.deps import DbDep, ViewerDep
from server.schemas import DbId

router = APIRouter(tags=["columns"])

@router.get("/columns")
def columns(
    _: ViewerDep,
    names: Annotated[str | None, Query(max_length=4000,
                                       description="comma-separated column names")] = None,
    record: Annotated[str, Query(pattern="^(trial|node)$")] = "trial",
    arm: Annotated[str, Query(max_length=64, description="arm preset (its joints)")] = "seed",
) -> dict[str, Any]:
    """Metadata of the trial (or node) record columns of an arm preset's joints, or of
    the given ``names``."""
    if arm not in ARMS:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"arm: expected one of {list(ARMS)}, got {arm!r}")
    joints = ARMS[arm].names
    if names is not None:
        wanted = [n.strip() for n in names.split(",") if n.strip()]
        bad = [n for n in wanted if len(n) > 64 or not n.replace("_", "").isalnum()]
        if bad:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                                detail=f"names: not column names: {bad[:5]}")
    elif record == "node":
        wanted = list(node_columns(joints))
    else:
        wanted = list(trial_record_columns(joints))
    return {"columns": column_meta(wanted)}


@router.get("/runs/{run_id}/columns")
def run_columns(run_id: DbId, db: DbDep, _: ViewerDep) -> dict[str, Any]:
    """Metadata of the columns stored for one run (in their stored order)."""
    run = crud.get_run(db, run_id)
    if run is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"run {run_id} not found")
    return {"run_id": run_id, "columns": column_meta(list(run["sample_columns"] or []))}
