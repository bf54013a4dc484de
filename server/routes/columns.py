"""Column metadata (name, unit, label, joint, side): the one table every view uses; and
the arm presets (their joints with limits and geometry) the console draws from."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status

from encbilat.plant.arm import ArmParams
from encbilat.plant.presets import ARMS
from encbilat.record import column_meta, node_columns, trial_record_columns
from server import crud
from server.deps import DbDep, ViewerDep
from server.schemas import DbId

router = APIRouter(tags=["columns"])

def arm_summary(arm: ArmParams) -> dict[str, Any]:
    """What the console needs of an arm: its joints in order with their range (rad),
    rest angle, rated current, f̂ form and kinematics, and the tool tip (m)."""
    joints = []
    for j, kin in zip(arm.joints, arm.kinematics):
        p = j.physics
        joints.append({
            "name": j.name, "theta_min": p.theta_min, "theta_max": p.theta_max,
            "theta0": p.theta0, "current_max": p.current_max,
            "f_form": None if j.f_hat is None else j.f_hat.form,
            "kinematics": kin.to_dict(),
        })
    return {"name": arm.name, "joints": joints, "tool": list(arm.tool)}


@router.get("/arms")
def arms(_: ViewerDep) -> dict[str, Any]:
    """The arm presets a run may name (``arm``), each with its joints and limits."""
    return {"arms": [arm_summary(a) for a in ARMS.values()]}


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
