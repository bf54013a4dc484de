"""REST routers, one module per resource; all are mounted under ``/api/v1``."""

from __future__ import annotations

from fastapi import APIRouter

from server.routes import (
    columns,
    compare,
    health,
    keys,
    live,
    login,
    model_fit,
    models,
    preflight,
    replay,
    runs,
    safety,
    samples,
    sweeps,
    tokens,
    trajectories,
)

__all__ = ["ROUTERS"]

ROUTERS: list[APIRouter] = [
    health.router, login.router, tokens.router, runs.router, samples.router,
    compare.router, keys.router, models.router, safety.router, live.router,
    preflight.router,
    sweeps.router,
    trajectories.router,
    columns.router, model_fit.router,
    replay.router,
]
