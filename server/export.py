"""Sample exports (JSON, CSV, NPZ, Parquet, Arrow IPC) formatted in worker processes.

Why processes: formatting 10⁵ rows × 50 columns is CPU work; in the server process it
would hold the GIL and stall every other request (and, on a 2-core machine, compete
with the real-time nodes at equal priority). Here the server process only plans an
export (which stored chunks it covers, in slices of at most ``chunk_bytes`` of raw
float64) and the worker processes — a bounded pool, started lazily, at a lower CPU
priority (``nice``) — read the slices straight from SQLite and encode them:

* JSON / CSV / Arrow: one task per slice; the response streams the slices in order as
  they are encoded, with at most ``workers`` (default 2) of a request's tasks queued or
  running at a time: one export uses every worker, a request holds at most that many
  slices (its memory bound), and concurrent exports share the pool fairly.
* Parquet / NPZ / ``buckets=N``: one task writes a spool file (Parquet one row group per
  slice; NPZ needs whole columns, so its selection is refused above ``max_bytes``).

Number formats: JSON and CSV values are the shortest decimal strings that parse back to
the same float64 (orjson's ryu, as Python's ``repr``); CSV writes ``nan``, ``inf``,
``-inf``; JSON writes ``null`` for all three (JSON has no non-finite numbers). Parquet,
Arrow and NPZ carry the float64 bits as stored.

Decimation ``every=n`` keeps the rows whose step index (counted from the run's first
stored row) is a multiple of n, so decimated windows of one run line up. ``buckets=N``
gives a min/max envelope: two rows per non-empty time bucket (the bucket's first time
with each column's minimum, then its last time with each column's maximum).

Columnar files carry the run in their schema metadata: ``encbilat.run`` (id, scenario,
mode, group, status, outcome, ...), ``encbilat.config``, ``encbilat.outcome``,
``encbilat.units`` (column -> unit) and ``encbilat.query`` (window, decimation,
columns), all JSON; each field also has ``unit`` metadata.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import shutil
import sqlite3
import tempfile
import threading
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from encbilat.record import column_meta
from server import crud

log = logging.getLogger(__name__)

__all__ = [
    "EXPORT_FORMATS",
    "MEDIA_TYPES",
    "ExportError",
    "ExportPlan",
    "Exporter",
    "column_units",
    "csv_header",
    "plan_export",
    "unit_of",
]

Format = Literal["json", "csv", "npz", "parquet", "arrow"]
EXPORT_FORMATS: tuple[str, ...] = ("json", "csv", "npz", "parquet", "arrow")
MEDIA_TYPES: dict[str, str] = {
    "json": "application/json",
    "csv": "text/csv",
    "npz": "application/octet-stream",
    "parquet": "application/vnd.apache.parquet",
    "arrow": "application/vnd.apache.arrow.stream",
}
#: formats written to a spool file by one task (the others stream slice by slice)
FILE_FORMATS = frozenset({"npz", "parquet"})
#: end-of-stream marker of the Arrow IPC stream format (continuation token, length 0)
ARROW_EOS = b"\xff\xff\xff\xff\x00\x00\x00\x00"


class ExportError(Exception):
    """An export request that cannot be served; ``status`` is the HTTP code to answer."""

    def __init__(self, status: int, detail: str) -> None:
        self.status, self.detail = status, detail
        super().__init__(detail)


# -- units ----------------------------------------------------------------------------
def column_units(columns: Sequence[str]) -> dict[str, str]:
    """``{column: unit}`` from the shared column table (``""`` for flags, counters and
    unknown names; units as stored: SI, ms, °)."""
    return {m["name"]: str(m.get("unit") or "") for m in column_meta(list(columns))}


def unit_of(column: str) -> str:
    """Unit of one record column as stored (see :func:`column_units`)."""
    return column_units([column])[column]


def csv_header(columns: Sequence[str], *, units: bool = True) -> list[str]:
    """CSV column names: ``name [unit]`` (``t [s]``, ``theta_l_yaw [rad]``), the bare
    name for a column without a unit (``step``); bare names only with ``units=False``.

    One header line, so ``pandas.read_csv`` and ``numpy.genfromtxt(names=True)`` read
    the file unchanged (genfromtxt turns ``theta_l_yaw [rad]`` into ``theta_l_yaw_rad``).
    """
    if not units:
        return list(columns)
    u = column_units(columns)
    return [f"{c} [{u[c]}]" if u[c] else c for c in columns]


# -- the plan (server process) ---------------------------------------------------------
@dataclass(frozen=True)
class Slice:
    """Stored chunks of one run, consecutive in step order, and what to keep.

    A slice is a range of first steps (``step0`` from ``lo`` to ``hi``, both included)
    within the request's time window (``where``/``params``, from
    :func:`server.crud.sample_window`): the worker reads it with one range scan of the
    ``(run_id, step0)`` index, whatever order the chunks were stored in (a gap the final
    merge filled has a later chunk number than the steps after it).
    """

    db_path: str
    run_id: int
    n_cols: int
    sel: tuple[int, ...]
    ti: int
    t0: float | None
    t1: float | None
    every: int
    where: str
    params: tuple[Any, ...]
    lo: int
    hi: int
    rows: int  # rows stored in the slice's chunks (before the exact window and every)


@dataclass
class ExportPlan:
    """What one export request reads: its columns, slices and file metadata."""

    run_id: int
    format: str
    columns: list[str]
    slices: list[Slice]
    rows_upper: int  # rows in the overlapping chunks (before the exact window and every)
    buckets: int | None
    metadata: dict[str, str] = field(default_factory=dict)
    units: bool = True  # CSV header names carry units (``t [s]``)

    @property
    def filename(self) -> str:
        """Download name, e.g. ``run-7.parquet``."""
        return f"run-{self.run_id}.{self.format}"


def _run_metadata(run: dict[str, Any], columns: list[str], query: dict[str, Any]
                  ) -> dict[str, str]:
    outcome = run.get("outcome") or run.get("status")
    summary = {k: run.get(k) for k in ("id", "kind", "scenario", "mode", "group", "period_s",
                                       "duration_s", "status", "created", "operator",
                                       "n_samples", "tags", "incomplete_reason",
                                       "fault_summary")}
    summary["outcome"] = outcome
    return {
        "encbilat.run": json.dumps(summary, default=str),
        "encbilat.config": json.dumps(run.get("config") or {}, default=str),
        "encbilat.outcome": json.dumps(outcome),
        "encbilat.units": json.dumps(column_units(columns), ensure_ascii=False),
        "encbilat.query": json.dumps(query),
    }


def plan_export(db: Any, db_path: str | Path, run_id: int, *, format: str = "json",
                t0: float | None = None, t1: float | None = None, every: int = 1,
                buckets: int | None = None, columns: Sequence[str] | None = None,
                chunk_bytes: int = 8 << 20, max_bytes: int = 512 << 20,
                units: bool = True) -> ExportPlan:
    """Validate a request against the stored run and split it into slices.

    ``units``: the CSV header's names carry units (:func:`csv_header`).

    ``db`` is a reader (sqlite-utils database); the run row and the chunk index are
    read here, the sample data only by the workers.

    Raises:
        ExportError: unknown run (404), unknown columns or a bad window (422), an
            in-memory format over ``max_bytes`` (413).
    """

    if format not in EXPORT_FORMATS:
        raise ExportError(422, f"format={format!r}; expected one of {list(EXPORT_FORMATS)}")
    if t0 is not None and t1 is not None and t1 < t0:
        raise ExportError(422, f"t1={t1} is before t0={t0}; expected t0 <= t1")
    if buckets is not None and every != 1:
        raise ExportError(422, "use either every=n or buckets=N, not both")
    run = crud.get_run(db, run_id)
    if run is None:
        raise ExportError(404, f"run {run_id} not found")
    all_cols = list(run["sample_columns"])
    wanted = list(columns) if columns else None
    if wanted:
        missing = [w for w in wanted if w not in all_cols]
        if missing and all_cols:  # no samples yet (queued, starting): nothing to check
            raise ExportError(422, f"unknown columns {missing}; this run has {all_cols}")
        if "t" not in wanted:
            wanted = ["t", *wanted]
        wanted = list(dict.fromkeys(wanted))  # a column asked twice is exported once
    query = {"t0": t0, "t1": t1, "every": every, "buckets": buckets, "columns": wanted}
    if not all_cols:
        out_cols = wanted or ["t"]
        return ExportPlan(run_id, format, out_cols, [], 0, buckets,
                          _run_metadata(run, out_cols, query), units)
    sel = tuple(all_cols.index(w) for w in wanted) if wanted else tuple(range(len(all_cols)))
    out_cols = [all_cols[i] for i in sel]
    where, params = crud.sample_window(run_id, t0, t1)
    slice_rows = max(1, chunk_bytes // (8 * len(all_cols)))
    # Cut the window into slices of about slice_rows rows, inside SQLite: the chunks
    # grouped by first step (never split across slices), then by the rows before them.
    # No Python work per chunk: a real-time run stores thousands of small chunks.
    groups = db.execute(
        "WITH s AS (SELECT step0, sum(n) AS n FROM sample_chunks WHERE " + where  # noqa: S608
        + " GROUP BY step0), c AS (SELECT step0, n, sum(n) OVER (ORDER BY step0 ROWS "
        "UNBOUNDED PRECEDING) - n AS before FROM s) SELECT min(step0), max(step0), sum(n) "
        "FROM c GROUP BY before / ? ORDER BY 1", [*params, slice_rows]).fetchall()
    slices = [Slice(str(db_path), run_id, len(all_cols), sel, all_cols.index("t"), t0, t1,
                    every, where, tuple(params), int(lo), int(hi), int(n))
              for lo, hi, n in groups]
    total = sum(sl.rows for sl in slices)
    if format == "npz" and buckets is None:
        need = -(-total // every) * len(sel) * 8
        if need > max_bytes:
            raise ExportError(413, (
                f"this selection is {need / 2**20:.2f} MiB of samples, more than the "
                f"{max_bytes / 2**20:.2f} MiB an in-memory npz export may hold "
                "(export_max_bytes); use format=parquet or format=arrow (streamed), or "
                "narrow it with t0/t1, columns or every"))
    return ExportPlan(run_id, format, out_cols, slices, total, buckets,
                      _run_metadata(run, out_cols, query), units)


# -- the workers ------------------------------------------------------------------------
_CONNS: dict[str, sqlite3.Connection] = {}
_MMAP_BYTES = 1 << 30


def _worker_init(nice: int) -> None:
    # exports are background work: let the API and the real-time nodes go first
    if nice and hasattr(os, "nice"):
        with contextlib.suppress(OSError):
            os.nice(nice)


def _conn(db_path: str) -> sqlite3.Connection:
    conn = _CONNS.get(db_path)
    if conn is None:
        conn = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=30.0,
                               check_same_thread=False)
        conn.execute("PRAGMA query_only = ON")
        # blobs straight from the mapped file, not copied through the page cache: half
        # the read time of a large export (measured: 85 MB of chunks 0.17 s -> 0.08 s)
        conn.execute(f"PRAGMA mmap_size = {_MMAP_BYTES}")
        _CONNS[db_path] = conn
    return conn


def _fetch(s: Slice) -> list[tuple[int, int, bytes]]:
    """``(step0, n, data)`` of the slice's chunks in step order: one index range scan."""
    return _conn(s.db_path).execute(
        "SELECT step0, n, data FROM sample_chunks WHERE " + s.where  # noqa: S608
        + " AND step0 >= ? AND step0 <= ? ORDER BY step0, chunk",
        (*s.params, s.lo, s.hi)).fetchall()


