"""Runs: create (validated), list/filter/page, get, stop, tags & notes, delete (admin)."""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, status

from server import crud
from server.deps import AdminDep, CtxDep, DbDep, OperatorDep, ViewerDep
from server.realtime import RealtimeUnavailable
from server.schemas import MAX_DB_ID, DbId, RunCreate, RunPatch

router = APIRouter(prefix="/runs", tags=["runs"])

Status = Literal["queued", "running", "completed", "stopped", "failed", "aborted",
                 "cancelled"]


def _not_found(run_id: int) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"run {run_id} not found")


def _unprocessable(msg: str) -> HTTPException:
    return HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, detail=msg)


def _check_realtime_request(request: dict[str, Any], s: Any) -> None:
    """Real-time defaults and limits that apply before the scenario is resolved."""
    if not s.realtime_enabled:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=(
            "real-time trials are disabled on this server (setting realtime_enabled); "
            "use kind='batch'"))
    request.setdefault("period_s", s.realtime_default_period_s)
    period = float(request["period_s"])
    if period < s.realtime_min_period_s:
        raise _unprocessable(
            f"period_s={period} is too short for a real-time trial: expected at least "
            f"{s.realtime_min_period_s} s (setting realtime_min_period_s); the nodes run "
            "one control step per period on this machine's clock")
    duration = request.get("duration_s")
    if duration is not None and duration > s.realtime_max_duration_s:
        raise _unprocessable(
            f"duration_s={duration} is too long for a real-time trial: expected at most "
            f"{s.realtime_max_duration_s} s (setting realtime_max_duration_s)")


def _scenario_duration(config: dict[str, Any]) -> float | None:
    """The scenario's own duration (the real-time default when none is given)."""
    try:
        from encbilat.trial import TrialConfig

        kwargs = {k: config[k] for k in ("scenario", "overrides") if k in config}
        sc = TrialConfig(**kwargs, mode="plain").resolved_scenario()
    except Exception:  # a backend may know scenarios encbilat.trial does not
        return None
    d = getattr(sc, "duration_s", None)
    return float(d) if isinstance(d, int | float) and d > 0 else None


def _complete_realtime_config(config: dict[str, Any], s: Any) -> None:
    """Fill the real-time duration (scenario default) and enforce its limit."""
    duration = config.get("duration_s") or _scenario_duration(config)
    if duration is None:
        raise _unprocessable(
            f"scenario {config.get('scenario')!r} has no duration: pass duration_s "
            f"(at most {s.realtime_max_duration_s} s) for a real-time trial")
    if duration > s.realtime_max_duration_s:
        raise _unprocessable(
            f"the scenario's duration {duration} s exceeds the real-time limit "
            f"{s.realtime_max_duration_s} s (setting realtime_max_duration_s); pass a "
            "shorter duration_s")
    config["duration_s"] = float(duration)
    period = float(config.get("period_s") or s.realtime_default_period_s)
    if period < s.realtime_min_period_s:
        raise _unprocessable(f"period_s={period} is shorter than the real-time minimum "
                             f"{s.realtime_min_period_s} s")
    config["period_s"] = period


