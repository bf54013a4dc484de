"""Preflight of a real-time config: the estimated per-period crypto cost on this machine."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool

from server.deps import CtxDep, ViewerDep
from server.preflight import estimate

router = APIRouter(tags=["runs"])

Group = Annotated[str, Query(pattern=r"^(ffdhe(2048|3072|4096)|safe-\d{2,3})$")]


@router.get("/preflight")
async def preflight(ctx: CtxDep, _: ViewerDep,
                    mode: Literal["plain", "encrypted"] = "encrypted",
                    group: Group = "ffdhe2048",
                    period_s: Annotated[float | None, Query(ge=0.0005, le=0.5)] = None,
                    refresh: bool = False) -> dict[str, Any]:
    """Would a real-time trial with this mode/group/period keep its period here?

    The first call for a group times the real per-period crypto code for a few periods
    (up to a few seconds for ffdhe4096); later calls answer from the cache.
    """
    s = ctx.settings
    period = period_s if period_s is not None else s.realtime_default_period_s
    return await run_in_threadpool(
        estimate, mode=mode, group=group if mode == "encrypted" else None, period_s=period,
        budget=s.preflight_budget, refresh=refresh)