def _keep(s: Slice, t: np.ndarray, steps: np.ndarray | None) -> np.ndarray | None:
    """Mask of the rows in the exact window and on the decimation grid (None: all)."""
    keep: np.ndarray | None = None
    if s.t0 is not None or s.t1 is not None:
        keep = np.ones(t.shape, bool)
        if s.t0 is not None:
            keep &= t >= s.t0
        if s.t1 is not None:
            keep &= t <= s.t1
    if s.every > 1:
        assert steps is not None
        on = steps % s.every == 0
        keep = on if keep is None else keep & on
    return keep


#: average rows per chunk from which column-major reads copy chunk by chunk (fewer,
#: cache-sized copies); below it one joined buffer is cheaper than a Python loop
_PER_CHUNK_ROWS = 32


def read_slice(s: Slice, *, columnar: bool = False) -> np.ndarray:
    """The slice's rows in the window, decimated, with the selected columns (float64).

    Rows × columns (C order) by default; with ``columnar`` columns × rows, each column
    contiguous (what Arrow and Parquet take without a copy).
    """
    rows = _fetch(s)
    k = len(s.sel)
    if not rows:
        return np.empty((k, 0) if columnar else (0, k))
    full = s.sel == tuple(range(s.n_cols))
    sel = list(s.sel)
    total = sum(r[1] for r in rows)
    if columnar and total >= _PER_CHUNK_ROWS * len(rows):
        # transpose chunk by chunk straight into the output: no joined copy of the slice
        out = np.empty((k, total))
        pos = 0
        for step0, n, blob in rows:
            a = np.frombuffer(blob, dtype="<f8").reshape(n, s.n_cols)
            keep = _keep(s, a[:, s.ti], np.arange(step0, step0 + n) if s.every > 1 else None)
            if keep is not None:
                a = a[keep]
            m = a.shape[0]
            out[:, pos:pos + m] = (a if full else a[:, sel]).T
            pos += m
        return out[:, :pos]
    arr = np.frombuffer(b"".join(r[2] for r in rows), dtype="<f8").reshape(-1, s.n_cols)
    steps = None
    if s.every > 1:  # each chunk's steps, without a Python loop over the chunks
        ns = np.fromiter((r[1] for r in rows), np.int64, len(rows))
        step0s = np.fromiter((r[0] for r in rows), np.int64, len(rows))
        steps = np.arange(total, dtype=np.int64) + np.repeat(step0s - (np.cumsum(ns) - ns), ns)
    keep = _keep(s, arr[:, s.ti], steps)
    if keep is not None:
        arr = arr[keep]
    if not full:
        arr = arr[:, sel]
    if columnar:
        return np.ascontiguousarray(arr.T, dtype=np.float64)
    return np.ascontiguousarray(arr, dtype=np.float64)


