"""Runs: create (validated), list/filter/page, get, stop, tags & notes, delete (admin)."""

from __future__ import annotations

import json
import re
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, status

from encbilat.errors import ConfigError
from encbilat.trial import TrialConfig
from encbilat.trial.config import check_time_limits
from server import crud
from server.deps import (
    AdminDep,
    CtxDep,
    DbDep,
    OperatorDep,
    ViewerDep,
    require_run,
    run_not_found,
)
from server.preflight import estimate
from server.realtime import RealtimeUnavailable
from server.routes.trajectories import load_for_run
from server.schemas import MAX_DB_ID, DbId, RunCreate, RunPatch
from server.trajectories import TrajectoryError, parse_trajectory_csv, read_data_dir_file

router = APIRouter(prefix="/runs", tags=["runs"])

Status = Literal["queued", "running", "completed", "stopped", "failed", "aborted",
                 "cancelled"]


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

        kwargs = {k: config[k] for k in ("scenario", "overrides") if k in config}
        if config.get("trajectory_csv"):  # the file is written only by the backend
            kwargs["overrides"] = {**kwargs.get("overrides", {}), "csv_path": "<run copy>"}
        sc = TrialConfig(**kwargs, mode="plain").resolved_scenario()
    except Exception:  # a backend may know scenarios encbilat.trial does not
        return None
    d = float(sc.duration_s)
    return d if d > 0 else None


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


def _preflight(config: dict[str, Any], s: Any, *, force: bool) -> dict[str, Any]:
    """Refuse (422) a real-time config whose per-period crypto cannot keep the period."""

    mode = str(config.get("mode", "encrypted"))
    group = config.get("group") if mode == "encrypted" else None
    try:
        est = estimate(mode=mode, group=str(group) if group else None,
                       period_s=float(config["period_s"]), budget=s.preflight_budget,
                       arm=config.get("arm") or "seed")
    except (ValueError, KeyError, TypeError) as exc:  # ConfigError (bad arm) is a ValueError
        raise _unprocessable(f"preflight of group {group!r} failed: {exc}") from None
    if not est["feasible"] and not force:
        raise HTTPException(422, detail={
            "field": "period_s",
            "message": (
                f"period_s={config['period_s']} is too short for {mode} {group or ''}".rstrip()
                + f" on this machine: the per-period crypto takes about "
                f"{est['per_period_ms']:.2f} ms of the {est['period_ms']:.2f} ms period "
                f"(budget {est['budget']:.0%}); the shortest feasible period is "
                f"{est['shortest_feasible_period_s']} s. Pass force=true to start anyway "
                "(recorded on the run)."),
            "preflight": est})
    return est


def _duration_limit(kind: str, s: Any) -> tuple[float, str]:
    """The duration limit that applies to this kind of trial, and its setting's name."""
    if kind == "realtime" and s.realtime_max_duration_s <= s.max_duration_s:
        return float(s.realtime_max_duration_s), "setting realtime_max_duration_s"
    return float(s.max_duration_s), "setting max_duration_s"


def _check_times(duration: Any, overrides: Any, scenario: Any, kind: str, s: Any) -> float | None:
    """The one duration check (top-level and overrides alike, via the library's
    :func:`encbilat.trial.config.check_time_limits`); 422 naming the field."""

    limit, name = _duration_limit(kind, s)
    try:
        return check_time_limits(duration, overrides, max_duration_s=limit,
                                 scenario=scenario, limit_name=name)
    except ConfigError as exc:
        raise _unprocessable(str(exc)) from None


def _attach_trajectory(request: dict[str, Any], body: RunCreate, ctx: Any) -> None:
    """Put the run's trajectory CSV (an upload or a data_dir file) into its config.

    The config carries the normalized text itself (``trajectory_csv``); the backend and
    the nodes write a private copy and point the scenario's ``csv_path`` at it.
    """

    overrides = dict(request.get("overrides") or {})
    if body.trajectory_id is None and body.trajectory_file is None:
        if overrides.get("trajectory") == "csv":
            raise _unprocessable("overrides.trajectory: 'csv' needs trajectory_id (an upload, "
                                 "POST /api/v1/trajectories) or trajectory_file (data_dir)")
        return
    if body.trajectory_id is not None and body.trajectory_file is not None:
        raise _unprocessable("trajectory_id and trajectory_file: give one of them, not both")
    if overrides.get("trajectory", "csv") != "csv":
        raise _unprocessable(f"overrides.trajectory: {overrides['trajectory']!r} does not use "
                             "a trajectory CSV; drop it or drop trajectory_id/trajectory_file")
    s = ctx.settings
    if body.trajectory_id is not None:
        text, source = load_for_run(ctx, body.trajectory_id)
    else:
        try:
            raw = read_data_dir_file(s.data_dir, str(body.trajectory_file),
                                     max_bytes=s.max_upload_bytes)
            text, info = parse_trajectory_csv(raw, max_rows=s.max_trajectory_rows,
                                              max_t_s=s.max_duration_s)
        except TrajectoryError as exc:
            raise _unprocessable(str(exc)) from None
        source = {"data_dir": body.trajectory_file, "sha256": info["sha256"]}
    overrides["trajectory"] = "csv"
    request["overrides"] = overrides
    request["trajectory_csv"] = text
    request["trajectory_source"] = source


