"""SQLite storage engine: WAL, ONE writer thread that batches, readers on own connections.

Every write is a callable ``fn(db) -> T`` submitted to a queue; the writer thread runs
queued callables in one transaction per batch (each inside its own SAVEPOINT, so one
failing write does not roll back its neighbours) and commits at most every
``batch_interval_s`` (~100 ms), or as soon as the queue is empty when a submitted
write is *urgent* (an API request waiting for its answer). Readers open their own
connections (``PRAGMA query_only``), so reads never wait for the writer (WAL).

Example::

    >>> import tempfile, pathlib
    >>> from server.storage import Storage
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with Storage(d / "x.db") as st:
    ...     st.write(lambda db: db["t"].insert({"a": 1}).last_pk)
    ...     with st.reader() as db:
    ...         db.execute("select count(*) from t").fetchone()[0]
    1
    1
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import sqlite_utils

import migrations

__all__ = [
    "SAMPLE_CHUNK_ROWS",
    "Storage",
    "StorageClosedError",
    "StorageUnavailable",
    "decode_chunk",
    "encode_chunk",
    "utcnow",
]

log = logging.getLogger("encbilat.server.storage")
T = TypeVar("T")
SAMPLE_CHUNK_ROWS = 500


def utcnow() -> str:
    """Current UTC time as ISO 8601 with microseconds (sorts lexicographically)."""
    return datetime.now(UTC).isoformat(timespec="microseconds")


def encode_chunk(data: np.ndarray) -> bytes:
    """Little-endian float64, C order: the ``sample_chunks.data`` blob format."""
    return np.ascontiguousarray(data, dtype="<f8").tobytes()


def decode_chunk(blob: bytes, n_columns: int) -> np.ndarray:
    """Inverse of :func:`encode_chunk`; returns an ``(n, n_columns)`` float64 array."""
    arr = np.frombuffer(blob, dtype="<f8")
    if n_columns <= 0 or arr.size % n_columns:
        raise ValueError(
            f"sample chunk of {arr.size} values does not split into {n_columns} columns"
        )
    return arr.reshape(-1, n_columns)


class StorageClosedError(RuntimeError):
    """A write was submitted after :meth:`Storage.close`."""


class StorageUnavailable(RuntimeError):
    """The database cannot be written now (HTTP 503); the message says why."""


def _is_storage_fault(exc: BaseException) -> bool:
    """An error of the database file itself (worth retrying), not of one write's data."""
    return isinstance(exc, sqlite3.OperationalError)


@dataclass
class _Job:
    fn: Callable[[sqlite_utils.Database], Any]
    future: Future[Any] = field(default_factory=Future)
    urgent: bool = True
    durable: bool = False
    first_failure: float | None = None


def _connect(path: Path, *, readonly: bool) -> sqlite3.Connection:
    conn = sqlite3.connect(str(path), check_same_thread=False, timeout=30.0)
    conn.isolation_level = None  # explicit transactions only (BEGIN IMMEDIATE / atomic())
    conn.execute("PRAGMA busy_timeout = 30000")
    conn.execute("PRAGMA foreign_keys = ON")
    if readonly:
        conn.execute("PRAGMA query_only = ON")
    return conn


