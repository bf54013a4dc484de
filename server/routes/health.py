"""Health (public) and status (viewer)."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter

import migrations
from encbilat import __version__
from server.deps import AppContext, CtxDep, ViewerDep

router = APIRouter(tags=["health"])


@router.get("/health")
def health(ctx: CtxDep) -> dict[str, Any]:
    """Liveness, version, uptime, queue length (no token needed)."""
    st = ctx.supervisor.status()
    return {"status": "ok", "version": __version__,
            "uptime_s": round(time.monotonic() - ctx.started_monotonic, 3),
            "queue_length": st["queue_length"],
            "active_trial": bool(st["active_batch"]) or st["active_realtime"] is not None,
            # None while writes go through; else why they fail (writes are retried)
            "storage_error": ctx.storage.error}


@router.get("/status")
def server_status(ctx: CtxDep, _: ViewerDep) -> dict[str, Any]:
    """Version, uptime, active trials, queue, safety state, database path and size."""

    st = ctx.supervisor.status()
    return {"version": __version__,
            "uptime_s": round(time.monotonic() - ctx.started_monotonic, 3),
            **st,
            "database": {"path": str(ctx.settings.db_path.resolve()),
                         "size_bytes": ctx.storage.size_bytes(),
                         "schema_version": schema_version(ctx)}}


@router.get("/scenarios")
def scenarios(ctx: CtxDep, _: ViewerDep) -> list[dict[str, Any]]:
    """The trial scenarios this server can run."""
    return ctx.backend.scenarios()


def schema_version(ctx: AppContext) -> str | None:
    """The database's schema version (last applied migration)."""
    with ctx.storage.reader() as db:
        return migrations.schema_version(db)
