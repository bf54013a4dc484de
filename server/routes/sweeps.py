"""Sweeps: one batch run per grid point; progress, per-point outcome, the metrics table.

Every point is validated like ``POST /runs`` before anything is stored; a bad grid or
a bad point gets a 422 whose ``loc`` names the field (``["body", "grid", "period_s"]``).
Operators create and cancel; viewers read.
"""

from __future__ import annotations

import contextlib
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, status
from fastapi.exceptions import RequestValidationError
from pydantic import Field, ValidationError

from server import crud
from server import sweeps as sw
from server.deps import CtxDep, DbDep, OperatorDep, ViewerDep
from server.routes.runs import _attach_trajectory, _check_times
from server.schemas import MAX_DB_ID, DbId, OverrideValue, RunCreate, Tag, _Body
from server.storage import utcnow
from server.supervisor import Conflict

router = APIRouter(prefix="/sweeps", tags=["sweeps"])


class SweepCreate(_Body):
    """A sweep: a base trial and a grid of values per field."""

    base: dict[Annotated[str, Field(min_length=1, max_length=32)], Any] = Field(
        max_length=32, description="a run request (POST /runs fields; kind must be batch)",
        examples=[{"scenario": "free-motion", "mode": "encrypted", "duration_s": 2}])
    grid: dict[Annotated[str, Field(min_length=1, max_length=80)],
               list[OverrideValue]] = Field(
        max_length=16, description="field -> list of values; fields are run-request "
        "fields or 'overrides.<scenario field>'",
        examples=[{"group": ["safe-128", "ffdhe2048"], "period_s": [0.005, 0.02]}])
    combine: Literal["product", "zip"] = Field(
        "product", description="product: every combination; zip: i-th values together")
    name: str = Field("", max_length=100)
    tags: list[Tag] = Field(default_factory=list, max_length=16)
    notes: str = Field("", max_length=10_000)


def _invalid(loc: tuple[Any, ...], msg: str) -> RequestValidationError:
    return RequestValidationError([{"loc": ("body", *loc), "msg": msg, "type": "value_error"}])


def _grid_name(loc0: Any, point: dict[str, Any]) -> str | None:
    """The grid field a RunCreate error location refers to, if the grid set it."""
    if loc0 in point:
        return str(loc0)
    return None


