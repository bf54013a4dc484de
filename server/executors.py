"""Where batch trials run: the embedded local process pool, or a Dask distributed cluster.

The supervisor asks an executor to ``launch(run_id, config)`` and gets back a
process-like handle and a pipe-like connection that speak :mod:`server.worker`'s
protocol (``("progress", f)``, ``("result", payload)``, ``("error", msg)`` in;
``"stop"`` and ``"ack"`` out), so the supervisor's monitor is the same for both.

- :class:`LocalPoolExecutor` (default): one spawned process per trial on this machine,
  at most ``batch_workers`` at once.
- :class:`DaskExecutor` (setting ``batch_cluster``): the trial runs as one task on a
  Dask worker that imports encbilat from the same pinned install. What crosses the
  wire: the validated trial config (scenario, mode, group, period, γ, seed, f̂
  coefficients) to the worker, and the record (columns, samples, metrics, events,
  public-key fingerprints) back. ElGamal key pairs are generated inside the task and
  never leave the worker. The server alone writes SQLite. The task key is
  ``encbilat-run-<id>``, so the scheduler holds one task per run: if a worker dies the
  scheduler reruns the task elsewhere and the server still gets one result per run.

Example::

    >>> ex = LocalPoolExecutor("server.trials:EncbilatTrialBackend", workers=2,
    ...                        recovery_dir=Path("recovery"))
    >>> ex.capacity(), ex.describe()["kind"]
    (2, 'local')
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Protocol

import encbilat
from encbilat import __version__ as _VERSION
from server.trials import load_backend
from server.worker import worker_main

__all__ = ["PROGRESS_TOPIC", "DaskExecutor", "Executor", "LocalPoolExecutor",
           "make_executor", "run_trial_task"]

log = logging.getLogger("encbilat.server.executors")

PROGRESS_TOPIC = "encbilat-trial-progress"
"""Dask event topic on which tasks report ``{"run_id", "progress", "worker"}``."""


class Executor(Protocol):
    """Runs batch trials; see the module docstring."""

    def capacity(self) -> int:
        """How many trials may run at once now (at least 1)."""
        ...

    def launch(self, run_id: int, config: dict[str, Any]) -> tuple[Any, Any]:
        """Start one trial; return ``(process-like, connection-like)``."""
        ...

    def describe(self) -> dict[str, Any]:
        """Kind and size for ``GET /status``."""
        ...

    def close(self) -> None:
        """Release resources (connections to a cluster)."""
        ...


class LocalPoolExecutor:
    """One spawned worker process per trial (:func:`server.worker.worker_main`)."""

    def __init__(self, backend_spec: str, *, workers: int, recovery_dir: Path) -> None:
        self.backend_spec, self.workers = backend_spec, int(workers)
        self.recovery_dir = Path(recovery_dir)
        self._ctx = mp.get_context("spawn")

    def capacity(self) -> int:
        """The ``batch_workers`` setting."""
        return self.workers

    def launch(self, run_id: int, config: dict[str, Any]) -> tuple[Any, Any]:
        """Spawn the worker process; its pipe end is the connection."""
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=worker_main, name=f"encbilat-trial-{run_id}", daemon=True,
            args=(child, self.backend_spec, run_id, config, str(self.recovery_dir)))
        proc.start()
        child.close()
        return proc, parent

    def describe(self) -> dict[str, Any]:
        """``{"kind": "local", "workers": n}``."""
        return {"kind": "local", "workers": self.workers}

    def close(self) -> None:
        """Nothing to release."""


# -- Dask ------------------------------------------------------------------------------
def run_trial_task(backend_spec: str, run_id: int, config: dict[str, Any]) -> dict[str, Any]:
    """The Dask task: run one trial on this worker and return its record.

    Progress goes out as worker events (:data:`PROGRESS_TOPIC`); a stop request arrives
    as the distributed ``Event("encbilat-stop-<run id>")``, so a stopped trial still
    returns the record so far, like the local pool.
    """
    from distributed import Event, get_worker


    worker = get_worker()
    stop = threading.Event()
    done = threading.Event()
    stop_event = Event(f"encbilat-stop-{run_id}")

    def watch() -> None:
        while not done.is_set():
            try:
                if stop_event.wait(0.5):
                    stop.set()
                    return
            except Exception:  # the scheduler went away: finish the trial anyway
                return

    threading.Thread(target=watch, name=f"encbilat-stop-watch-{run_id}", daemon=True).start()
    last = [0.0]

    def progress(fraction: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.2 or fraction >= 1.0:
            last[0] = now
            try:
                worker.log_event(PROGRESS_TOPIC, {"run_id": run_id, "progress": float(fraction),
                                                  "worker": worker.address})
            except Exception:  # progress is best effort; the record is what matters
                log.debug("progress event for run %d not sent", run_id, exc_info=True)

    try:
        out = load_backend(backend_spec).run(config, progress=progress, stop=stop)
    finally:
        done.set()

    # read at call time, in the worker: the version that worker's install actually runs
    return {"run_id": run_id, "encbilat_version": encbilat.__version__,
            "columns": list(out.columns), "data": out.data,
            "metrics": out.metrics, "events": out.events, "stopped": bool(out.stopped),
            "keys": out.keys, "worker": worker.address}


class _DaskTask:
    """Process-like view of one Dask future (what the supervisor's monitor polls)."""

    def __init__(self, executor: DaskExecutor, run_id: int, future: Any,
                 conn: _DaskConn) -> None:
        self.executor, self.run_id, self.future, self.conn = executor, run_id, future, conn
        self.name = future.key

    def is_alive(self) -> bool:
        # "alive" until the final message is queued: the future may be done a moment
        # before its callback has fetched the record.
        return not self.conn.final

    @property
    def exitcode(self) -> int | None:
        if not self.conn.final:
            return None
        return 0 if self.future.status == "finished" else 1

    def kill(self) -> None:
        self.executor._set_stop(self.run_id)
        self.future.cancel()

    def join(self, timeout: float | None = None) -> None:
        deadline = time.monotonic() + (timeout or 0.0)
        while not self.conn.final and time.monotonic() < deadline:
            time.sleep(0.05)


class _DaskConn:
    """Pipe-like view: messages from the task's progress events and its result."""

    def __init__(self, executor: DaskExecutor, run_id: int) -> None:
        self.executor, self.run_id = executor, run_id
        self._msgs: deque[tuple[str, Any]] = deque()
        self._cv = threading.Condition()
        self._workers: list[str] = []
        self.final = False

    def _put(self, msg: tuple[str, Any], *, final: bool = False) -> bool:
        with self._cv:
            if self.final:  # one result per run, whatever the cluster does
                return False
            self._msgs.append(msg)
            self.final = final
            self._cv.notify_all()
            return True

    def _progress(self, fraction: float, worker: str) -> None:
        with self._cv:
            if not self._workers or self._workers[-1] != worker:
                self._workers.append(worker)
        self._put(("progress", fraction))

    def _done(self, future: Any) -> None:
        try:
            payload = future.result(timeout=300)
        except BaseException as exc:  # cancelled, KilledWorker, the trial's own error
            self._put(("error", f"{type(exc).__name__} on the Dask cluster: {exc}"),
                      final=True)
            return
        if int(payload.get("run_id", -1)) != self.run_id:  # defensive: never cross runs
            self._put(("error", f"the cluster returned the record of run "
                       f"{payload.get('run_id')} for run {self.run_id}; not stored"), final=True)
            return
        worker = str(payload.pop("worker", ""))
        theirs = payload.pop("encbilat_version", None)
        if theirs != _VERSION:  # results are only comparable from the same install
            self._put(("error", f"Dask worker {worker} runs encbilat {theirs}, the server "
                       f"{_VERSION}: install the same pinned version on every machine; the "
                       "record was not stored"), final=True)
            return
        with self._cv:
            workers = list(self._workers)
        if worker and (not workers or workers[-1] != worker):
            workers.append(worker)
        events = list(payload.get("events") or [])
        events.append({"step": None, "kind": "cluster", "detail": {
            "worker": worker, "workers_seen": workers, "retried": len(workers) > 1,
            "task": str(future.key)}})
        payload["events"] = events
        self._put(("result", payload), final=True)

    def poll(self, timeout: float = 0.0) -> bool:
        with self._cv:
            if not self._msgs and timeout:
                self._cv.wait(timeout)
            return bool(self._msgs)

    def recv(self) -> tuple[str, Any]:
        with self._cv:
            if not self._msgs:
                raise EOFError("no message")
            return self._msgs.popleft()

    def send(self, msg: Any) -> None:
        if msg == "stop":
            self.executor._set_stop(self.run_id)
        elif msg == "ack":
            self.executor._release(self.run_id)

    def close(self) -> None:
        self.executor._forget(self.run_id)


class DaskExecutor:
    """Batch trials as tasks on the Dask scheduler at ``address``.

    Connects lazily (the first trial) so the server starts even while the cluster is
    still coming up; a failed connection fails that run with the reason.
    """

    def __init__(self, address: str, backend_spec: str, *,
                 connect_timeout_s: float = 10.0) -> None:
        self.address, self.backend_spec = address, backend_spec
        self.connect_timeout_s = connect_timeout_s
        self._client: Any = None
        self._lock = threading.Lock()
        self._conns: dict[int, _DaskConn] = {}
        self._futures: dict[int, Any] = {}
        self._capacity = 1

    def _get_client(self) -> Any:
        with self._lock:
            if self._client is None:
                try:
                    from distributed import Client
                except ImportError as exc:  # pragma: no cover - the extra is pinned
                    raise RuntimeError("batch_cluster needs the [cluster] extra: "
                                       "pip install -e '.[cluster]'") from exc
                try:
                    client = Client(self.address, timeout=self.connect_timeout_s,
                                    set_as_default=False, name="encbilat-server")
                except Exception as exc:
                    raise RuntimeError(f"cannot reach the Dask scheduler at {self.address} "
                                       f"(setting batch_cluster): {exc}") from exc
                client.subscribe_topic(PROGRESS_TOPIC, self._on_progress)
                self._client = client
                threading.Thread(target=self._watch_capacity, daemon=True,
                                 name="encbilat-dask-capacity").start()
            return self._client

    def _on_progress(self, event: Any) -> None:
        _, msg = event
        try:
            rid, frac, worker = int(msg["run_id"]), float(msg["progress"]), str(msg["worker"])
        except (KeyError, TypeError, ValueError):
            return
        conn = self._conns.get(rid)
        if conn is not None:
            conn._progress(frac, worker)

    def _watch_capacity(self) -> None:
        # Off the supervisor's lock: asking the scheduler is a network round trip.
        while True:
            with self._lock:
                client = self._client
            if client is None:
                return
            try:
                info = client.scheduler_info(n_workers=-1)
                self._capacity = max(1, sum(int(w.get("nthreads", 1))
                                            for w in info.get("workers", {}).values()))
            except Exception:
                log.warning("could not ask the Dask scheduler for its workers", exc_info=True)
            time.sleep(2.0)

    def capacity(self) -> int:
        """Worker threads in the cluster (refreshed every 2 s; 1 before connecting)."""
        return self._capacity

    def launch(self, run_id: int, config: dict[str, Any]) -> tuple[Any, Any]:
        """Submit the task ``encbilat-run-<id>`` (retried on another worker if one dies)."""
        client = self._get_client()
        conn = _DaskConn(self, run_id)
        self._conns[run_id] = conn
        # No `retries`: a trial that raises fails deterministically; a worker that dies
        # is handled by the scheduler, which reruns the task on another worker.
        future = client.submit(run_trial_task, self.backend_spec, run_id, config,
                               key=f"encbilat-run-{run_id}", pure=False)
        self._futures[run_id] = future
        future.add_done_callback(conn._done)
        return _DaskTask(self, run_id, future, conn), conn

    def _set_stop(self, run_id: int) -> None:
        try:
            from distributed import Event

            Event(f"encbilat-stop-{run_id}", client=self._get_client()).set()
        except Exception:
            log.warning("run %d: could not send the stop request to the cluster", run_id,
                        exc_info=True)

    def _release(self, run_id: int) -> None:
        fut = self._futures.pop(run_id, None)
        if fut is not None:
            fut.release()

    def _forget(self, run_id: int) -> None:
        self._conns.pop(run_id, None)
        self._release(run_id)

    def describe(self) -> dict[str, Any]:
        """``{"kind": "dask", "scheduler": address, "workers": threads}``."""
        return {"kind": "dask", "scheduler": self.address,
                "connected": self._client is not None, "workers": self.capacity()}

    def close(self) -> None:
        """Close the connection to the scheduler (the cluster keeps running)."""
        with self._lock:
            client, self._client = self._client, None
        if client is not None:
            try:
                client.close(timeout=5)
            except Exception:
                log.warning("closing the Dask client failed", exc_info=True)


def make_executor(settings: Any) -> Executor:
    """The executor the settings ask for (``batch_cluster`` set → Dask)."""
    if settings.batch_cluster:
        return DaskExecutor(settings.batch_cluster, settings.trial_backend,
                            connect_timeout_s=settings.batch_cluster_connect_timeout_s)
    return LocalPoolExecutor(settings.trial_backend, workers=settings.batch_workers,
                             recovery_dir=settings.recovery_dir)
