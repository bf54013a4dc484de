"""The live-state hub: producers publish snapshots, WebSocket clients read at ~30 Hz.

Producers (the batch supervisor, later the real-time node supervisor) call
:meth:`LiveHub.publish` from any thread with a partial state dict; the hub merges it
into the latest snapshot and bumps a version counter. Each WebSocket client polls the
snapshot at the feed rate and sends it only when the version changed, so a slow client
never slows a producer (it just skips intermediate states).

Example::

    >>> hub = LiveHub()
    >>> hub.publish({"run_id": 3, "progress": 0.5})
    >>> hub.snapshot()[1]["progress"]
    0.5
"""

from __future__ import annotations

import copy
import threading
import time
from typing import Any

__all__ = ["LiveHub"]


class LiveHub:
    """Thread-safe latest-state store with a version counter."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state: dict[str, Any] = {"active": None, "safety": "normal", "batch": {}}
        self._version = 0

    def publish(self, update: dict[str, Any]) -> None:
        """Merge ``update`` into the snapshot (top-level keys replace)."""
        with self._lock:
            self._state.update(update)
            self._state["server_time"] = time.time()
            self._version += 1

    def publish_batch(self, run_id: int, info: dict[str, Any] | None) -> None:
        """Set (or with ``None`` remove) the live entry of one batch trial."""
        with self._lock:
            batch = dict(self._state.get("batch", {}))
            if info is None:
                batch.pop(str(run_id), None)
            else:
                batch[str(run_id)] = {**batch.get(str(run_id), {}), **info}
            self._state["batch"] = batch
            self._state["server_time"] = time.time()
            self._version += 1

    def snapshot(self) -> tuple[int, dict[str, Any]]:
        """``(version, deep copy of the state)``."""
        with self._lock:
            return self._version, copy.deepcopy(self._state)