def _validate_points(body: SweepCreate, ctx: Any) -> tuple[
        list[dict[str, Any]], list[dict[str, Any]], RunCreate]:
    """``(points, configs, first point's request)``: every point checked like POST /runs;
    raises 422s."""
    s = ctx.settings
    if "kind" in body.base and body.base["kind"] != "batch":
        raise _invalid(("base", "kind"), "sweeps run batch trials only (kind='batch'); "
                       "there is one pair of arms for real-time trials")
    for name in body.grid:
        if name in ("tags", "notes", "kind"):
            raise _invalid(("grid", name), f"grid field {name!r} cannot vary; expected one "
                           f"of {list(sw.GRID_FIELDS)} or 'overrides.<scenario field>'")
    try:
        n = sw.count_points(body.grid, body.combine)
    except sw.GridError as exc:
        raise _invalid(exc.loc, str(exc)) from None
    if n > s.max_sweep_points:
        raise _invalid(("grid",), f"the grid has {n} points; at most {s.max_sweep_points} "
                       "are allowed (setting max_sweep_points): use fewer values or split "
                       "the sweep")
    points = sw.expand_grid(body.grid, body.combine)
    with ctx.storage.reader() as db:
        default_model = crud.get_default_model(db)
        models: dict[int, dict[str, Any] | None] = {}
        configs = []
        first: RunCreate | None = None
        for i, point in enumerate(points):
            raw = sw.apply_point(body.base, point)
            raw.pop("kind", None)
            try:
                run = RunCreate.model_validate(raw)
            except ValidationError as exc:
                errors = []
                for e in exc.errors():
                    loc = tuple(e.get("loc", ()))
                    field = _grid_name(loc[0], point) if loc else None
                    if field is None and loc and loc[0] == "overrides" and len(loc) > 1:
                        field = _grid_name(f"overrides.{loc[1]}", point)
                    where = ("grid", field) if field else ("base", *loc)
                    errors.append({"loc": ("body", *where), "type": e.get("type", ""),
                                   "msg": f"point {i} {point}: {e.get('msg', '')}"})
                raise RequestValidationError(errors) from None
            first = first or run
            _point_times(run.duration_s, run.overrides, run.scenario, point, i, s)
            if run.model_id is not None:
                if run.model_id not in models:
                    models[run.model_id] = crud.get_model(db, run.model_id)
                model = models[run.model_id]
                if model is None:
                    where = ("grid", "model_id") if "model_id" in point else (
                        "base", "model_id")
                    raise _invalid(where, f"point {i}: model_id {run.model_id} does not "
                                   "exist; see GET /api/v1/models")
            else:
                model = default_model
            request = run.model_dump(exclude={"tags", "notes", "kind", "model_id", "force",
                                              "trajectory_id", "trajectory_file"})
            request = {k: v for k, v in request.items() if v is not None}
            try:
                _attach_trajectory(request, run, ctx)
            except HTTPException as exc:
                raise _invalid(("base",), f"point {i} {point}: {exc.detail}") from None
            if model is not None:
                request["plant_model"] = {"id": model["id"],
                                          "coefficients": model["coefficients"]}
            try:
                config = ctx.backend.validate(request)
            except (ValueError, TypeError) as exc:
                raise _invalid(("grid", *point.keys()) if point else ("base",),
                               f"point {i} {point}: invalid trial configuration: {exc}"
                               ) from None
            # Again on what the backend normalized (it may have filled the duration in).
            effective = _point_times(config.get("duration_s"), config.get("overrides"),
                                     config.get("scenario", run.scenario), point, i, s)
            if effective is not None:
                config["duration_s"] = float(effective)
            configs.append(config)
    assert first is not None  # count_points refused an empty grid
    return points, configs, first


def _point_times(duration: Any, overrides: Any, scenario: Any, point: dict[str, Any],
                 i: int, s: Any) -> float | None:
    """POST /runs' one duration check for a sweep point, with the 422 naming the grid field."""
    try:
        return _check_times(duration, overrides, scenario, "batch", s)
    except HTTPException as exc:
        timed = [k for k in point
                 if k == "duration_s" or (k.startswith("overrides.") and k.endswith("_s"))]
        where = ("grid", timed[0]) if timed else ("base", "duration_s")
        raise _invalid(where, f"point {i} {point}: {exc.detail}") from None


def _live(ctx: Any) -> dict[int, float]:
    return {int(a["run_id"]): float(a["progress"])
            for a in ctx.supervisor.status()["active_batch"]}


