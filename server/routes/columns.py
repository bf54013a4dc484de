"""Column metadata (name, unit, label, joint, side): the one table every view uses."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status

from encbilat.record import NODE_COLUMNS, TRIAL_COLUMNS, column_meta
from server import crud
from server.deps import DbDep, ViewerDep
from server.schemas import DbId

router = APIRouter(tags=["columns"])

# Columns of the lock-step and real-time trial records beyond TRIAL_COLUMNS.
_EXTRA = ("step", "omega_l_yaw", "omega_f_yaw", "omega_l_pitch", "omega_f_pitch",
          "i_cmd_l_yaw", "i_cmd_f_yaw", "i_cmd_l_pitch", "i_cmd_f_pitch",
          "tau_d_l_yaw", "tau_d_f_yaw", "tau_d_l_pitch", "tau_d_f_pitch",
          "f_hat_l_yaw", "f_hat_f_yaw", "f_hat_l_pitch", "f_hat_f_pitch",
          "sat_l_yaw", "sat_f_yaw", "sat_l_pitch", "sat_f_pitch",
          "deadline_miss_l", "deadline_miss_f", "stale_input_l", "stale_input_f",
          "jitter_ms_l", "jitter_ms_f", "key_epoch_l", "key_epoch_f",
          "target_l_yaw", "target_l_pitch", "push_nm", "contact", "sink_deg")


@router.get("/columns")
def columns(
    _: ViewerDep,
    names: Annotated[str | None, Query(max_length=4000,
                                       description="comma-separated column names")] = None,
    record: Annotated[str, Query(pattern="^(trial|node)$")] = "trial",
) -> dict[str, Any]:
    """Metadata of the trial (or node) record columns, or of the given ``names``."""
    if names is not None:
        wanted = [n.strip() for n in names.split(",") if n.strip()]
        bad = [n for n in wanted if len(n) > 64 or not n.replace("_", "").isalnum()]
        if bad:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                                detail=f"names: not column names: {bad[:5]}")
    elif record == "node":
        wanted = list(NODE_COLUMNS)
    else:
        wanted = list(TRIAL_COLUMNS) + [c for c in _EXTRA if c not in TRIAL_COLUMNS]
    return {"columns": column_meta(wanted)}


@router.get("/runs/{run_id}/columns")
def run_columns(run_id: DbId, db: DbDep, _: ViewerDep) -> dict[str, Any]:
    """Metadata of the columns stored for one run (in their stored order)."""
    run = crud.get_run(db, run_id)
    if run is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"run {run_id} not found")
    return {"run_id": run_id, "columns": column_meta(list(run["sample_columns"] or []))}
