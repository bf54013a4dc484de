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


@dataclass
class _Job:
    fn: Callable[[sqlite_utils.Database], Any]
    future: Future[Any] = field(default_factory=Future)
    urgent: bool = True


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

    def __init__(self, path: str | Path, *, batch_interval_s: float = 0.1) -> None:
        self.path = Path(path)
        self.batch_interval_s = float(batch_interval_s)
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
        self, fn: Callable[[sqlite_utils.Database], T], *, urgent: bool = True
    ) -> Future[T]:
        """Queue ``fn(db)`` for the writer thread; the future holds its result."""
        if self._closed or self._thread is None:
            raise StorageClosedError(
                "storage is closed (or was never opened); call Storage.open() first"
            )
        job = _Job(fn, urgent=urgent)
        self._queue.put(job)
        return job.future

    def write(self, fn: Callable[[sqlite_utils.Database], T], *, timeout: float = 60.0) -> T:
        """Run ``fn(db)`` on the writer thread and wait for its result (or exception)."""
        return self.submit(fn, urgent=True).result(timeout=timeout)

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
        results: list[tuple[_Job, Any, BaseException | None]] = []
        try:
            conn.execute("BEGIN IMMEDIATE")
            for i, job in enumerate(batch):
                conn.execute(f"SAVEPOINT w{i}")
                try:
                    res = job.fn(db)
                except BaseException as exc:
                    conn.execute(f"ROLLBACK TO w{i}")
                    conn.execute(f"RELEASE w{i}")
                    results.append((job, None, exc))
                else:
                    conn.execute(f"RELEASE w{i}")
                    results.append((job, res, None))
            conn.execute("COMMIT")
            self.batches_committed += 1
        except sqlite3.Error as exc:
            log.exception("database batch of %d writes failed", len(batch))
            with contextlib.suppress(sqlite3.Error):
                conn.execute("ROLLBACK")
            for job in batch:
                if not job.future.done():
                    job.future.set_exception(exc)
            return
        for job, res, exc in results:
            if exc is not None:
                job.future.set_exception(exc)
            else:
                job.future.set_result(res)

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