@router.post("", status_code=status.HTTP_201_CREATED)
def create_run(body: RunCreate, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Start a trial (batch: queued for a worker; realtime: the node processes)."""
    s = ctx.settings
    # Before anything else: no time in the request (top-level or override) may exceed
    # the limit, whatever the backend later makes of it.
    _check_times(body.duration_s, body.overrides, body.scenario, body.kind, s)
    with ctx.storage.reader() as db:
        if body.model_id is not None:
            model = crud.get_model(db, body.model_id)
            if model is None:
                raise _unprocessable(f"model_id {body.model_id} does not exist; "
                                     "see GET /api/v1/models")
        else:
            model = crud.get_default_model(db)
    request = body.model_dump(exclude={"tags", "notes", "kind", "model_id", "force",
                                       "trajectory_id", "trajectory_file"})
    request = {k: v for k, v in request.items() if v is not None}
    _attach_trajectory(request, body, ctx)
    if body.kind == "realtime":
        _check_realtime_request(request, s)
    # The default model is for lock-step runs: the real-time nodes compensate their own
    # f̂ (f_model), so a default that does not cover the run's arm must not refuse them.
    if model is not None and (body.kind != "realtime" or body.model_id is not None):
        request["plant_model"] = {"id": model["id"], "coefficients": model["coefficients"]}
    try:
        config = ctx.backend.validate(request)
    except (ValueError, TypeError) as exc:
        raise _unprocessable(f"invalid trial configuration: {exc}") from None
    est: dict[str, Any] | None = None
    if body.kind == "realtime":
        _complete_realtime_config(config, s)
        est = _preflight(config, s, force=body.force)
    # The verdict's threshold is recorded with the run (its outcome is judged by it).
    config["degraded_share"] = s.degraded_share
    # Again on what the backend normalized (it may have filled the duration in), and
    # store the duration the trial will really run, never 0.
    effective = _check_times(config.get("duration_s"), config.get("overrides"),
                             config.get("scenario", body.scenario), body.kind, s)
    if effective is None:
        effective = _scenario_duration(config)
    if effective is not None:
        limit, name = _duration_limit(body.kind, s)
        if effective > limit:
            raise _unprocessable(f"duration_s: the scenario's duration {effective} s exceeds "
                                 f"the limit {limit} s ({name}); pass duration_s")
        config["duration_s"] = float(effective)
    duration = config.get("duration_s")
    ctx.supervisor.check_can_start(body.kind)

    if not duration:
        duration = _scenario_duration(config)  # None: the run shows its real one at the end

    def tx(db: Any) -> int:
        rid = crud.create_run(
            db, kind=body.kind, scenario=body.scenario, mode=config.get("mode", body.mode),
            group=config.get("group", body.group),
            period_s=float(config.get("period_s") or 0.0),
            duration_s=float(duration) if duration else None, config=config,
            operator=who.actor, tags=body.tags, notes=body.notes)
        if est is not None:
            crud.update_run(db, rid, preflight=json.dumps(est),
                            forced=int(bool(body.force) and not est["feasible"]))
        crud.audit(db, actor=who.actor, action="run.create", target=str(rid),
                   detail={"scenario": body.scenario, "kind": body.kind,
                           **({"forced": True} if body.force and est and not est["feasible"]
                              else {})})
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


Outcome = Literal["completed", "completed_with_faults", "estopped", "degraded", "stopped",
                  "failed", "aborted", "queued", "running", "cancelled"]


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


# API sort key -> runs table column (validated keys only ever reach the SQL)
_SORT_COLUMNS = {"id": "id", "created": "created", "started": "started", "ended": "ended",
                 "status": "status", "kind": "kind", "scenario": "scenario", "mode": "mode",
                 "group": "key_group", "period_s": "period_s", "duration_s": "duration_s",
                 "operator": "operator", "progress": "progress", "n_samples": "n_samples"}
_METRIC_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}(\.[A-Za-z_][A-Za-z0-9_]{0,63}){0,5}$")


def _outcome_expr(db: Any) -> str:
    """``outcome`` falling back to ``status`` while a run has none (queued, running)."""
    return "coalesce(outcome, status)"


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
    run = require_run(db, run_id)
    run["events"] = crud.list_events(db, run_id)
    for a in ctx.supervisor.status()["active_batch"]:
        if a["run_id"] == run_id:
            run["progress"] = a["progress"]
    return run


@router.post("/{run_id}/stop")
def stop_run(run_id: DbId, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Stop a queued or running trial; its record so far is stored."""
    with ctx.storage.reader() as db:
        require_run(db, run_id)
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
        raise run_not_found(run_id)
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
        raise run_not_found(run_id)
    return {"id": run_id, "deleted": True}