def _read_ahead(slices: Sequence[Slice], *, columnar: bool = False) -> Iterator[np.ndarray]:
    """``read_slice`` of each slice, the next one read in a thread while this one is
    being encoded (SQLite, numpy copies and pyarrow release the GIL: two cores)."""
    if len(slices) < 2:
        yield from (read_slice(s, columnar=columnar) for s in slices)
        return
    with ThreadPoolExecutor(1, thread_name_prefix="export-read") as pool:
        nxt = pool.submit(read_slice, slices[0], columnar=columnar)
        for i in range(len(slices)):
            arr = nxt.result()
            if i + 1 < len(slices):
                nxt = pool.submit(read_slice, slices[i + 1], columnar=columnar)
            yield arr


def _envelope(slices: Sequence[Slice], buckets: int, n_out: int) -> np.ndarray:
    """Min/max envelope over all slices (``n_out`` columns), one slice at a time."""
    first = last = None
    for s in slices:  # the window's first and last time (the bucket edges)
        a = read_slice(s)
        if a.shape[0]:
            first = a
            break
    if first is None:
        return np.empty((0, n_out))
    for s in reversed(slices):
        a = read_slice(s)
        if a.shape[0]:
            last = a
            break
    assert last is not None
    ti = slices[0].sel.index(slices[0].ti)
    k = first.shape[1]
    edges = np.linspace(first[0, ti], last[-1, ti], buckets + 1)
    mins = np.full((buckets, k), np.nan)
    maxs = np.full((buckets, k), np.nan)
    t_first = np.full(buckets, np.nan)
    t_last = np.full(buckets, np.nan)
    seen = np.zeros(buckets, bool)
    raw: list[np.ndarray] | None = []  # kept while the window has at most 2N rows
    n_raw = 0
    for arr in _read_ahead(slices):
        if not arr.shape[0]:
            continue
        if raw is not None:
            n_raw += arr.shape[0]
            if n_raw <= 2 * buckets:
                raw.append(arr)
            else:
                raw = None
        t = arr[:, ti]
        idx = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, buckets - 1)
        starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
        ends = np.r_[starts[1:], arr.shape[0]]
        b = idx[starts]
        with np.errstate(invalid="ignore"):
            gmin = np.fmin.reduceat(arr, starts, axis=0)
            gmax = np.fmax.reduceat(arr, starts, axis=0)
        # a bucket can span slices (and, with unsorted t, recur): merge, never overwrite
        np.fmin.at(mins, b, gmin)
        np.fmax.at(maxs, b, gmax)
        new = ~seen[b]
        t_first[b[new]] = t[starts[new]]
        t_last[b] = t[ends - 1]
        seen[b] = True
    if raw is not None:
        return np.concatenate(raw)
    out = np.empty((2 * int(seen.sum()), k))
    out[0::2], out[1::2] = mins[seen], maxs[seen]
    out[0::2, ti] = t_first[seen]
    out[1::2, ti] = t_last[seen]
    return out


