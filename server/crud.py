"""Queries on the lab database, as keyword-only functions of a ``sqlite_utils.Database``.

Writes are meant to run on the storage writer thread (``storage.write(lambda db:
crud.create_run(db, ...))``); reads on a reader connection. Row dicts returned here
are already decoded (JSON columns parsed) and use the API's field names.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import sqlite_utils

from server.storage import SAMPLE_CHUNK_ROWS, decode_chunk, encode_chunk, utcnow

__all__ = [
    "ACTIVE_STATUSES",
    "FINAL_STATUSES",
    "add_events",
    "append_samples",
    "audit",
    "create_model",
    "create_run",
    "delete_run",
    "get_default_model",
    "get_model",
    "get_run",
    "get_state",
    "iter_sample_chunks",
    "list_audit",
    "list_events",
    "list_keys",
    "list_models",
    "list_runs",
    "mark_interrupted",
    "read_samples",
    "record_key",
    "sample_step_count",
    "set_default_model",
    "set_state",
    "update_run",
]

ACTIVE_STATUSES = ("queued", "running")
FINAL_STATUSES = ("completed", "stopped", "failed", "aborted", "cancelled")
_JSON_RUN_FIELDS = ("config", "metrics", "tags", "sample_columns")


def _dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, default=_json_default, separators=(",", ":"))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot store {type(obj).__name__} as JSON")


def clean_json(obj: Any) -> Any:
    """Replace NaN/inf by ``None`` and numpy scalars by Python ones (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): clean_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _run_row(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    for k in _JSON_RUN_FIELDS:
        v = out.get(k)
        out[k] = json.loads(v) if v else ({} if k in ("config", "metrics") else [])
    out["group"] = out.pop("key_group", None)
    return out


# -- runs ------------------------------------------------------------------------------
def create_run(
    db: sqlite_utils.Database,
    *,
    kind: str,
    scenario: str,
    mode: str,
    group: str,
    period_s: float,
    duration_s: float,
    config: dict[str, Any],
    operator: str,
    tags: Sequence[str] = (),
    notes: str = "",
    status: str = "queued",
) -> int:
    """Insert a run and return its id."""
    pk = db["runs"].insert(
        {
            "created": utcnow(),
            "status": status,
            "kind": kind,
            "scenario": scenario,
            "mode": mode,
            "key_group": group,
            "period_s": float(period_s),
            "duration_s": float(duration_s),
            "config": _dumps(clean_json(config)),
            "metrics": "{}",
            "operator": operator,
            "tags": _dumps(sorted(set(tags))),
            "notes": notes,
            "progress": 0.0,
            "n_samples": 0,
            "sample_columns": "[]",
        }
    ).last_pk
    return int(pk)


def get_run(db: sqlite_utils.Database, run_id: int) -> dict[str, Any] | None:
    """The run as a dict (JSON fields decoded), or ``None``."""
    rows = list(db["runs"].rows_where("id = ?", [run_id]))
    return _run_row(rows[0]) if rows else None


def update_run(db: sqlite_utils.Database, run_id: int, **fields: Any) -> None:
    """Update run columns; JSON fields (config, metrics, tags, ...) are encoded here."""
    upd: dict[str, Any] = {}
    for k, v in fields.items():
        if k == "group":
            k = "key_group"
        if k in _JSON_RUN_FIELDS:
            v = _dumps(clean_json(sorted(set(v)) if k == "tags" else v))
        upd[k] = v
    if upd:
        db["runs"].update(run_id, upd)


def delete_run(db: sqlite_utils.Database, run_id: int) -> bool:
    """Delete a run with its samples, events and key rows; ``False`` if it did not exist."""
    if not list(db["runs"].rows_where("id = ?", [run_id], select="id")):
        return False
    for table in ("sample_chunks", "events", "keys"):
        db.execute(f"DELETE FROM {table} WHERE run_id = ?", [run_id])  # noqa: S608
    db.execute("UPDATE plant_models SET ident_run_id = NULL WHERE ident_run_id = ?", [run_id])
    db.execute("DELETE FROM runs WHERE id = ?", [run_id])
    return True


def list_runs(
    db: sqlite_utils.Database,
    *,
    scenario: str | None = None,
    mode: str | None = None,
    group: str | None = None,
    status: str | None = None,
    tag: str | None = None,
    since: str | None = None,
    until: str | None = None,
    text: str | None = None,
    limit: int = 50,
    offset: int = 0,
    order_sql: str = "id DESC",
    order_params: Sequence[Any] = (),
    extra_where: Sequence[tuple[str, Any]] = (),
) -> tuple[list[dict[str, Any]], int]:
    """Filtered page of runs (newest first unless ``order_sql``) and the matching total.

    ``order_sql``/``order_params`` and ``extra_where`` ((SQL, param) pairs) are built by
    the API from validated keys only (server/routes/runs.py), never from raw input.
    """
    where: list[str] = [w for w, _ in extra_where]
    params: list[Any] = [p for _, p in extra_where]
    for col, val in (("scenario", scenario), ("mode", mode), ("key_group", group),
                     ("status", status)):
        if val is not None:
            where.append(f"{col} = ?")
            params.append(val)
    if tag is not None:
        where.append("EXISTS (SELECT 1 FROM json_each(runs.tags) WHERE json_each.value = ?)")
        params.append(tag)
    if since is not None:
        where.append("created >= ?")
        params.append(since)
    if until is not None:
        where.append("created <= ?")
        params.append(until)
    if text:
        where.append("instr(lower(notes), lower(?)) > 0")
        params.append(text)
    clause = " AND ".join(where) if where else "1"
    total = db.execute(f"SELECT count(*) FROM runs WHERE {clause}", params).fetchone()[0]  # noqa: S608
    rows = db.query(
        f"SELECT * FROM runs WHERE {clause} ORDER BY {order_sql} LIMIT ? OFFSET ?",  # noqa: S608
        [*params, *order_params, limit, offset],
    )
    return [_run_row(r) for r in rows], int(total)


def mark_interrupted(db: sqlite_utils.Database, *, reason: str) -> list[int]:
    """Mark every queued/running run ``aborted`` (after a crash); returns their ids."""
    ids = [r["id"] for r in db.query(
        "SELECT id FROM runs WHERE status IN ('queued', 'running') ORDER BY id")]
    now = utcnow()
    for rid in ids:
        db["runs"].update(rid, {"status": "aborted", "ended": now, "incomplete_reason": reason})
    return ids


# -- samples ---------------------------------------------------------------------------
def sample_step_count(db: sqlite_utils.Database, run_id: int) -> int:
    """How many sample rows are stored for the run."""
    row = db.execute("SELECT coalesce(sum(n), 0) FROM sample_chunks WHERE run_id = ?",
                     [run_id]).fetchone()
    return int(row[0])


def append_samples(
    db: sqlite_utils.Database,
    run_id: int,
    columns: Sequence[str],
    data: np.ndarray,
    *,
    chunk_rows: int = SAMPLE_CHUNK_ROWS,
) -> int:
    """Append rows (shape ``(n, len(columns))``) as column chunks; returns rows stored.

    Raises:
        ValueError: the array's shape does not match ``columns``, or the columns differ
            from those already stored for the run.
    """
    data = np.asarray(data, dtype=np.float64)
    cols = list(columns)
    if data.ndim != 2 or data.shape[1] != len(cols):
        raise ValueError(
            f"samples must have shape (n, {len(cols)}) for columns {cols[:3]}...; "
            f"got {data.shape}"
        )
    if "t" not in cols:
        raise ValueError("samples need a 't' column (time in seconds)")
    existing = db.execute(
        "SELECT max(chunk), columns FROM sample_chunks WHERE run_id = ?", [run_id]
    ).fetchone()
    last_chunk = existing[0]
    if last_chunk is not None:
        stored_cols = json.loads(db.execute(
            "SELECT columns FROM sample_chunks WHERE run_id = ? AND chunk = ?",
            [run_id, last_chunk]).fetchone()[0])
        if stored_cols != cols:
            raise ValueError(
                f"run {run_id} stores columns {stored_cols}; cannot append {cols}"
            )
    step0 = sample_step_count(db, run_id)
    chunk = -1 if last_chunk is None else int(last_chunk)
    ti = cols.index("t")
    cols_json = _dumps(cols)
    for start in range(0, data.shape[0], chunk_rows):
        part = data[start:start + chunk_rows]
        chunk += 1
        db["sample_chunks"].insert({
            "run_id": run_id, "chunk": chunk, "step0": step0 + start, "n": int(part.shape[0]),
            "t0": float(part[0, ti]), "t1": float(part[-1, ti]),
            "columns": cols_json, "data": encode_chunk(part),
        })
    n_total = step0 + data.shape[0]
    db["runs"].update(run_id, {"n_samples": n_total, "sample_columns": cols_json})
    return int(data.shape[0])


def iter_sample_chunks(
    db: sqlite_utils.Database,
    run_id: int,
    *,
    t0: float | None = None,
    t1: float | None = None,
) -> Iterator[tuple[list[str], np.ndarray]]:
    """Yield ``(columns, rows)`` chunk by chunk, rows restricted to ``t0 <= t <= t1``."""
    where = ["run_id = ?"]
    params: list[Any] = [run_id]
    if t0 is not None:
        where.append("t1 >= ?")
        params.append(t0)
    if t1 is not None:
        where.append("t0 <= ?")
        params.append(t1)
    sql = ("SELECT columns, data FROM sample_chunks WHERE " + " AND ".join(where)  # noqa: S608
           + " ORDER BY chunk")
    for cols_json, blob in db.execute(sql, params).fetchall():
        cols = json.loads(cols_json)
        arr = decode_chunk(blob, len(cols))
        if t0 is not None or t1 is not None:
            t = arr[:, cols.index("t")]
            mask = np.ones(t.shape, bool)
            if t0 is not None:
                mask &= t >= t0
            if t1 is not None:
                mask &= t <= t1
            arr = arr[mask]
        if arr.shape[0]:
            yield cols, arr


def read_samples(
    db: sqlite_utils.Database,
    run_id: int,
    *,
    t0: float | None = None,
    t1: float | None = None,
) -> tuple[list[str], np.ndarray]:
    """All rows of a run in the window as one array (columns from the run row if empty)."""
    cols: list[str] | None = None
    parts = []
    for c, arr in iter_sample_chunks(db, run_id, t0=t0, t1=t1):
        cols = c
        parts.append(arr)
    if cols is None:
        run = get_run(db, run_id)
        cols = list(run["sample_columns"]) if run else []
        return cols, np.empty((0, len(cols)))
    return cols, np.concatenate(parts)


# -- events, keys, audit, state ---------------------------------------------------------
def add_events(db: sqlite_utils.Database, run_id: int | None,
               events: Sequence[dict[str, Any]]) -> int:
    """Store events (dicts with step, kind, detail, optional t); returns how many."""
    now = utcnow()
    rows = [{
        "run_id": run_id,
        "step": int(e.get("step", -1)) if e.get("step") is not None else None,
        "t": float(e["t"]) if e.get("t") is not None else None,
        "kind": str(e.get("kind", "event")),
        "detail": _dumps(clean_json(e.get("detail"))),
        "created": now,
    } for e in events]
    if rows:
        db["events"].insert_all(rows)
    return len(rows)


def list_events(db: sqlite_utils.Database, run_id: int) -> list[dict[str, Any]]:
    """A run's events in step order."""
    out = []
    for r in db.query("SELECT * FROM events WHERE run_id = ? ORDER BY id", [run_id]):
        r["detail"] = json.loads(r["detail"]) if r["detail"] else None
        out.append(r)
    return out


def record_key(db: sqlite_utils.Database, *, node: str, epoch: int, group: str,
               fingerprint: str, run_id: int | None = None) -> int:
    """Record a node's new public key (fingerprint only) and retire the previous epoch."""
    now = utcnow()
    db.execute("UPDATE keys SET retired = ? WHERE node = ? AND retired IS NULL AND epoch < ?",
               [now, node, epoch])
    return int(db["keys"].insert({
        "run_id": run_id, "node": node, "epoch": int(epoch), "key_group": group,
        "fingerprint": fingerprint, "created": now, "retired": None,
    }).last_pk)


def list_keys(db: sqlite_utils.Database, *, current_only: bool = False) -> list[dict[str, Any]]:
    """Key rows (newest first); never contains secrets because none are stored."""
    sql = "SELECT * FROM keys" + (" WHERE retired IS NULL" if current_only else "")  # noqa: S608
    rows = list(db.query(sql + " ORDER BY id DESC"))
    for r in rows:
        r["group"] = r.pop("key_group")
    return rows


def audit(db: sqlite_utils.Database, *, actor: str, action: str, target: str = "",
          detail: dict[str, Any] | None = None) -> None:
    """Append to the audit log (who did what, when)."""
    db["audit"].insert({"at": utcnow(), "actor": actor, "action": action, "target": target,
                        "detail": _dumps(clean_json(detail or {}))})


def list_audit(db: sqlite_utils.Database, *, action_prefix: str | None = None,
               limit: int = 200) -> list[dict[str, Any]]:
    """Newest-first audit rows, optionally only actions starting with a prefix."""
    if action_prefix:
        rows = db.query("SELECT * FROM audit WHERE action LIKE ? ORDER BY id DESC LIMIT ?",
                        [action_prefix + "%", limit])
    else:
        rows = db.query("SELECT * FROM audit ORDER BY id DESC LIMIT ?", [limit])
    out = []
    for r in rows:
        r["detail"] = json.loads(r["detail"]) if r["detail"] else {}
        out.append(r)
    return out


def get_state(db: sqlite_utils.Database, key: str, default: Any = None) -> Any:
    """A JSON value from the ``app_state`` table."""
    row = db.execute("SELECT value FROM app_state WHERE key = ?", [key]).fetchone()
    return json.loads(row[0]) if row else default


def set_state(db: sqlite_utils.Database, key: str, value: Any) -> None:
    """Store a JSON value in ``app_state``."""
    db["app_state"].upsert({"key": key, "value": _dumps(clean_json(value))}, pk="key")


# -- plant models ----------------------------------------------------------------------
def _model_row(r: dict[str, Any]) -> dict[str, Any]:
    r = dict(r)
    r["coefficients"] = json.loads(r["coefficients"]) if r["coefficients"] else {}
    r["is_default"] = bool(r["is_default"])
    return r


def create_model(db: sqlite_utils.Database, *, name: str, coefficients: dict[str, Any],
                 ident_run_id: int | None, notes: str, operator: str) -> int:
    """Store identified f̂ coefficients; returns the model id."""
    return int(db["plant_models"].insert({
        "created": utcnow(), "name": name, "coefficients": _dumps(clean_json(coefficients)),
        "ident_run_id": ident_run_id, "is_default": 0, "notes": notes, "operator": operator,
    }).last_pk)


def list_models(db: sqlite_utils.Database) -> list[dict[str, Any]]:
    """All plant models, newest first."""
    return [_model_row(r) for r in db.query("SELECT * FROM plant_models ORDER BY id DESC")]


def get_model(db: sqlite_utils.Database, model_id: int) -> dict[str, Any] | None:
    """One plant model or ``None``."""
    rows = list(db["plant_models"].rows_where("id = ?", [model_id]))
    return _model_row(rows[0]) if rows else None


def set_default_model(db: sqlite_utils.Database, model_id: int | None) -> None:
    """Make a model the default for new trials (``None``: the trial's built-in f̂)."""
    db.execute("UPDATE plant_models SET is_default = 0")
    if model_id is not None:
        db.execute("UPDATE plant_models SET is_default = 1 WHERE id = ?", [model_id])


def get_default_model(db: sqlite_utils.Database) -> dict[str, Any] | None:
    """The default plant model, if one is chosen."""
    rows = list(db["plant_models"].rows_where("is_default = 1"))
    return _model_row(rows[0]) if rows else None
