"""Recovery files: what nodes and batch workers leave behind when the server dies.

File names: ``run-<id>[-<suffix>].csv`` or ``.npz`` in the ``recovery_dir`` setting.

- CSV: the trial/node record format — a header line of column names (must include
  ``t``), then one row of numbers per step (``nan`` allowed, blank = nan).
- NPZ: either arrays ``columns`` (strings) and ``data`` (``(n, len(columns))``
  float64), optionally ``metrics`` and ``events`` (JSON strings) — what batch workers
  write — or the :mod:`encbilat.record` format (one 1-D array per column plus
  ``__meta__``), what ``NodeRecord.to_npz`` / ``TrialRecord.to_npz`` write.

:func:`import_recovery_files` merges every row whose step is not stored yet into the
run (:func:`server.crud.merge_samples`: keyed by step, so a second import of the same
rows adds nothing), marks an interrupted run ``aborted`` with the reason, and moves the
file into ``recovery_dir/imported/``. Temporary files (``*.tmp.npz``, being written by
a node right now) are left alone.
"""

from __future__ import annotations

import csv
import json
import logging
import re
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server import crud
from server.storage import Storage

__all__ = ["ImportReport", "import_recovery_files", "read_recovery_file",
           "read_recovery_final", "write_recovery_npz"]

log = logging.getLogger("encbilat.server.recovery")
_NAME = re.compile(r"^run-(\d+)(?:-[A-Za-z0-9_-]+)?\.(csv|npz)$")
# One node's own record: merged with its peer's by server.nodes.merge_node_recovery first.
_NODE_FILE = re.compile(r"^run-\d+-(leader|follower)\.npz$")


@dataclass
class ImportReport:
    """One imported file: run id, rows found and rows newly stored."""

    path: str
    run_id: int
    rows_in_file: int
    rows_added: int
    error: str | None = None