def _csv_body(arr: np.ndarray) -> bytes:
    """Rows as CSV lines: shortest round-trip floats, ``nan``/``inf``/``-inf``.

    The result keeps orjson's outer ``[[`` and ``]]`` (cutting them would copy the
    whole body once more); :class:`Framer` sends the inside and the final newline.
    """
    import orjson

    if not arr.shape[0]:
        return b""
    text = orjson.dumps(arr, option=orjson.OPT_SERIALIZE_NUMPY).replace(b"],[", b"\n")
    bad = ~np.isfinite(arr)
    if bad.any():
        # orjson writes every non-finite value as null, in row-major order; put the
        # right token back at each one
        vals = arr[bad]
        if np.isnan(vals).all():
            text = text.replace(b"null", b"nan")
        else:
            parts = text.split(b"null")
            tokens = [b"nan" if np.isnan(v) else (b"inf" if v > 0 else b"-inf")
                      for v in vals.tolist()]
            out = [parts[0]]
            for tok, part in zip(tokens, parts[1:]):
                out += (tok, part)
            text = b"".join(out)
    return text


def _json_body(arr: np.ndarray) -> bytes:
    """Rows as a JSON list of lists (``[[..],[..]]``), non-finite as ``null``;
    :class:`Framer` sends the inside."""
    import orjson

    if not arr.shape[0]:
        return b""
    return orjson.dumps(arr, option=orjson.OPT_SERIALIZE_NUMPY)


