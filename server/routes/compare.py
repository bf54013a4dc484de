"""Compare the metrics of 2-4 runs side by side."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status

from server.deps import DbDep, ViewerDep, require_run
from server.schemas import MAX_DB_ID
from server.sweeps import flatten_metrics

router = APIRouter(tags=["compare"])


@router.get("/compare")
def compare(db: DbDep, _: ViewerDep,
            ids: Annotated[str, Query(max_length=100, description="e.g. 3,5,8",
                                      examples=["1,2"])]) -> dict[str, Any]:
    """Config and metrics of 2-4 runs; ``metrics`` maps each scalar metric (nested keys
    joined with ``.``, as a sweep's table has them) to one value per run."""
    try:
        run_ids = [int(x) for x in ids.split(",") if x.strip()]
    except ValueError:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"ids must be comma-separated run ids; got {ids!r}") from None
    if any(not 0 <= r <= MAX_DB_ID for r in run_ids):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"run ids must be within 0..{MAX_DB_ID}; got {ids!r}")
    if not 2 <= len(run_ids) <= 4 or len(set(run_ids)) != len(run_ids):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"compare needs 2 to 4 distinct run ids; got {run_ids}")
    runs = [require_run(db, rid) for rid in run_ids]
    flat = [flatten_metrics(r["metrics"]) for r in runs]
    keys = sorted(set().union(*flat))
    return {
        "runs": [{k: r[k] for k in ("id", "scenario", "kind", "mode", "group", "period_s",
                                    "duration_s", "status", "outcome", "fault_summary", "tags",
                                    "created")} for r in runs],
        "metrics": {k: [f.get(k) for f in flat] for k in keys},
    }
