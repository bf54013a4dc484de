"""Parameter sweeps: grid expansion and validation, the ``sweeps`` table, the results view.

A sweep is a base trial request plus a grid ``{field: [values...]}``; ``combine="product"``
takes every combination (fields vary in the order given, the last fastest), ``"zip"``
takes the i-th value of every list. Each point becomes one batch run that carries
``sweep_id`` and ``sweep_index`` (and the tag ``sweep:<id>``); the sweep's progress,
per-point outcome and metrics table are read from those runs, so there is one source of
truth (the runs) and nothing to keep in sync.

Grid fields are the run request's fields (:data:`GRID_FIELDS`) and ``overrides.<name>``
for a scenario field.

Example::

    >>> expand_grid({"group": ["safe-128", "ffdhe2048"], "period_s": [0.005, 0.02]})
    [{'group': 'safe-128', 'period_s': 0.005}, {'group': 'safe-128', 'period_s': 0.02}, \
{'group': 'ffdhe2048', 'period_s': 0.005}, {'group': 'ffdhe2048', 'period_s': 0.02}]
    >>> flatten_metrics({"steps": 50, "err": {"yaw": 0.1, "pitch": None}})
    {'steps': 50, 'err.yaw': 0.1, 'err.pitch': None}
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import sqlite_utils

from server.storage import utcnow

__all__ = ["GRID_FIELDS", "GridError", "apply_point", "count_points", "create_sweep",
           "expand_grid", "flatten_metrics", "get_sweep", "list_sweeps", "mark_cancelled",
           "sweep_run_ids", "sweep_view"]

GRID_FIELDS = ("scenario", "mode", "group", "period_s", "duration_s", "seed", "gamma_c",
               "gamma_p", "f_model", "shadow", "model_id")
"""Run-request fields a grid may vary (besides ``overrides.<scenario field>``)."""

_FINAL = ("completed", "stopped", "failed", "aborted", "cancelled")


class GridError(ValueError):
    """A bad grid; ``loc`` is the request location (e.g. ``("grid", "period_s")``)."""

    def __init__(self, loc: Sequence[str | int], msg: str) -> None:
        self.loc = tuple(loc)
        super().__init__(msg)


def _check_field(name: str) -> None:
    if name in GRID_FIELDS:
        return
    if name.startswith("overrides.") and len(name) > len("overrides.") and len(name) <= 74:
        return
    raise GridError(("grid", name), f"unknown grid field {name!r}; expected one of "
                    f"{list(GRID_FIELDS)} or 'overrides.<scenario field>'")


def count_points(grid: Mapping[str, Sequence[Any]], combine: str = "product") -> int:
    """How many points the grid has (without building them); validates the grid.

    Raises:
        GridError: unknown field, empty list, or (zip) lists of different lengths.
    """
    if not grid:
        raise GridError(("grid",), "the grid is empty: give at least one field with a "
                        "list of values, e.g. {\"period_s\": [0.005, 0.02]}")
    if combine not in ("product", "zip"):
        raise GridError(("combine",), f"combine must be 'product' or 'zip', got {combine!r}")
    first: tuple[str, int] | None = None
    n = 1
    for name, values in grid.items():
        _check_field(name)
        if not isinstance(values, list | tuple):
            raise GridError(("grid", name), f"grid field {name!r}: expected a list of values")
        if len(values) == 0:
            raise GridError(("grid", name), f"grid field {name!r}: the list of values is "
                            "empty; give at least one value")
        if combine == "zip":
            if first is None:
                first = (name, len(values))
            elif len(values) != first[1]:
                raise GridError(("grid", name), (
                    f"grid field {name!r} has {len(values)} values but {first[0]!r} has "
                    f"{first[1]}; combine='zip' needs lists of the same length"))
            n = len(values)
        else:
            n *= len(values)
    return n


def expand_grid(grid: Mapping[str, Sequence[Any]],
                combine: str = "product") -> list[dict[str, Any]]:
    """The grid's points as ``[{field: value}]`` (product: last field varies fastest)."""
    count_points(grid, combine)
    names = list(grid)
    if combine == "zip":
        return [{n: grid[n][i] for n in names} for i in range(len(grid[names[0]]))]
    points: list[dict[str, Any]] = [{}]
    for name in names:
        points = [{**p, name: v} for p in points for v in grid[name]]
    return points