def arrow_schema(columns: Sequence[str], metadata: dict[str, str]) -> Any:
    """The Arrow schema of an export: float64 fields with ``unit`` metadata."""
    import pyarrow as pa

    units = column_units(columns)
    return pa.schema([pa.field(c, pa.float64(), nullable=False,
                               metadata={"unit": units[c]}) for c in columns],
                     metadata=metadata)


def _record_batch(cols: np.ndarray, schema: Any) -> Any:
    """A record batch of columns × rows (each row of ``cols`` contiguous: zero-copy)."""
    import pyarrow as pa

    return pa.RecordBatch.from_arrays([pa.array(c) for c in cols], schema=schema)


def encode_slice(s: Slice, fmt: str, columns: Sequence[str], metadata: dict[str, str]
                 ) -> bytes:
    """Worker task: one slice as CSV lines, JSON rows or an Arrow IPC batch message."""
    if fmt == "arrow":
        cols = read_slice(s, columnar=True)
        if not cols.shape[1]:
            return b""
        batch = _record_batch(cols, arrow_schema(columns, metadata))
        return bytes(batch.serialize())
    arr = read_slice(s)
    if fmt == "csv":
        return _csv_body(arr)
    if fmt == "json":
        return _json_body(arr)
    raise ValueError(f"slice encoding of {fmt!r} is not streamed")


def _inner(fmt: str, b: bytes) -> list[bytes | memoryview]:
    """The wire bytes of one non-empty encoded body (views, no copies): CSV lines
    without orjson's outer brackets plus a newline, JSON rows without the list's
    brackets (the separating comma is the framer's), an Arrow batch message as is."""
    if fmt == "csv":
        return [memoryview(b)[2:-2], b"\n"]
    if fmt == "json":
        return [memoryview(b)[1:-1]]
    return [b]


