"""Batch-trial worker process: runs one lock-step trial, reports over a pipe.

Messages child → parent: ``("progress", fraction)``, ``("result", payload)``,
``("error", message)``. Parent → child: ``"stop"``, and ``"ack"`` once the result is
committed to the database. If the parent disappears (EOF on the
pipe: server crash or kill), the child stops the trial and writes what it has to
``recovery_dir/run-<id>-batch.npz`` so the next server start can import it.
"""

from __future__ import annotations

import os
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from server.recovery import write_recovery_npz
from server.trials import load_backend

__all__ = ["worker_main"]


def worker_main(conn: Connection, backend_spec: str, run_id: int, config: dict[str, Any],
                recovery_dir: str) -> None:
    """Entry point of a spawned worker process (see module docstring)."""

    stop = threading.Event()
    parent_gone = threading.Event()
    acked = threading.Event()
    send_lock = threading.Lock()

    def listen() -> None:
        try:
            while True:
                msg = conn.recv()
                if msg == "stop":
                    stop.set()
                elif msg == "ack":
                    acked.set()
                    return
        except (EOFError, OSError):
            parent_gone.set()
            stop.set()

    threading.Thread(target=listen, name="stop-listener", daemon=True).start()

    def send(msg: Any) -> bool:
        if parent_gone.is_set():
            return False
        try:
            with send_lock:
                conn.send(msg)
            return True
        except (OSError, ValueError):
            parent_gone.set()
            stop.set()
            return False

    last = [0.0]

    def progress(fraction: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.05 or fraction >= 1.0:
            last[0] = now
            send(("progress", float(fraction)))

    try:
        backend = load_backend(backend_spec)
        out = backend.run(config, progress=progress, stop=stop)
    except Exception as exc:  # report every failure to the supervisor
        send(("error", f"{type(exc).__name__}: {exc}"))
        return
    payload = {"columns": out.columns, "data": out.data, "metrics": out.metrics,
               "events": out.events, "stopped": bool(out.stopped), "keys": out.keys}
    sent = send(("result", payload))
    # The parent answers "ack" once the samples are committed; without it (server killed
    # before or while storing) the record goes to a recovery file.
    deadline = time.monotonic() + 120.0
    while sent and not acked.is_set() and not parent_gone.is_set() \
            and time.monotonic() < deadline:
        acked.wait(0.1)
    if not acked.is_set():
        write_recovery_npz(Path(recovery_dir) / f"run-{run_id}-batch.npz", out.columns,
                           out.data, out.metrics, out.events)
    os._exit(0)
