"""Queries on the lab database, as keyword-only functions of a ``sqlite_utils.Database``.

Writes are meant to run on the storage writer thread (``storage.write(lambda db:
crud.create_run(db, ...))``); reads on a reader connection. Row dicts returned here
are already decoded (JSON columns parsed) and use the API's field names.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import sqlite_utils

from server.storage import SAMPLE_CHUNK_ROWS, decode_chunk, encode_chunk, utcnow

__all__ = [
    "ACTIVE_STATUSES",
    "DEFAULT_DEGRADED_SHARE",
    "FINAL_STATUSES",
    "OUTCOMES",
    "add_events",
    "append_samples",
    "audit",
    "compact_samples",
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
    "merge_samples",
    "outcome_of",
    "read_samples",
    "record_key",
    "retire_run_keys",
    "sample_step_count",
    "sample_window",
    "set_default_model",
    "set_state",
    "stored_steps",
    "update_run",
]

ACTIVE_STATUSES = ("queued", "running")
FINAL_STATUSES = ("completed", "stopped", "failed", "aborted", "cancelled")
#: A run's honest verdict (null while queued/running and for cancelled runs).
OUTCOMES = ("completed", "completed_with_faults", "estopped", "degraded", "stopped",
            "failed", "aborted")
DEFAULT_DEGRADED_SHARE = 0.01
#: Event kinds that make a finished run "completed_with_faults" (not a clean one).
FAULT_EVENT_KINDS = frozenset({"safe_hold", "fault", "node_died", "storage_error",
                               "peer_input_fault", "watchdog"})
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
    pf = out.get("preflight")
    out["preflight"] = json.loads(pf) if isinstance(pf, str) and pf else None
    out["forced"] = bool(out.get("forced"))
    out.setdefault("outcome", None)
    return out


# -- runs ------------------------------------------------------------------------------
def create_run(
    db: sqlite_utils.Database,
    *,
    kind: str,
    scenario: str,
    mode: str,
    group: str | None,
    period_s: float,
    duration_s: float | None,
    config: dict[str, Any],
    operator: str,
    tags: Sequence[str] = (),
    notes: str = "",
    status: str = "queued",
) -> int:
    """Insert a run and return its id (``duration_s`` None: until it ends)."""
    pk = db["runs"].insert(
        {
            "created": utcnow(),
            "status": status,
            "kind": kind,
            "scenario": scenario,
            "mode": mode,
            "key_group": group if mode != "plain" else None,  # plain runs have no group
            "period_s": float(period_s),
            "duration_s": float(duration_s) if duration_s else None,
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
    if fields.get("status") in FINAL_STATUSES:
        _finalize(db, run_id, explicit_fault="fault_summary" in fields)


def outcome_of(status: str, events: Sequence[dict[str, Any]], metrics: dict[str, Any],
               *, degraded_share: float = DEFAULT_DEGRADED_SHARE) -> str | None:
    """The honest verdict of a finished run (see :data:`OUTCOMES`); None if not finished.

    Precedence: failed, aborted, estopped (any e-stop), stopped, degraded (the nodes
    missed or skipped more than ``degraded_share`` of their periods), completed with
    faults (any safe hold, fault, dead node or storage error), completed.
    """
    if status not in ("completed", "stopped", "failed", "aborted"):
        return None
    if status in ("failed", "aborted"):
        return status
    kinds = {str(e.get("kind")) for e in events}
    if "estop" in kinds:
        return "estopped"
    if status == "stopped":
        return "stopped"
    share = metrics.get("missed_share")
    if isinstance(share, int | float) and share > degraded_share:
        return "degraded"
    safety = metrics.get("safety") or {}
    if kinds & FAULT_EVENT_KINDS or safety.get("safe_hold_steps") or safety.get("faults"):
        return "completed_with_faults"
    return "completed"


def _fault_lines(events: Sequence[dict[str, Any]]) -> list[str]:
    out: list[str] = []
    for e in events:
        kind = str(e.get("kind"))
        if kind not in FAULT_EVENT_KINDS and kind != "estop":
            continue
        d = e.get("detail")
        who = None
        if isinstance(d, dict):
            who = d.get("node")
            d = d.get("reason") or d.get("message") or d.get("error") or \
                ", ".join(f"{k}={v}" for k, v in d.items() if k != "node")
        step = e.get("step")
        line = kind + (f" ({who})" if who else "") + \
            (f" at step {step}" if step is not None and step >= 0 else "")
        out.append(f"{line}: {d}" if d else line)
    return out


def _finalize(db: sqlite_utils.Database, run_id: int, *, explicit_fault: bool) -> None:
    """A run just got a final status: its outcome, fault summary, keys, real duration."""
    run = get_run(db, run_id)
    if run is None:
        return
    events = list_events(db, run_id)
    share = (run.get("config") or {}).get("degraded_share", DEFAULT_DEGRADED_SHARE)
    upd: dict[str, Any] = {"outcome": outcome_of(run["status"], events, run["metrics"] or {},
                                                 degraded_share=float(share))}
    lines = _fault_lines(events)
    if lines:
        shown = lines[:20] + ([f"... and {len(lines) - 20} more"] if len(lines) > 20 else [])
        summary = "; ".join(shown)
        if explicit_fault and run.get("fault_summary"):
            summary = f"{run['fault_summary']}; {summary}"
        upd["fault_summary"] = summary
    if not run.get("duration_s"):
        # A run without a duration shows how long it really ran.
        metrics = run["metrics"] or {}
        d = metrics.get("duration_s")
        if not isinstance(d, int | float) or d <= 0:
            d = (run.get("n_samples") or 0) * float(run.get("period_s") or 0.0)
        upd["duration_s"] = float(d) if d else None
    db["runs"].update(run_id, upd)
    retire_run_keys(db, run_id)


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
    outcome: str | None = None,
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
                     ("status", status), ("outcome", outcome)):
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
        update_run(db, rid, status="aborted", ended=now, incomplete_reason=reason)
    return ids


# -- samples ---------------------------------------------------------------------------
def sample_step_count(db: sqlite_utils.Database, run_id: int) -> int:
    """How many sample rows are stored for the run."""
    row = db.execute("SELECT coalesce(sum(n), 0) FROM sample_chunks WHERE run_id = ?",
                     [run_id]).fetchone()
    return int(row[0])


def _contiguous_runs(steps: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` index ranges of ``steps`` where each step is previous + 1."""
    if steps.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(steps) != 1) + 1
    bounds = [0, *cuts.tolist(), int(steps.size)]
    return list(itertools.pairwise(bounds))