def encode_slice_to(path: str, s: Slice, fmt: str, columns: Sequence[str],
                    metadata: dict[str, str]) -> int:
    """Worker task: :func:`encode_slice`'s wire bytes written to ``path``; their length.

    The server streams the file: a result through the pool's pipe would be received
    and unpickled (three copies of up to 20 MB) by a thread holding the server's GIL.
    """
    b = encode_slice(s, fmt, columns, metadata)
    n = 0
    with open(path, "wb") as fh:
        if b:
            for part in _inner(fmt, b):
                n += fh.write(part)
    return n


def encode_whole(plan: ExportPlan, path: str | None) -> bytes | None:
    """Worker task: the whole export in one go (files, envelopes).

    Parquet and NPZ are written to ``path`` (Parquet one row group per slice, so memory
    stays at one slice); with ``plan.buckets`` the envelope is built first and encoded
    in the requested format (returned as bytes unless it is a file format).
    """
    fmt, cols = plan.format, plan.columns
    env = (_envelope(plan.slices, plan.buckets, len(cols)) if plan.buckets is not None
           else None)
    if fmt == "parquet":
        import pyarrow.parquet as pq

        schema = arrow_schema(cols, plan.metadata)
        assert path is not None
        with pq.ParquetWriter(path, schema, compression="snappy", use_dictionary=False,
                              write_statistics=True) as w:
            parts = ([np.ascontiguousarray(env.T)] if env is not None
                     else _read_ahead(plan.slices, columnar=True))
            wrote = False
            for c in parts:
                if c.shape[1]:
                    w.write_batch(_record_batch(c, schema))
                    wrote = True
            if not wrote:
                w.write_batch(_record_batch(np.empty((len(cols), 0)), schema))
        return None
    if fmt == "npz":
        assert path is not None
        if env is None:
            parts = list(_read_ahead(plan.slices))
            env = np.concatenate(parts) if parts else np.empty((0, len(cols)))
        with open(path, "wb") as fh:
            np.savez(fh, columns=np.array(cols, dtype=str),
                     __run__=np.array(plan.metadata.get("encbilat.run", "{}")),
                     **{c: env[:, i] for i, c in enumerate(cols)})
        return None
    assert env is not None, "streamed formats without buckets go slice by slice"
    if fmt == "csv":
        return _csv_body(env)
    if fmt == "json":
        return _json_body(env)
    if not env.shape[0]:
        return b""
    return bytes(_record_batch(np.ascontiguousarray(env.T),
                               arrow_schema(cols, plan.metadata)).serialize())


def _ping() -> int:
    return os.getpid()


# -- the pool (server process) ---------------------------------------------------------
_SHM = "/dev/shm"  # noqa: S108 - only a private mkdtemp directory is made in it
_IO_THREADS = 4
#: bytes per event-loop send of a spooled body: one send never holds the loop long
SEND_PIECE = 1 << 20