class Storage:
    """The database: migrations on :meth:`open`, one writer thread, many readers.

    Args:
        path: SQLite file (created if missing).
        batch_interval_s: longest time a non-urgent write waits before commit.
    """

    def __init__(self, path: str | Path, *, batch_interval_s: float = 0.1,
                 retry_s: float = 30.0) -> None:
        self.path = Path(path)
        self.batch_interval_s = float(batch_interval_s)
        self.retry_s = float(retry_s)
        self.error: str | None = None
        self.failed_batches = 0
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()
        self.batches_committed = 0

    # -- lifecycle -------------------------------------------------------------------
    def open(self) -> Storage:
        """Create the file, switch to WAL, apply pending migrations, start the writer."""
        with self._lock:
            if self._thread is not None:
                return self
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Owner-only, whatever the umask: the database holds every trial and the
            # token hashes. SQLite creates the -wal/-shm files with the main file's mode.
            os.close(os.open(self.path, os.O_CREAT | os.O_RDWR, 0o600))
            os.chmod(self.path, 0o600)
            conn = _connect(self.path, readonly=False)
            conn.execute("PRAGMA journal_mode = WAL")
            for extra in ("-wal", "-shm"):
                side = self.path.with_name(self.path.name + extra)
                if side.exists():
                    os.chmod(side, 0o600)
            conn.execute("PRAGMA synchronous = NORMAL")
            db = sqlite_utils.Database(conn)
            migrations.apply(db)
            self._thread = threading.Thread(
                target=self._writer_loop, args=(db,), name="encbilat-db-writer", daemon=True
            )
            self._thread.start()
        return self

    def close(self) -> None:
        """Flush every queued write, stop the writer thread, close its connection."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            thread = self._thread
        if thread is not None:
            self._queue.put(None)
            thread.join()

    def __enter__(self) -> Storage:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writes ----------------------------------------------------------------------
    def submit(
        self, fn: Callable[[sqlite_utils.Database], T], *, urgent: bool = True,
        durable: bool | None = None,
    ) -> Future[T]:
        """Queue ``fn(db)`` for the writer thread; the future holds its result.

        ``durable`` (default: ``not urgent``) keeps the write through a database fault
        and retries it for up to ``retry_s`` (see the module docstring).
        """
        if self._closed or self._thread is None:
            raise StorageClosedError(
                "storage is closed (or was never opened); call Storage.open() first"
            )
        job = _Job(fn, urgent=urgent, durable=(not urgent) if durable is None else durable)
        self._queue.put(job)
        return job.future

    def write(self, fn: Callable[[sqlite_utils.Database], T], *, timeout: float = 60.0,
              durable: bool = False) -> T:
        """Run ``fn(db)`` on the writer thread and wait for its result (or exception).

        Raises:
            StorageUnavailable: the database cannot be written (a durable write: not
                even after ``retry_s`` of retries).
        """
        if durable:
            timeout = max(timeout, self.retry_s + 30.0)
        return self.submit(fn, urgent=True, durable=durable).result(timeout=timeout)

    def flush(self, timeout: float = 60.0) -> None:
        """Wait until everything submitted so far is committed."""
        self.write(lambda db: None, timeout=timeout)

    def _writer_loop(self, db: sqlite_utils.Database) -> None:
        conn = db.conn
        stop = False
        while not stop:
            first = self._queue.get()
            if first is None:
                break
            batch = [first]
            deadline = time.monotonic() + self.batch_interval_s
            urgent = first.urgent
            while True:
                try:
                    item = self._queue.get_nowait() if urgent else self._queue.get(
                        timeout=max(0.0, deadline - time.monotonic())
                    )
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                    break
                batch.append(item)
                urgent = urgent or item.urgent
                if time.monotonic() >= deadline:
                    break
            self._run_batch(conn, db, batch)
        conn.close()

    def _run_batch(
        self, conn: sqlite3.Connection, db: sqlite_utils.Database, batch: list[_Job]
    ) -> None:
        backoff = 0.05
        while batch:
            fault = self._try_batch(conn, db, batch)
            if fault is None:
                return
            now = time.monotonic()
            self.failed_batches += 1
            self.error = f"database write failed: {fault}"
            log.error("database batch of %d writes failed (%s); durable writes are retried "
                      "for up to %.0f s", len(batch), fault, self.retry_s)
            keep = []
            for job in batch:
                if job.first_failure is None:
                    job.first_failure = now
                if job.durable and now - job.first_failure < self.retry_s and not self._closed:
                    keep.append(job)
                else:
                    reason = (f"{self.error} (retried for {now - job.first_failure:.1f} s)"
                              if job.durable else f"{self.error}; try again later")
                    job.future.set_exception(StorageUnavailable(reason))
            if not keep:
                return
            time.sleep(backoff)
            backoff = min(1.0, backoff * 2)
            # Writes queued meanwhile join the retry after the kept ones (order kept):
            # urgent ones get their answer (or their 503) within a second.
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    self._queue.put(None)  # close() after the retries end
                    break
                keep.append(item)
            batch = keep

    def _apply(self, job: _Job, db: sqlite_utils.Database) -> Any:
        """Run one write (the seam tests use to inject a database fault)."""
        return job.fn(db)

    def _try_batch(
        self, conn: sqlite3.Connection, db: sqlite_utils.Database, batch: list[_Job]
    ) -> BaseException | None:
        """One transaction for the batch; returns the database fault if it failed whole."""
        results: list[tuple[_Job, Any, BaseException | None]] = []
        try:
            conn.execute("BEGIN IMMEDIATE")
            for i, job in enumerate(batch):
                conn.execute(f"SAVEPOINT w{i}")
                try:
                    res = self._apply(job, db)
                except BaseException as exc:
                    if _is_storage_fault(exc):
                        raise  # the file, not this write: roll the whole batch back
                    conn.execute(f"ROLLBACK TO w{i}")
                    conn.execute(f"RELEASE w{i}")
                    results.append((job, None, exc))
                else:
                    conn.execute(f"RELEASE w{i}")
                    results.append((job, res, None))
            conn.execute("COMMIT")
            self.batches_committed += 1
            if self.error is not None:  # before any future resolves: callers see it clear
                log.warning("database writes go through again")
                self.error = None
        except sqlite3.Error as exc:
            with contextlib.suppress(sqlite3.Error):
                conn.execute("ROLLBACK")
            if _is_storage_fault(exc):
                return exc
            log.exception("database batch of %d writes failed", len(batch))
            for job in batch:
                if not job.future.done():
                    job.future.set_exception(exc)
            return None
        for job, res, exc in results:
            if exc is not None:
                job.future.set_exception(exc)
            else:
                job.future.set_result(res)
        return None

    # -- reads -----------------------------------------------------------------------
    @contextlib.contextmanager
    def reader(self) -> Iterator[sqlite_utils.Database]:
        """A read-only connection of its own (closed on exit)."""
        conn = _connect(self.path, readonly=True)
        try:
            yield sqlite_utils.Database(conn)
        finally:
            conn.close()

    def size_bytes(self) -> int:
        """Database file size including the WAL."""
        total = 0
        for suffix in ("", "-wal"):
            p = Path(str(self.path) + suffix)
            if p.exists():
                total += p.stat().st_size
        return total