def append_samples(
    db: sqlite_utils.Database,
    run_id: int,
    columns: Sequence[str],
    data: np.ndarray,
    *,
    chunk_rows: int = SAMPLE_CHUNK_ROWS,
) -> int:
    """Append rows (shape ``(n, len(columns))``) as column chunks; returns rows stored.

    With a ``step`` column, rows are sorted by step and every chunk holds one run of
    consecutive steps with ``step0`` = its first step, so chunks read in ``step0``
    order give the record in step order even when gaps are filled later
    (:func:`merge_samples`). Without one, ``step0`` counts the rows stored before.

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
    # the run row's count is kept with every append in the same transaction; summing the
    # chunks instead grows with the run and is paid on every live batch
    row = db.execute("SELECT n_samples FROM runs WHERE id = ?", [run_id]).fetchone()
    count0 = int(row[0] or 0) if row is not None and last_chunk is not None else 0
    chunk = -1 if last_chunk is None else int(last_chunk)
    ti = cols.index("t")
    cols_json = _dumps(cols)
    if "step" in cols and data.shape[0]:
        si = cols.index("step")
        data = data[np.argsort(data[:, si], kind="stable")]
        steps = data[:, si].astype(np.int64)
        pieces = [(a, b, int(steps[a])) for a, b in _contiguous_runs(steps)]
    else:
        pieces = [(0, data.shape[0], count0)]
    for a, b, first in pieces:
        for start in range(a, b, chunk_rows):
            part = data[start:min(b, start + chunk_rows)]
            chunk += 1
            db["sample_chunks"].insert({
                "run_id": run_id, "chunk": chunk, "step0": first + (start - a),
                "n": int(part.shape[0]), "t0": float(part[0, ti]), "t1": float(part[-1, ti]),
                "columns": cols_json, "data": encode_chunk(part),
            })
    n_total = count0 + data.shape[0]
    db["runs"].update(run_id, {"n_samples": n_total, "sample_columns": cols_json})
    return int(data.shape[0])


def stored_steps(db: sqlite_utils.Database, run_id: int, lo: int | None = None,
                 hi: int | None = None) -> np.ndarray:
    """Sorted steps already stored for the run (optionally only those in ``[lo, hi]``).

    With a window, only the chunks that can overlap it are read: the last chunk that
    starts at or before ``lo`` and those starting inside the window (chunks of a run hold
    disjoint steps, which :func:`merge_samples` guarantees). A live trial merges a small
    batch per telemetry period, so this is what keeps each batch's cost flat instead of
    re-reading every chunk stored so far (quadratic in the run's length).
    """
    if lo is not None and hi is not None:
        sql = ("SELECT step0, n FROM sample_chunks WHERE run_id = ? AND step0 <= ? AND step0 >= "
               "coalesce((SELECT max(step0) FROM sample_chunks "
               "WHERE run_id = ? AND step0 <= ?), ?)")
        params: list[Any] = [run_id, int(hi), run_id, int(lo), int(lo)]
    else:
        sql, params = "SELECT step0, n FROM sample_chunks WHERE run_id = ?", [run_id]
    ranges = db.execute(sql, params).fetchall()
    if not ranges:
        return np.empty(0, np.int64)
    if len(ranges) == 1:
        a, n = ranges[0]
        out = np.arange(a, a + n, dtype=np.int64)
    else:
        out = np.unique(np.concatenate([np.arange(a, a + n, dtype=np.int64) for a, n in ranges]))
    if lo is not None and hi is not None:
        out = out[(out >= lo) & (out <= hi)]
    return out


def merge_samples(db: sqlite_utils.Database, run_id: int, columns: Sequence[str],
                  data: np.ndarray) -> int:
    """Store the rows whose ``step`` is not stored yet; returns how many (idempotent).

    Live batches, hand-over files and recovery files all come through here, keyed by
    step: importing the same record twice stores it once, and a gap (a dropped batch,
    a failed write) is filled by whichever source has those steps.
    """
    data = np.asarray(data, dtype=np.float64)
    cols = list(columns)
    if "step" not in cols:
        have = sample_step_count(db, run_id)  # no step column: rows are positional
        return append_samples(db, run_id, cols, data[have:]) if data.shape[0] > have else 0
    if data.ndim != 2 or data.shape[0] == 0:
        return 0
    steps = data[:, cols.index("step")].astype(np.int64)
    _, first = np.unique(steps, return_index=True)  # one row per step
    data, steps = data[np.sort(first)], steps[np.sort(first)]
    have = stored_steps(db, run_id, int(steps.min()), int(steps.max()))
    new = ~np.isin(steps, have)
    if not new.any():
        return 0
    return append_samples(db, run_id, cols, data[new])


def compact_samples(db: sqlite_utils.Database, run_id: int, *,
                    chunk_rows: int = SAMPLE_CHUNK_ROWS) -> int:
    """Rewrite runs of small consecutive chunks as chunks of up to ``chunk_rows`` rows;
    returns how many chunks were removed.

    A real-time trial is stored as it runs, a telemetry batch (a few steps) per chunk;
    reading such a run decodes thousands of tiny chunks (measured: 6000 rows in 2-row
    chunks read ~6x slower than in 500-row chunks). Called when the run ends, in the same
    transaction as its last write. Rows, their step order and the chunks' time ranges are
    unchanged; only chunks whose steps follow on from each other are joined.
    """
    meta = db.execute("SELECT chunk, step0, n FROM sample_chunks WHERE run_id = ? "
                      "ORDER BY step0, chunk", [run_id]).fetchall()
    groups: list[list[int]] = []
    cur: list[int] = []
    end = rows = 0
    for chunk, step0, n in meta:
        if cur and step0 == end and rows + n <= chunk_rows:
            cur.append(chunk)
            rows += n
        else:
            if len(cur) > 1:
                groups.append(cur)
            cur, rows = [chunk], n
        end = step0 + n
    if len(cur) > 1:
        groups.append(cur)
    removed = 0
    for group in groups:
        marks = ",".join("?" * len(group))
        got = db.execute(
            f"SELECT step0, t0, t1, columns, data FROM sample_chunks "  # noqa: S608
            f"WHERE run_id = ? AND chunk IN ({marks}) ORDER BY step0", [run_id, *group]
        ).fetchall()
        cols_json = got[0][3]
        width = len(json.loads(cols_json))
        data = np.vstack([decode_chunk(blob, width) for *_, blob in got])
        db.execute(f"DELETE FROM sample_chunks WHERE run_id = ? AND chunk IN ({marks})",  # noqa: S608
                   [run_id, *group])
        db["sample_chunks"].insert({
            "run_id": run_id, "chunk": min(group), "step0": got[0][0], "n": int(data.shape[0]),
            "t0": got[0][1], "t1": got[-1][2], "columns": cols_json, "data": encode_chunk(data),
        })
        removed += len(group) - 1
    return removed


def sample_window(run_id: int, t0: float | None = None, t1: float | None = None
                  ) -> tuple[str, list[Any]]:
    """``(where, params)``: the ``sample_chunks`` rows of a run that overlap ``[t0, t1]``.

    The one definition of a time window over stored chunks (a chunk overlaps when its
    last time is not before ``t0`` and its first time not after ``t1``); the archive
    reads (:func:`iter_sample_chunks`) and the export planner and workers
    (:mod:`server.export`) all select chunks with it, then cut the rows exactly.
    """
    where = ["run_id = ?"]
    params: list[Any] = [int(run_id)]
    if t0 is not None:
        where.append("t1 >= ?")
        params.append(float(t0))
    if t1 is not None:
        where.append("t0 <= ?")
        params.append(float(t1))
    return " AND ".join(where), params


def iter_sample_chunks(
    db: sqlite_utils.Database,
    run_id: int,
    *,
    t0: float | None = None,
    t1: float | None = None,
) -> Iterator[tuple[list[str], np.ndarray]]:
    """Yield ``(columns, rows)`` chunk by chunk, rows restricted to ``t0 <= t <= t1``."""
    where, params = sample_window(run_id, t0, t1)
    sql = ("SELECT columns, data FROM sample_chunks WHERE " + where  # noqa: S608
           + " ORDER BY step0, chunk")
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
    """Record a node's new public key (fingerprint only); retire that run's older epochs.

    Keys belong to a run: a rotation in one run never retires another run's keys.
    A repeated report of the same (run, node, epoch, fingerprint) is stored once.
    """
    now = utcnow()
    dup = db.execute("SELECT id FROM keys WHERE run_id IS ? AND node = ? AND epoch = ? AND "
                     "fingerprint = ?", [run_id, node, int(epoch), fingerprint]).fetchone()
    if dup is not None:
        return int(dup[0])
    db.execute("UPDATE keys SET retired = ? WHERE run_id IS ? AND node = ? AND retired IS NULL "
               "AND epoch < ?", [now, run_id, node, epoch])
    return int(db["keys"].insert({
        "run_id": run_id, "node": node, "epoch": int(epoch), "key_group": group,
        "fingerprint": fingerprint, "created": now, "retired": None,
    }).last_pk)


def retire_run_keys(db: sqlite_utils.Database, run_id: int) -> int:
    """Retire every key of a run (it ended: its nodes dropped their secrets)."""
    cur = db.execute("UPDATE keys SET retired = ? WHERE run_id = ? AND retired IS NULL",
                     [utcnow(), run_id])
    return int(cur.rowcount or 0)


def list_keys(db: sqlite_utils.Database, *, current_only: bool = False,
              run_id: int | None = None) -> list[dict[str, Any]]:
    """Key rows (newest first), optionally one run's; never secrets (none are stored)."""
    where, params = [], []
    if current_only:
        where.append("retired IS NULL")
    if run_id is not None:
        where.append("run_id = ?")
        params.append(run_id)
    sql = "SELECT * FROM keys" + (" WHERE " + " AND ".join(where) if where else "")  # noqa: S608
    rows = list(db.query(sql + " ORDER BY id DESC", params))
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
