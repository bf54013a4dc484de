"""Trial supervisor: the batch queue, worker processes, safety state, the real-time seam.

- **Batch trials** (lock-step, faster than real time) queue FIFO and run in spawned
  worker processes (at most ``workers`` at once) so the API stays responsive; each
  worker reports progress and its record over a pipe (:mod:`server.worker`).
- **Real-time trials** go to the :class:`~server.realtime.RealtimeBackend` (node
  processes); at most one at a time.
- **Safety**: :meth:`Supervisor.estop` works in every state — it stops every trial and
  holds the queue until :meth:`Supervisor.resume`.

Every end of a trial is stored: samples + metrics + events with status ``completed``,
``stopped`` (with the reason) or ``failed`` (with the fault); queued trials cancelled by
a shutdown are marked ``cancelled`` with the reason.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

import numpy as np

from encbilat.safety_state import SafetyState
from server import crud
from server.executors import Executor, LocalPoolExecutor
from server.live import LiveHub
from server.realtime import NoRealtimeBackend, RealtimeBackend, RealtimeUnavailable
from server.recovery import write_recovery_npz
from server.storage import Storage, utcnow

__all__ = ["Conflict", "Supervisor"]

log = logging.getLogger("encbilat.server.supervisor")


class Conflict(RuntimeError):
    """The request conflicts with the current state (HTTP 409); message says why."""


@dataclass
class _Active:
    run_id: int
    process: BaseProcess
    conn: Connection
    started: float = field(default_factory=time.monotonic)
    progress: float = 0.0
    stop_reason: str | None = None
    thread: threading.Thread | None = None


class _RunSink:
    """:class:`~server.realtime.RealtimeSink` that stores into the run and the hub.

    Live rows are merged by step (idempotent) as durable writes: a database fault is
    retried, and rows that still could not be written are noted — the final hand-over
    merge fills them, and the run says so if any remain missing.
    """

    def __init__(self, sup: Supervisor, run_id: int) -> None:
        self.sup, self.run_id = sup, run_id
        self.storage_errors: list[str] = []
        self._lock = threading.Lock()

    def _failed_write(self, fut: Any, what: str) -> None:
        exc = fut.exception()
        if exc is None:
            return
        msg = f"{what}: {exc}"
        with self._lock:
            first = not self.storage_errors
            self.storage_errors.append(msg)
        log.error("run %d: %s", self.run_id, msg)
        if first:  # one event (written once the database takes writes again)
            rid = self.run_id
            ev = {"kind": "storage_error", "detail": {"reason": msg}}
            with contextlib.suppress(Exception):
                self.sup.storage.submit(lambda db: crud.add_events(db, rid, [ev]), urgent=False)
            self.sup.hub.publish({"storage_error": {"run_id": rid, "reason": msg}})

    def samples(self, columns: list[str], data: np.ndarray) -> None:
        cols, arr, rid = list(columns), np.array(data, np.float64), self.run_id
        fut = self.sup.storage.submit(lambda db: crud.merge_samples(db, rid, cols, arr),
                                      urgent=False)
        fut.add_done_callback(lambda f: self._failed_write(f, "storing live samples failed"))

    def event(self, event: dict[str, Any]) -> None:
        ev, rid = dict(event), self.run_id
        fut = self.sup.storage.submit(lambda db: crud.add_events(db, rid, [ev]), urgent=False)
        fut.add_done_callback(lambda f: self._failed_write(f, "storing an event failed"))

    def state(self, state: dict[str, Any]) -> None:
        self.sup.hub.publish({"active": {"run_id": self.run_id, "kind": "realtime", **state}})

    def key(self, *, node: str, epoch: int, group: str, fingerprint: str) -> None:
        rid = self.run_id
        self.sup.storage.submit(lambda db: crud.record_key(
            db, node=node, epoch=epoch, group=group, fingerprint=fingerprint, run_id=rid),
            urgent=False)

    def failing(self, reason: str) -> None:
        """A node died: the run is ``failed`` now; its record is still being collected."""
        rid = self.run_id
        fut = self.sup.storage.submit(lambda db: crud.update_run(
            db, rid, status="failed", incomplete_reason=reason, fault_summary=reason,
            ended=utcnow()), urgent=True, durable=True)
        fut.add_done_callback(lambda f: self._failed_write(f, "storing the failed status failed"))

    def finished(self, *, status: str, reason: str | None, metrics: dict[str, Any],
                 columns: list[str] | None = None, data: np.ndarray | None = None) -> None:
        rid = self.run_id
        cols = list(columns or [])
        arr = None if data is None else np.asarray(data, np.float64)

        def store(db: Any) -> None:
            added = crud.merge_samples(db, rid, cols, arr) if arr is not None and arr.size \
                else 0
            crud.compact_samples(db, rid)
            why = reason
            if self.storage_errors:
                missing = 0
                if arr is not None and "step" in cols and arr.size:
                    steps = arr[:, cols.index("step")].astype(np.int64)
                    have = crud.stored_steps(db, rid)
                    missing = int(np.count_nonzero(~np.isin(steps, have)))
                note = (f"{missing} samples could not be stored ({self.storage_errors[0]})"
                        if missing else
                        f"database writes failed during the trial and were filled from the "
                        f"nodes' hand-over records ({added} rows): {self.storage_errors[0]}")
                if missing or why is None:
                    why = f"{why}; {note}" if why else note
                metrics["storage_errors"] = len(self.storage_errors)
            upd: dict[str, Any] = dict(status=status, incomplete_reason=why, metrics=metrics,
                                       ended=utcnow(), progress=1.0)
            if status == "failed":
                upd["fault_summary"] = reason
            crud.update_run(db, rid, **upd)

        try:
            self.sup.storage.write(store, durable=True)
        except Exception as exc:
            log.exception("run %d: storing the record failed", rid)
            if arr is not None and arr.size:
                # the run ended as decided; only its storage waits for the database
                note = (f"database writes failed during the trial and at its end; the record "
                        f"(from the nodes' hand-over records) was kept in a recovery file and "
                        f"stored from it when the database answered again: {exc}")
                metrics["storage_errors"] = len(self.storage_errors) + 1
                final = {"status": status, "ended": utcnow(),
                         "incomplete_reason": f"{reason}; {note}" if reason else note}
                path = write_recovery_npz(self.sup.recovery_dir / f"run-{rid}.npz", cols, arr,
                                          metrics, [{"kind": "storage_error",
                                                     "detail": {"reason": str(exc)}}],
                                          final=final)
                log.error("run %d: record kept in %s until the database answers", rid, path)
        finally:
            with self.sup._cv:
                self.sup._realtime_run = None
                self.sup._cv.notify_all()
            self.sup.hub.publish({"active": None})


class Supervisor:
    """Queue and run trials; see the module docstring.

    Args:
        storage: the opened :class:`~server.storage.Storage`.
        hub: live-state hub for the WebSocket feed.
        backend_spec: ``"module:attr"`` of the batch trial backend (:mod:`server.trials`).
        workers: batch worker processes at once.
        recovery_dir: where workers write recovery files if the server dies.
        realtime: the real-time node backend (default: none available).
        executor: where batch trials run (default: the local process pool of
            ``workers``; :class:`~server.executors.DaskExecutor` for a cluster).
    """

    def __init__(self, storage: Storage, hub: LiveHub, *, backend_spec: str, workers: int = 1,
                 recovery_dir: Path = Path("recovery"),
                 realtime: RealtimeBackend | None = None,
                 shutdown_timeout_s: float = 20.0,
                 key_rotation_interval_s: float | None = None,
                 executor: Executor | None = None) -> None:
        self.storage, self.hub = storage, hub
        self.backend_spec = backend_spec
        self.workers = int(workers)
        self.recovery_dir = Path(recovery_dir)
        self.realtime: RealtimeBackend = realtime or NoRealtimeBackend()
        self.shutdown_timeout_s = shutdown_timeout_s
        self.key_rotation_interval_s = key_rotation_interval_s
        self._ctx = mp.get_context("spawn")
        self.executor: Executor = executor or LocalPoolExecutor(
            backend_spec, workers=self.workers, recovery_dir=self.recovery_dir)
        self._cv = threading.Condition()
        self._queue: deque[tuple[int, dict[str, Any]]] = deque()
        self._active: dict[int, _Active] = {}
        self._realtime_run: int | None = None
        self._safety: SafetyState = SafetyState.NORMAL
        self._shutting_down = False
        self._threads: list[threading.Thread] = []
        #: ``fn(active_run_ids)``: imports recovery files left after a restart (see app)
        self.recovery_scan: Any = None

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Start the dispatcher and the key-rotation timer threads."""
        for target, name in ((self._dispatch_loop, "encbilat-dispatch"),
                             (self._rotation_loop, "encbilat-key-rotation")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def shutdown(self) -> None:
        """Cancel queued trials, stop running ones safely and store their records."""
        with self._cv:
            if self._shutting_down:
                return
            self._shutting_down = True
            queued = list(self._queue)
            self._queue.clear()
            active = list(self._active.values())
            rt = self._realtime_run
            self._cv.notify_all()
        reason = "server shut down before the trial started"
        for run_id, _ in queued:
            self.storage.write(lambda db, r=run_id: crud.update_run(
                db, r, status="cancelled", incomplete_reason=reason, ended=utcnow()))
        for act in active:
            self._request_stop(act, "server shut down during the trial")
        if rt is not None:
            reason = "server shut down during the trial"
            try:  # stops the nodes and waits until the record is stored
                self.realtime.shutdown(timeout=self.shutdown_timeout_s, reason=reason)
            except RealtimeUnavailable:
                pass
        deadline = time.monotonic() + self.shutdown_timeout_s
        for act in active:
            if act.thread is not None:
                act.thread.join(max(0.0, deadline - time.monotonic()))
        for act in active:
            if act.thread is not None and act.thread.is_alive():
                log.error("run %d: worker did not stop in time; killing it", act.run_id)
                act.process.kill()
                act.thread.join(5.0)
        self.executor.close()

    # -- requests --------------------------------------------------------------------
    def check_can_start(self, kind: str) -> None:
        """Raise :class:`Conflict` if a new trial of this kind may not start now."""
        with self._cv:
            if self._shutting_down:
                raise Conflict("the server is shutting down; no new trials")
            if self._safety != SafetyState.NORMAL:
                raise Conflict(f"safety state is {self._safety.value!r}; "
                               "POST /api/v1/safety/resume before starting trials")
            if kind == "realtime" and self._realtime_run is not None:
                raise Conflict(f"real-time run {self._realtime_run} is active; there is "
                               "one pair of arms — stop it first or use kind='batch'")

    def submit(self, run_id: int, config: dict[str, Any], *, kind: str = "batch") -> None:
        """Queue a batch trial or start a real-time one (raises ``RealtimeUnavailable``)."""
        self.check_can_start(kind)
        if kind == "realtime":
            with self._cv:
                self._realtime_run = run_id
            try:
                self.realtime.start(run_id, config, _RunSink(self, run_id))
            except BaseException:
                with self._cv:
                    self._realtime_run = None
                raise
            self.storage.write(lambda db: crud.update_run(db, run_id, status="running",
                                                          started=utcnow()))
            return
        with self._cv:
            self._queue.append((run_id, config))
            self._cv.notify_all()
        self.hub.publish_batch(run_id, {"status": "queued", "progress": 0.0})

    def stop_run(self, run_id: int, *, actor: str) -> str:
        """Stop a run: ``"cancelled"`` (was queued) or ``"stopping"`` (was running).

        Raises:
            Conflict: the run is neither queued nor running.
        """
        with self._cv:
            for item in list(self._queue):
                if item[0] == run_id:
                    self._queue.remove(item)
                    break
            else:
                item = None
            act = self._active.get(run_id)
            rt = self._realtime_run == run_id
        if item is not None:
            reason = f"cancelled by {actor} before it started"
            self.storage.write(lambda db: crud.update_run(
                db, run_id, status="cancelled", incomplete_reason=reason, ended=utcnow()))
            self.hub.publish_batch(run_id, None)
            return "cancelled"
        if act is not None:
            self._request_stop(act, f"stopped by {actor}")
            return "stopping"
        if rt:
            self.realtime.stop(f"stopped by {actor}")
            return "stopping"
        raise Conflict(f"run {run_id} is not queued or running; nothing to stop")

    def cancel_queued(self, run_ids: list[int], *, actor: str) -> list[int]:
        """Cancel those of ``run_ids`` still queued (running ones are left alone)."""
        wanted = set(run_ids)
        with self._cv:
            items = [item for item in self._queue if item[0] in wanted]
            for item in items:
                self._queue.remove(item)
        cancelled = [rid for rid, _ in items]
        reason = f"cancelled by {actor} before it started"
        for rid in cancelled:
            self.storage.write(lambda db, r=rid: crud.update_run(
                db, r, status="cancelled", incomplete_reason=reason, ended=utcnow()))
            self.hub.publish_batch(rid, None)
        return cancelled

    def estop(self, *, actor: str) -> dict[str, Any]:
        """Emergency stop: every trial stops, the queue holds until :meth:`resume`."""
        with self._cv:
            self._safety = SafetyState.ESTOP
            active = list(self._active.values())
            rt = self._realtime_run
        self.realtime.estop()
        for act in active:
            self._request_stop(act, f"e-stop by {actor}")
        stopped = [a.run_id for a in active] + ([rt] if rt is not None else [])
        for rid in stopped:
            self.storage.submit(lambda db, r=rid: crud.add_events(
                db, r, [{"kind": "estop", "detail": {"by": actor}}]))
        self.hub.publish({"safety": SafetyState.ESTOP.value})
        return {"safety": SafetyState.ESTOP.value, "stopped_runs": stopped}

    def resume(self, *, actor: str) -> dict[str, Any]:
        """Leave e-stop / safe hold.

        Raises:
            Conflict: the safety state is already normal.
        """
        with self._cv:
            if self._safety == SafetyState.NORMAL:
                raise Conflict("safety state is already 'normal'; nothing to resume "
                               "(resume is for after an e-stop or a safe hold)")
            rt = self._realtime_run
        if rt is not None:
            self.realtime.resume()
        with self._cv:
            self._safety = SafetyState.NORMAL
            self._cv.notify_all()
        self.hub.publish({"safety": SafetyState.NORMAL.value})
        return {"safety": SafetyState.NORMAL.value}

    def set_target(self, theta: Sequence[float]) -> bool:
        """Move the interactive operator's hand targets of the active real-time trial
        (rad, one per joint of its arm, in order).

        Ignored (returns False) when no real-time trial runs or the safety state is not
        normal.

        Raises:
            ConfigError: not one finite angle per joint of the run's arm (nothing sent).
        """
        with self._cv:
            if self._realtime_run is None or self._safety != SafetyState.NORMAL:
                return False
        self.realtime.set_target(list(theta))
        return True

    def rotate_keys(self, node: str, *, actor: str) -> list[dict[str, Any]]:
        """Rotate keys of the active real-time trial (raises ``RealtimeUnavailable``)."""
        with self._cv:
            rt = self._realtime_run
        if rt is None:
            raise RealtimeUnavailable(
                "no real-time trial is active; key rotation acts on the running nodes' keys "
                "— start a real-time trial first (batch trials use fresh keys per run)")
        infos = self.realtime.rotate_keys(node)  # type: ignore[arg-type]
        for info in infos:
            if info.get("rotation") == "requested" or "epoch" not in info:
                continue  # the new key is recorded when the node reports it (sink.key)
            self.storage.write(lambda db, i=info: crud.record_key(
                db, node=str(i["node"]), epoch=int(i["epoch"]), group=str(i["group"]),
                fingerprint=str(i["fingerprint"]), run_id=rt))
        for info in infos:
            info["run_id"] = rt  # the audit and the answer name the run the keys belong to
        return infos

    def status(self) -> dict[str, Any]:
        """Queue length, active trials with progress, safety state."""
        with self._cv:
            return {
                "queue_length": len(self._queue),
                "queued_runs": [r for r, _ in self._queue],
                "active_batch": [{"run_id": a.run_id, "progress": a.progress,
                                  "stopping": a.stop_reason is not None}
                                 for a in self._active.values()],
                "active_realtime": self._realtime_run,
                "safety": self._safety.value,
                "workers": self.workers,
                "executor": self.executor.describe(),
            }

    # -- internals -------------------------------------------------------------------
    def _request_stop(self, act: _Active, reason: str) -> None:
        if act.stop_reason is None:
            act.stop_reason = reason
        try:
            act.conn.send("stop")
        except (OSError, ValueError):
            pass

    def _dispatch_loop(self) -> None:
        while True:
            with self._cv:
                while not self._shutting_down and (
                        not self._queue or len(self._active) >= self.executor.capacity()
                        or self._safety != SafetyState.NORMAL):
                    self._cv.wait(1.0)  # a cluster's capacity changes without a notify
                if self._shutting_down:
                    return
                run_id, config = self._queue.popleft()
                try:
                    self._launch(run_id, config)
                except Exception as exc:
                    log.exception("run %d: could not start a worker", run_id)
                    msg = f"could not start a worker process: {exc}"
                    self.storage.submit(lambda db, r=run_id, m=msg: crud.update_run(
                        db, r, status="failed", fault_summary=m, ended=utcnow()))

    def _launch(self, run_id: int, config: dict[str, Any]) -> None:
        """Start the trial on the executor (called with ``_cv`` held)."""
        self.storage.write(lambda db: crud.update_run(db, run_id, status="running",
                                                      started=utcnow()))
        proc, parent = self.executor.launch(run_id, config)
        act = _Active(run_id, proc, parent)
        act.thread = threading.Thread(target=self._monitor, args=(act,),
                                      name=f"encbilat-monitor-{run_id}", daemon=True)
        self._active[run_id] = act
        act.thread.start()
        self.hub.publish_batch(run_id, {"status": "running", "progress": 0.0})

    def _monitor(self, act: _Active) -> None:
        result: dict[str, Any] | None = None
        error: str | None = None
        last_db = 0.0
        while True:
            try:
                if not act.conn.poll(0.25):
                    if not act.process.is_alive():
                        # drain anything sent just before exit
                        if act.conn.poll(0):
                            continue
                        break
                    continue
                msg = act.conn.recv()
            except (EOFError, OSError):
                break
            if msg[0] == "progress":
                act.progress = float(msg[1])
                self.hub.publish_batch(act.run_id, {"status": "running",
                                                    "progress": act.progress})
                now = time.monotonic()
                if now - last_db > 1.0:
                    last_db = now
                    p, r = act.progress, act.run_id
                    self.storage.submit(lambda db, p=p, r=r: crud.update_run(
                        db, r, progress=p), urgent=False)
            elif msg[0] == "result":
                result = msg[1]
                break
            elif msg[0] == "error":
                error = str(msg[1])
                break
        try:
            self._finish(act, result, error)
        finally:
            # The record is stored: the run is no longer active (a stop now is a 409),
            # even while its worker process is still exiting.
            with self._cv:
                self._active.pop(act.run_id, None)
                self._cv.notify_all()
            try:
                act.conn.close()
            except OSError:
                pass
            act.process.join(10.0)
            self.hub.publish_batch(act.run_id, None)
            self.hub.publish({"last_finished": act.run_id})

    def _finish(self, act: _Active, result: dict[str, Any] | None, error: str | None) -> None:
        rid = act.run_id
        if result is not None:
            stopped = bool(result.get("stopped")) or act.stop_reason is not None
            status = "stopped" if stopped else "completed"
            reason = (act.stop_reason or "stopped early") if stopped else None
            cols, data = list(result["columns"]), np.asarray(result["data"], np.float64)

            def store(db: Any) -> None:
                prev = crud.get_run(db, rid)
                if prev is not None and prev["status"] in crud.FINAL_STATUSES \
                        and prev.get("n_samples"):
                    # records are keyed by run id: a second result (a retried task)
                    # never writes the run twice
                    log.warning("run %d: already stored; ignoring a second record", rid)
                    return
                if data.size:
                    crud.append_samples(db, rid, cols, data)
                crud.add_events(db, rid, result.get("events") or [])
                for k in result.get("keys") or []:
                    crud.record_key(db, node=str(k.get("node")), epoch=int(k.get("epoch", 0)),
                                    group=str(k.get("group")),
                                    fingerprint=str(k.get("fingerprint")), run_id=rid)
                crud.update_run(db, rid, status=status, metrics=result.get("metrics") or {},
                                incomplete_reason=reason, ended=utcnow(),
                                progress=1.0 if not stopped else act.progress)
            try:
                self.storage.write(store, timeout=300.0, durable=True)
            except Exception as exc:
                log.exception("run %d: storing the record failed", rid)
                path = write_recovery_npz(self.recovery_dir / f"run-{rid}-batch.npz",
                                          cols, data, result.get("metrics"),
                                          result.get("events"))
                msg = f"storing samples failed ({exc}); record kept in {path}"
                self.storage.submit(lambda db: crud.update_run(
                    db, rid, status="failed", fault_summary=msg, incomplete_reason=msg,
                    ended=utcnow()))
                return
            try:
                act.conn.send("ack")
            except (OSError, ValueError):
                pass
            return
        if error is not None:
            msg = error
        else:
            code = act.process.exitcode
            msg = f"worker process exited (code {code}) before reporting a result"
        reason = f"{act.stop_reason}; then: {msg}" if act.stop_reason else msg
        self.storage.write(lambda db: crud.update_run(
            db, rid, status="failed", fault_summary=msg, incomplete_reason=reason,
            ended=utcnow()))

    def _rotation_loop(self) -> None:
        last = time.monotonic()
        last_scan = time.monotonic()
        while not self._shutting_down:
            time.sleep(0.5)
            if self.recovery_scan is not None and time.monotonic() - last_scan >= 5.0:
                last_scan = time.monotonic()
                with self._cv:
                    busy = set(self._active) | ({self._realtime_run} - {None})
                try:
                    self.recovery_scan(busy)
                except Exception:
                    log.exception("importing recovery files failed")
            interval = self.key_rotation_interval_s
            if not interval or self._realtime_run is None:
                last = time.monotonic()
                continue
            if time.monotonic() - last >= interval:
                last = time.monotonic()
                try:
                    self.rotate_keys("both", actor="schedule")
                    detail = {"periodic": True, "interval_s": interval,
                              "run_id": self._realtime_run}
                    self.storage.submit(lambda db, d=detail: crud.audit(
                        db, actor="schedule", action="keys.rotate", target="both", detail=d))
                except Exception:
                    log.exception("periodic key rotation failed")