def write_recovery_npz(path: Path, columns: list[str], data: np.ndarray,
                       metrics: dict[str, Any] | None = None,
                       events: list[dict[str, Any]] | None = None,
                       final: dict[str, Any] | None = None) -> Path:
    """Write a recovery NPZ atomically (temp file + rename).

    ``final`` (``{"status": ..., "incomplete_reason": ...}``) is the end the server had
    decided for a run whose last write failed while the server kept running; the import
    stores it with the metrics instead of calling the run ``aborted`` (which is what a
    file left by a server that died means).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    extra = {} if final is None else {"final": np.array(json.dumps(crud.clean_json(final)))}
    np.savez(tmp, columns=np.array(columns, dtype=str), data=np.asarray(data, np.float64),
             metrics=np.array(json.dumps(crud.clean_json(metrics or {}))),
             events=np.array(json.dumps(crud.clean_json(events or []))), **extra)
    tmp.replace(path)
    return path


def read_recovery_final(path: Path) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """``(final, metrics)`` of a recovery NPZ written with ``final`` (else ``(None, {})``).

    Raises:
        ValueError: ``final`` names a status that is not a final one.
    """
    if path.suffix != ".npz":
        return None, {}
    with np.load(path, allow_pickle=False) as z:
        if "final" not in z.files:
            return None, {}
        final = json.loads(str(z["final"]))
        metrics = json.loads(str(z["metrics"])) if "metrics" in z.files else {}
    if not isinstance(final, dict) or final.get("status") not in crud.FINAL_STATUSES:
        raise ValueError(f"{path.name}: 'final' must name a final status "
                         f"{list(crud.FINAL_STATUSES)}, got {final!r}")
    return final, metrics if isinstance(metrics, dict) else {}


def read_recovery_file(path: Path) -> tuple[list[str], np.ndarray, list[dict[str, Any]]]:
    """Parse a recovery CSV or NPZ into ``(columns, data, events)``.

    Raises:
        ValueError: unknown suffix, no ``t`` column, or ragged rows.
    """
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            if "columns" in z.files and "data" in z.files:
                columns = [str(c) for c in z["columns"]]
                data = np.asarray(z["data"], dtype=np.float64)
                events = json.loads(str(z["events"])) if "events" in z.files else []
            else:  # encbilat.record format: one 1-D array per column + __meta__
                columns = [k for k in z.files if k != "__meta__"]
                arrays = [np.asarray(z[c], dtype=np.float64).reshape(-1) for c in columns]
                if len({a.shape[0] for a in arrays}) > 1:
                    raise ValueError(f"{path.name}: columns have different lengths")
                data = (np.column_stack(arrays) if arrays else np.empty((0, 0)))
                events = []
    elif path.suffix == ".csv":
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            try:
                columns = [c.strip() for c in next(reader)]
            except StopIteration:
                raise ValueError(f"{path.name}: empty file, expected a header row") from None
            rows = []
            for lineno, row in enumerate(reader, start=2):
                if not row:
                    continue
                if len(row) != len(columns):
                    if lineno > 2 and len(row) < len(columns):
                        log.warning("%s: truncated last line %d dropped", path.name, lineno)
                        break
                    raise ValueError(f"{path.name}:{lineno}: expected {len(columns)} "
                                     f"values, got {len(row)}")
                rows.append([float(v) if v.strip() else np.nan for v in row])
        data = np.array(rows, dtype=np.float64).reshape(-1, len(columns))
        events = []
    else:
        raise ValueError(f"{path.name}: expected a .csv or .npz recovery file")
    if "t" not in columns:
        raise ValueError(f"{path.name}: no 't' column in {columns[:5]}...")
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ValueError(f"{path.name}: data shape {data.shape} does not match "
                         f"{len(columns)} columns")
    return columns, data, events


def import_recovery_files(storage: Storage, recovery_dir: Path, *,
                          reason: str = "server stopped during the trial; "
                          "samples recovered from the node's recovery file",
                          skip: Collection[int] = ()) -> list[ImportReport]:
    """Import every ``run-<id>*.csv|npz`` in ``recovery_dir`` (see module docstring).

    Runs in ``skip`` (active in this server) are left for later.
    """
    reports: list[ImportReport] = []
    if not recovery_dir.is_dir():
        return reports
    done_dir = recovery_dir / "imported"
    for path in sorted(recovery_dir.iterdir()):
        m = _NAME.match(path.name)
        if not m or not path.is_file() or _NODE_FILE.match(path.name):
            continue
        run_id = int(m.group(1))
        if run_id in skip:
            continue
        try:
            columns, data, events = read_recovery_file(path)
            final, final_metrics = read_recovery_final(path)

            def _store(db: Any, columns: list[str] = columns, data: np.ndarray = data,
                       events: list[dict[str, Any]] = events, run_id: int = run_id,
                       fname: str = path.name, final: dict[str, Any] | None = final,
                       final_metrics: dict[str, Any] = final_metrics) -> int:
                run = crud.get_run(db, run_id)
                if run is None:
                    raise LookupError(f"run {run_id} is not in the database")
                had = crud.sample_step_count(db, run_id)
                added = crud.merge_samples(db, run_id, columns, data)
                crud.compact_samples(db, run_id)
                if (had == 0 or final is not None) and events:
                    crud.add_events(db, run_id, events)
                crud.add_events(db, run_id, [{"kind": "recovered", "detail": {
                    "file": fname, "rows_in_file": int(data.shape[0]),
                    "rows_added": int(added)}}])
                upd: dict[str, Any] = {}
                if run["status"] in crud.ACTIVE_STATUSES and final is not None:
                    upd.update(status=final["status"], metrics=final_metrics, progress=1.0,
                               incomplete_reason=final.get("incomplete_reason"),
                               ended=final.get("ended") or crud.utcnow())
                elif run["status"] in crud.ACTIVE_STATUSES:
                    upd.update(status="aborted", incomplete_reason=reason,
                               ended=run.get("ended") or crud.utcnow())
                elif added and run["status"] == "aborted":
                    upd["incomplete_reason"] = reason  # it was "no recovery file was found"
                if upd:
                    crud.update_run(db, run_id, **upd)
                return int(added)

            added = storage.write(_store)
            done_dir.mkdir(exist_ok=True)
            path.replace(done_dir / path.name)
            reports.append(ImportReport(str(path), run_id, int(data.shape[0]), added))
        except (ValueError, LookupError, OSError) as exc:
            log.error("recovery file %s not imported: %s", path, exc)
            reports.append(ImportReport(str(path), run_id, 0, 0, error=str(exc)))
    return reports