@router.post("", status_code=status.HTTP_201_CREATED)
def create_run(body: RunCreate, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Start a trial (batch: queued for a worker; realtime: the node processes)."""
    s = ctx.settings
    if body.duration_s is not None and body.duration_s > s.max_duration_s:
        raise _unprocessable(f"duration_s={body.duration_s} is too long: expected at most "
                             f"{s.max_duration_s} s (setting max_duration_s)")
    with ctx.storage.reader() as db:
        if body.model_id is not None:
            model = crud.get_model(db, body.model_id)
            if model is None:
                raise _unprocessable(f"model_id {body.model_id} does not exist; "
                                     "see GET /api/v1/models")
        else:
            model = crud.get_default_model(db)
    request = body.model_dump(exclude={"tags", "notes", "kind", "model_id"})
    request = {k: v for k, v in request.items() if v is not None}
    if body.kind == "realtime":
        _check_realtime_request(request, s)
    if model is not None:
        request["plant_model"] = {"id": model["id"], "coefficients": model["coefficients"]}
    try:
        config = ctx.backend.validate(request)
    except (ValueError, TypeError) as exc:
        raise _unprocessable(f"invalid trial configuration: {exc}") from None
    if body.kind == "realtime":
        _complete_realtime_config(config, s)
    duration = config.get("duration_s")
    if isinstance(duration, int | float) and duration > s.max_duration_s:
        raise _unprocessable(f"the scenario's duration {duration} s exceeds the limit "
                             f"{s.max_duration_s} s (setting max_duration_s); pass duration_s")
    ctx.supervisor.check_can_start(body.kind)

    def tx(db: Any) -> int:
        rid = crud.create_run(
            db, kind=body.kind, scenario=body.scenario, mode=config.get("mode", body.mode),
            group=config.get("group", body.group),
            period_s=float(config.get("period_s") or 0.0),
            duration_s=float(config.get("duration_s") or 0.0), config=config,
            operator=who.actor, tags=body.tags, notes=body.notes)
        crud.audit(db, actor=who.actor, action="run.create", target=str(rid),
                   detail={"scenario": body.scenario, "kind": body.kind})
        return rid

    run_id = ctx.storage.write(tx)
    try:
        ctx.supervisor.submit(run_id, config, kind=body.kind)
    except RealtimeUnavailable:  # 409: nothing may stay stored
        ctx.storage.write(lambda db: crud.delete_run(db, run_id))
        raise
    except (ValueError, TypeError) as exc:  # e.g. a node config the backend refused
        ctx.storage.write(lambda db: crud.delete_run(db, run_id))
        raise _unprocessable(f"invalid trial configuration: {exc}") from None
    except Exception:
        ctx.storage.write(lambda db: crud.delete_run(db, run_id))
        raise
    with ctx.storage.reader() as db:
        return crud.get_run(db, run_id) or {"id": run_id}


@router.get("")
def list_runs(
    db: DbDep,
    _: ViewerDep,
    scenario: Annotated[str | None, Query(max_length=64)] = None,
    mode: Literal["plain", "encrypted"] | None = None,
    group: Annotated[str | None, Query(max_length=32)] = None,
    status_: Annotated[Status | None, Query(alias="status")] = None,
    tag: Annotated[str | None, Query(max_length=64)] = None,
    since: datetime | None = None,
    until: datetime | None = None,
    q: Annotated[str | None, Query(max_length=200, description="text in notes")] = None,
    kind: Literal["batch", "realtime"] | None = None,
    outcome: Annotated[Outcome | None, Query(
        description="the run's outcome (its status while it has none)")] = None,
    sort: Annotated[str | None, Query(max_length=120, description=(
        "sort key, '-' for descending: a column (id, created, started, ended, status, "
        "outcome, kind, scenario, mode, group, period_s, duration_s, operator, progress, "
        "n_samples) or metrics.<path>, e.g. -metrics.tracking_error_max_deg.yaw "
        "(an object sorts by its largest value); missing values sort last"))] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_DB_ID)] = 0,
) -> dict[str, Any]:
    """Runs filtered, sorted over every page (newest first by default), and paged."""
    order_sql, order_params = _sort_clause(db, sort)
    extra: list[tuple[str, Any]] = []
    if kind is not None:
        extra.append(("kind = ?", kind))
    if outcome is not None:
        extra.append((f"{_outcome_expr(db)} = ?", outcome))
    items, total = crud.list_runs(
        db, scenario=scenario, mode=mode, group=group, status=status_, tag=tag,
        since=since.isoformat() if since else None, until=until.isoformat() if until else None,
        text=q, limit=limit, offset=offset, order_sql=order_sql, order_params=order_params,
        extra_where=extra)
    return {"items": items, "total": total, "limit": limit, "offset": offset,
            "sort": sort or "-id"}


Outcome = Literal["completed", "completed_with_faults", "estopped", "degraded", "stopped",
                  "failed", "aborted", "queued", "running", "cancelled"]
# API sort key -> runs table column (validated keys only ever reach the SQL)
_SORT_COLUMNS = {"id": "id", "created": "created", "started": "started", "ended": "ended",
                 "status": "status", "kind": "kind", "scenario": "scenario", "mode": "mode",
                 "group": "key_group", "period_s": "period_s", "duration_s": "duration_s",
                 "operator": "operator", "progress": "progress", "n_samples": "n_samples"}
_METRIC_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}(\.[A-Za-z_][A-Za-z0-9_]{0,63}){0,5}$")


def _outcome_expr(db: Any) -> str:
    """``outcome`` falling back to ``status`` (the column comes with issue 10's migration)."""
    return "coalesce(outcome, status)" if "outcome" in db["runs"].columns_dict else "status"


def _sort_clause(db: Any, sort: str | None) -> tuple[str, list[Any]]:
    """ORDER BY SQL for a validated ``sort`` key (422 naming the key otherwise)."""
    if not sort:
        return "id DESC", []
    key = sort[1:] if sort[0] in "+-" else sort
    direction = "DESC" if sort[0] == "-" else "ASC"
    if key in _SORT_COLUMNS or key == "outcome":
        expr = _outcome_expr(db) if key == "outcome" else _SORT_COLUMNS[key]
        return f"({expr} IS NULL), {expr} {direction}, id DESC", []
    if key.startswith("metrics.") and _METRIC_PATH.match(key[len("metrics."):]):
        path = "$." + key[len("metrics."):]
        known = db.execute(
            "SELECT 1 FROM runs WHERE json_valid(metrics) AND json_type(metrics, ?) IS NOT NULL "
            "LIMIT 1", [path]).fetchone()
        if known is None:
            raise _unprocessable(
                f"sort: no run has the metric {key[len('metrics.'):]!r}; sort by a column "
                f"({', '.join(sorted([*_SORT_COLUMNS, 'outcome']))}) or an existing "
                "metrics.<path>")
        # a scalar sorts by itself, an object (yaw/pitch) by its largest number
        expr = ("(SELECT max(value) FROM json_each(runs.metrics, ?) "
                "WHERE type IN ('integer', 'real'))")
        return f"({expr} IS NULL), {expr} {direction}, id DESC", [path, path]
    raise _unprocessable(
        f"sort: unknown key {key!r}; expected a column "
        f"({', '.join(sorted([*_SORT_COLUMNS, 'outcome']))}) or metrics.<path>, "
        "with '-' for descending")


@router.get("/{run_id}")
def get_run(run_id: DbId, db: DbDep, ctx: CtxDep, _: ViewerDep) -> dict[str, Any]:
    """One run: config, metrics, status, events."""
    run = crud.get_run(db, run_id)
    if run is None:
        raise _not_found(run_id)
    run["events"] = crud.list_events(db, run_id)
    for a in ctx.supervisor.status()["active_batch"]:
        if a["run_id"] == run_id:
            run["progress"] = a["progress"]
    return run


@router.post("/{run_id}/stop")
def stop_run(run_id: DbId, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Stop a queued or running trial; its record so far is stored."""
    with ctx.storage.reader() as db:
        if crud.get_run(db, run_id) is None:
            raise _not_found(run_id)
    result = ctx.supervisor.stop_run(run_id, actor=who.actor)
    ctx.storage.submit(lambda db: crud.audit(db, actor=who.actor, action="run.stop",
                                             target=str(run_id), detail={"result": result}))
    return {"id": run_id, "result": result}


@router.patch("/{run_id}")
def patch_run(run_id: DbId, body: RunPatch, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Set tags (replace, add, remove) and notes."""
    def tx(db: Any) -> dict[str, Any] | None:
        run = crud.get_run(db, run_id)
        if run is None:
            return None
        tags = set(body.tags if body.tags is not None else run["tags"])
        tags |= set(body.add_tags)
        tags -= set(body.remove_tags)
        if len(tags) > 32:
            raise ValueError(f"a run has at most 32 tags; this would give {len(tags)}")
        upd: dict[str, Any] = {"tags": sorted(tags)}
        if body.notes is not None:
            upd["notes"] = body.notes
        crud.update_run(db, run_id, **upd)
        crud.audit(db, actor=who.actor, action="run.annotate", target=str(run_id),
                   detail={"tags": sorted(tags), "notes_changed": body.notes is not None})
        return crud.get_run(db, run_id)

    try:
        run = ctx.storage.write(tx)
    except ValueError as exc:
        raise _unprocessable(str(exc)) from None
    if run is None:
        raise _not_found(run_id)
    return run


@router.delete("/{run_id}")
def delete_run(run_id: DbId, ctx: CtxDep, who: AdminDep) -> dict[str, Any]:
    """Delete a finished run with its samples and events (admin)."""
    st = ctx.supervisor.status()
    if run_id in st["queued_runs"] or run_id == st["active_realtime"] or any(
            a["run_id"] == run_id for a in st["active_batch"]):
        raise HTTPException(status.HTTP_409_CONFLICT,
                            detail=f"run {run_id} is queued or running; stop it first")

    def tx(db: Any) -> bool:
        ok = crud.delete_run(db, run_id)
        if ok:
            crud.audit(db, actor=who.actor, action="run.delete", target=str(run_id))
        return ok

    if not ctx.storage.write(tx):
        raise _not_found(run_id)
    return {"id": run_id, "deleted": True}