class Exporter:
    """A bounded pool of export worker processes (started on first use).

    Args:
        workers: worker processes (at most this many exports are encoding at once;
            others wait their turn slice by slice).
        nice: CPU niceness added in the workers (0 = same priority as the server).
        spool_dir: where Parquet/NPZ files are written before they are sent (a private
            temporary directory by default, removed on :meth:`close`).
    """

    def __init__(self, workers: int = 2, *, nice: int = 10,
                 spool_dir: str | Path | None = None) -> None:
        self.workers, self.nice = workers, nice
        self._spool_arg = spool_dir
        self._spool: Path | None = None
        self._shm: Path | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._io: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                # spawn, not fork: the server process has threads (writer, uvicorn, nodes)
                self._pool = ProcessPoolExecutor(
                    self.workers, mp_context=multiprocessing.get_context("spawn"),
                    initializer=_worker_init, initargs=(self.nice,))
            return self._pool

    def submit(self, fn: Any, *args: Any) -> Future[Any]:
        """Run ``fn(*args)`` in a worker; a dead pool is replaced once."""
        try:
            return self._executor().submit(fn, *args)
        except BrokenProcessPool:
            log.warning("export worker pool broke (a worker died); starting a new one")
            with self._lock:
                self._pool = None
            return self._executor().submit(fn, *args)

    def spool_path(self, suffix: str, *, small: bool = False) -> str:
        """A new private file (mode 0600) in the spool directory for one export.

        ``small``: one slice's body (bounded by ``export_chunk_bytes``, deleted once
        sent), kept in memory (``/dev/shm``) where there is one; whole files (Parquet,
        NPZ: up to the whole run) go to the spool directory on disk.
        """
        with self._lock:
            if self._spool is None:
                if self._spool_arg is not None:
                    self._spool = Path(self._spool_arg)
                    self._spool.mkdir(parents=True, exist_ok=True)
                else:
                    self._spool = Path(tempfile.mkdtemp(prefix="encbilat-export-"))
            where = self._spool
            if small and self._spool_arg is None and os.path.isdir(_SHM):
                if self._shm is None:
                    try:
                        self._shm = Path(tempfile.mkdtemp(prefix="encbilat-export-",
                                                          dir=_SHM))
                    except OSError:
                        self._shm = self._spool
                where = self._shm
        fd, path = tempfile.mkstemp(dir=where, suffix=suffix)
        os.close(fd)
        return path

    def io(self) -> ThreadPoolExecutor:
        """Threads that read spooled bodies for the event loop (not the app's
        threadpool: 20 exports reading must not queue the API's sync handlers)."""
        with self._lock:
            if self._io is None:
                self._io = ThreadPoolExecutor(_IO_THREADS, thread_name_prefix="export-io")
            return self._io

    def warm(self) -> None:
        """Start every worker now (the first export otherwise pays the start-up)."""
        futs = [self.submit(_ping) for _ in range(self.workers)]
        for f in futs:
            f.result(timeout=60)

    def close(self) -> None:
        """Stop the workers (queued tasks are cancelled) and remove the spool directory."""
        with self._lock:
            pool, self._pool = self._pool, None
            io, self._io = self._io, None
            spool, self._spool = self._spool, None
            shm, self._shm = self._shm, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if io is not None:
            io.shutdown(wait=True, cancel_futures=True)
        if spool is not None and self._spool_arg is None:
            shutil.rmtree(spool, ignore_errors=True)
        if shm is not None and shm != spool:
            shutil.rmtree(shm, ignore_errors=True)


def iter_local(plan: ExportPlan) -> Iterator[bytes]:
    """The export's bytes computed in this process (tests, tools without a pool)."""
    if plan.format in FILE_FORMATS:
        fd, path = tempfile.mkstemp(suffix="." + plan.format)
        os.close(fd)
        try:
            encode_whole(plan, path)
            yield Path(path).read_bytes()
        finally:
            os.unlink(path)
        return
    yield from _frame(plan, (encode_whole(plan, None) if plan.buckets is not None
                             else encode_slice(s, plan.format, plan.columns, plan.metadata)
                             for s in plan.slices))


class Framer:
    """Header, separators and footer around the encoded bodies of a streamed format."""

    def __init__(self, plan: ExportPlan) -> None:
        if plan.format not in ("csv", "json", "arrow"):
            raise ValueError(f"{plan.format!r} is not a streamed format")
        self.plan = plan
        self._first = True

    def head(self) -> bytes:
        """What comes before the first body."""
        p = self.plan
        if p.format == "csv":
            return (",".join(csv_header(p.columns, units=p.units)) + "\n").encode()
        if p.format == "json":
            import orjson

            return (b'{"run_id":' + str(p.run_id).encode() + b',"columns":'
                    + orjson.dumps(p.columns) + b',"rows":[')
        return bytes(arrow_schema(p.columns, p.metadata).serialize())

    def body(self, b: bytes) -> list[bytes | memoryview]:
        """The wire chunks of one encoded body (views into it, no copies): CSV lines
        without orjson's brackets plus a newline; JSON rows with a separating comma."""
        if not b:
            return []
        return [*self.separator(), *_inner(self.plan.format, b)]

    def separator(self) -> list[bytes]:
        """What goes before the next non-empty body (a comma between JSON bodies)."""
        first, self._first = self._first, False
        return [b","] if self.plan.format == "json" and not first else []

    def tail(self) -> bytes:
        """What comes after the last body."""
        return {"csv": b"", "json": b"]}", "arrow": ARROW_EOS}[self.plan.format]


def _frame(plan: ExportPlan, bodies: Iterator[bytes | None]) -> Iterator[bytes]:
    f = Framer(plan)
    yield f.head()
    for b in bodies:
        if b:
            yield from (bytes(x) for x in f.body(b))
    yield f.tail()