@router.post("", status_code=status.HTTP_201_CREATED)
def create_sweep(body: SweepCreate, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Validate every point, then create and queue one batch run per point."""
    points, configs, first = _validate_points(body, ctx)
    ctx.supervisor.check_can_start("batch")
    base = dict(body.base)
    base_tags, base_notes = list(first.tags), first.notes  # validated (Tag, length)
    if len({*base_tags, *body.tags}) + 1 > 32:
        raise _invalid(("tags",), "a run has at most 32 tags: the base's and the sweep's "
                       "tags plus 'sweep:<id>' would give more")

    def tx(db: Any) -> tuple[int, list[int]]:
        sid = sw.create_sweep(db, name=body.name, operator=who.actor, base=base,
                              grid=body.grid, combine=body.combine, points=points,
                              tags=body.tags, notes=body.notes)
        tags = sorted({*base_tags, *body.tags, f"sweep:{sid}"})
        run_ids = []
        for i, config in enumerate(configs):
            rid = crud.create_run(
                db, kind="batch", scenario=str(config["scenario"]),
                mode=str(config.get("mode", "encrypted")),
                group=str(config.get("group", "ffdhe2048")),
                period_s=float(config.get("period_s") or 0.0),
                duration_s=float(config.get("duration_s") or 0.0), config=config,
                operator=who.actor, tags=tags, notes=base_notes)
            crud.update_run(db, rid, sweep_id=sid, sweep_index=i)
            run_ids.append(rid)
        crud.audit(db, actor=who.actor, action="sweep.create", target=str(sid),
                   detail={"points": len(points), "fields": list(body.grid),
                           "combine": body.combine, "runs": [run_ids[0], run_ids[-1]]})
        return sid, run_ids

    sweep_id, run_ids = ctx.storage.write(tx)
    for k, (rid, config) in enumerate(zip(run_ids, configs, strict=True)):
        try:
            ctx.supervisor.submit(rid, config, kind="batch")
        except Exception as exc:  # e-stop or shutdown raced us: never leave runs queued
            reason = f"sweep could not queue this point: {exc}"
            rest = run_ids[k:]
            ctx.storage.write(lambda db, rest=rest, reason=reason: [crud.update_run(
                db, r, status="cancelled", incomplete_reason=reason, ended=utcnow())
                for r in rest])
            ctx.storage.write(lambda db: sw.mark_cancelled(db, sweep_id, actor="server"))
            break
    with ctx.storage.reader() as db:
        return sw.sweep_view(db, sweep_id, _live(ctx)) or {"id": sweep_id}


@router.get("")
def list_sweeps(
    db: DbDep, ctx: CtxDep, _: ViewerDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_DB_ID)] = 0,
) -> dict[str, Any]:
    """Sweeps, newest first, with progress and outcome counts."""
    items, total = sw.list_sweeps(db, limit=limit, offset=offset, live=_live(ctx))
    return {"items": items, "total": total, "limit": limit, "offset": offset}


@router.get("/{sweep_id}")
def get_sweep(sweep_id: DbId, db: DbDep, ctx: CtxDep, _: ViewerDep) -> dict[str, Any]:
    """One sweep: progress, one row per point (run id, outcome, metrics), metric names."""
    view = sw.sweep_view(db, sweep_id, _live(ctx))
    if view is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"sweep {sweep_id} not found")
    return view


@router.delete("/{sweep_id}")
def cancel_sweep(
    sweep_id: DbId, ctx: CtxDep, who: OperatorDep,
    stop_running: Annotated[bool, Query(description="also stop the points running now "
                                        "(their records so far are kept)")] = False,
) -> dict[str, Any]:
    """Cancel the points not yet run (and, with ``stop_running``, stop running ones)."""
    with ctx.storage.reader() as db:
        if sw.get_sweep(db, sweep_id) is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND,
                                detail=f"sweep {sweep_id} not found")
        queued = sw.sweep_run_ids(db, sweep_id, ("queued",))
        running = sw.sweep_run_ids(db, sweep_id, ("running",))
    if not queued and not running:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=(
            f"sweep {sweep_id} has no queued or running points; nothing to cancel"))
    cancelled = ctx.supervisor.cancel_queued(queued, actor=who.actor)
    stopping: list[int] = []
    if stop_running:
        for rid in running:
            with contextlib.suppress(Conflict):  # it ended meanwhile
                if ctx.supervisor.stop_run(rid, actor=who.actor) == "stopping":
                    stopping.append(rid)
    ctx.storage.write(lambda db: sw.mark_cancelled(db, sweep_id, actor=who.actor))
    ctx.storage.submit(lambda db: crud.audit(
        db, actor=who.actor, action="sweep.cancel", target=str(sweep_id),
        detail={"cancelled": cancelled, "stopping": stopping}))
    still = [r for r in running if r not in stopping]
    return {"id": sweep_id, "cancelled_runs": cancelled, "stopping_runs": stopping,
            "running_runs": still}