def apply_point(base: Mapping[str, Any], point: Mapping[str, Any]) -> dict[str, Any]:
    """The run request of one point: ``base`` with the point's fields set."""
    req = dict(base)
    overrides = dict(req.get("overrides") or {})
    for name, value in point.items():
        if name.startswith("overrides."):
            overrides[name.split(".", 1)[1]] = value
        else:
            req[name] = value
    if overrides:
        req["overrides"] = overrides
    return req


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested metrics as one level of ``a.b`` keys; only scalars are kept (no lists)."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten_metrics(v, key + "."))
        elif v is None or isinstance(v, bool | int | str):
            out[key] = v
        elif isinstance(v, float):
            out[key] = v if math.isfinite(v) else None
    return out


# -- storage ---------------------------------------------------------------------------
def _dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def _sweep_row(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    for k in ("base", "grid", "points", "tags"):
        out[k] = json.loads(out[k]) if out.get(k) else ([] if k in ("points", "tags") else {})
    return out


def create_sweep(db: sqlite_utils.Database, *, name: str, operator: str,
                 base: dict[str, Any], grid: dict[str, list[Any]], combine: str,
                 points: list[dict[str, Any]], tags: Sequence[str] = (),
                 notes: str = "") -> int:
    """Insert a sweep row (its runs are created by the caller) and return its id."""
    pk = db["sweeps"].insert({
        "created": utcnow(), "name": name, "operator": operator, "base": _dumps(base),
        "grid": _dumps(grid), "combine": combine, "points": _dumps(points),
        "tags": _dumps(sorted(set(tags))), "notes": notes,
    }).last_pk
    return int(pk)


def mark_cancelled(db: sqlite_utils.Database, sweep_id: int, *, actor: str) -> None:
    """Record that the sweep's points not yet run were cancelled (first time only)."""
    db.execute("UPDATE sweeps SET cancelled = ?, cancelled_by = ? "
               "WHERE id = ? AND cancelled IS NULL", [utcnow(), actor, sweep_id])


def get_sweep(db: sqlite_utils.Database, sweep_id: int) -> dict[str, Any] | None:
    """The sweep row (JSON decoded) or ``None``."""
    rows = list(db["sweeps"].rows_where("id = ?", [sweep_id]))
    return _sweep_row(rows[0]) if rows else None


def sweep_run_ids(db: sqlite_utils.Database, sweep_id: int,
                  statuses: Sequence[str] | None = None) -> list[int]:
    """Ids of the sweep's runs (optionally only those with one of ``statuses``)."""
    sql = "SELECT id FROM runs WHERE sweep_id = ?"
    params: list[Any] = [sweep_id]
    if statuses:
        sql += f" AND status IN ({','.join('?' * len(statuses))})"
        params += list(statuses)
    return [int(r[0]) for r in db.execute(sql + " ORDER BY sweep_index, id", params)]


def _runs_of(db: sqlite_utils.Database, sweep_ids: Sequence[int]) -> dict[int, list[dict]]:
    if not sweep_ids:
        return {}
    cols = "id, sweep_id, sweep_index, status, progress, metrics, fault_summary, " \
           "incomplete_reason, started, ended"
    has_outcome = "outcome" in db["runs"].columns_dict  # issue 10's column, once merged
    if has_outcome:
        cols += ", outcome"
    rows = db.query(
        f"SELECT {cols} FROM runs WHERE sweep_id IN ({','.join('?' * len(sweep_ids))}) "  # noqa: S608
        "ORDER BY sweep_index, id", list(sweep_ids))
    out: dict[int, list[dict]] = {}
    for r in rows:
        out.setdefault(int(r["sweep_id"]), []).append(r)
    return out


def _summary(sweep: dict[str, Any], runs: list[dict[str, Any]],
             live: Mapping[int, float]) -> dict[str, Any]:
    n = len(sweep["points"])
    counts: dict[str, int] = {}
    outcomes: dict[str, int] = {}
    done = 0.0
    active = 0
    for r in runs:
        st = r["status"]
        counts[st] = counts.get(st, 0) + 1
        if st in _FINAL:
            done += 1.0
            oc = r.get("outcome") or st
            outcomes[oc] = outcomes.get(oc, 0) + 1
        else:
            active += 1
            if st == "running":
                done += float(live.get(int(r["id"]), r.get("progress") or 0.0))
    if active:
        status = "running"
    elif sweep.get("cancelled"):
        status = "cancelled"
    else:
        status = "completed"
    fields = list(sweep["grid"])
    return {
        "id": sweep["id"], "created": sweep["created"], "name": sweep["name"],
        "operator": sweep["operator"], "combine": sweep["combine"], "fields": fields,
        "n_points": n, "status": status, "progress": (done / n) if n else 1.0,
        "counts": counts, "outcomes": outcomes, "tags": sweep["tags"],
        "cancelled": sweep.get("cancelled"), "cancelled_by": sweep.get("cancelled_by"),
    }


def list_sweeps(db: sqlite_utils.Database, *, limit: int = 50, offset: int = 0,
                live: Mapping[int, float] | None = None) -> tuple[list[dict[str, Any]], int]:
    """Newest-first page of sweep summaries and the total count."""
    total = int(db.execute("SELECT count(*) FROM sweeps").fetchone()[0])
    rows = [_sweep_row(r) for r in db.query(
        "SELECT * FROM sweeps ORDER BY id DESC LIMIT ? OFFSET ?", [limit, offset])]
    runs = _runs_of(db, [r["id"] for r in rows])
    return [_summary(r, runs.get(r["id"], []), live or {}) for r in rows], total


def sweep_view(db: sqlite_utils.Database, sweep_id: int,
               live: Mapping[int, float] | None = None) -> dict[str, Any] | None:
    """The sweep with progress, one row per point (run, outcome, metrics) and the
    metric column names (union over points, in first-seen order)."""
    sweep = get_sweep(db, sweep_id)
    if sweep is None:
        return None
    live = live or {}
    runs = _runs_of(db, [sweep_id]).get(sweep_id, [])
    by_index = {int(r["sweep_index"]): r for r in runs}
    metric_cols: dict[str, None] = {}
    points = []
    for i, point in enumerate(sweep["points"]):
        r = by_index.get(i)
        if r is None:  # the run was deleted (admin)
            points.append({"index": i, "point": point, "run_id": None, "status": "deleted",
                           "outcome": None, "progress": None, "metrics": {}})
            continue
        metrics = flatten_metrics(json.loads(r["metrics"]) if r["metrics"] else {})
        metric_cols.update(dict.fromkeys(metrics))
        progress = 1.0 if r["status"] in _FINAL else float(
            live.get(int(r["id"]), r.get("progress") or 0.0))
        points.append({
            "index": i, "point": point, "run_id": int(r["id"]), "status": r["status"],
            "outcome": r.get("outcome") or (r["status"] if r["status"] in _FINAL else None),
            "progress": progress, "metrics": metrics,
            "fault_summary": r.get("fault_summary"),
            "incomplete_reason": r.get("incomplete_reason"),
            "started": r.get("started"), "ended": r.get("ended"),
        })
    out = _summary(sweep, runs, live)
    out.update({"base": sweep["base"], "grid": sweep["grid"], "notes": sweep["notes"],
                "points": points, "metric_columns": list(metric_cols)})
    return out
