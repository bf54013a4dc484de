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
import re
import threading
import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["ActiveRun", "BatchEntry", "LiveHub", "LiveMessage", "StorageError",
           "live_message"]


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


# --------------------------------------------------------------------------------------
# The schema of every message the live WebSocket sends (docs/server.md, "Live feed").
# routes/live.py validates each snapshot through LiveMessage before it is sent, so a
# producer that publishes a field the console does not know fails loudly in tests.

SafetyName = Literal["normal", "running", "estop", "safe_hold", "hold", "degraded",
                     "stopped", "faulted"]
# Per-joint channels of a real-time run's latest step: <quantity>_<side>_<joint> for the
# angle θ (rad), the external torque estimate τ̂_e (Nm) and the current i (A) of the
# leader (l) and follower (f), and error_<joint> = θ_l − θ_f (rad).
_CHANNEL = re.compile(r"^(?:(?:theta|tau|i)_[lf]|error)_[a-z][a-z0-9_]*$")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StorageError(_Strict):
    """A write of a run's data failed (the run goes on; the console shows it)."""

    run_id: int
    reason: str


class BatchEntry(_Strict):
    """One queued or running batch (lock-step) trial."""

    status: Literal["queued", "running"]
    progress: float = Field(ge=0.0, le=1.0)


class ActiveRun(BaseModel):
    """The active real-time run: its latest step, both nodes' state, keys and counters.

    Besides the fields below, one ``float | None`` per joint channel (``theta_l_yaw``,
    ``tau_f_pitch``, ``i_l_<joint>``, ``error_<joint>``, …); nothing else.
    """

    model_config = ConfigDict(extra="allow")

    run_id: int
    kind: Literal["realtime"]
    t: float | None = None  # s since the trial started (the step's time)
    step: float | None = None
    telemetry_wall_time: float | None = None  # node wall clock of the step's telemetry
    compute_ms_l: float | None = None
    compute_ms_f: float | None = None
    safety: SafetyName | None = None  # the worse of the two nodes
    safety_l: SafetyName | str | None = None
    safety_f: SafetyName | str | None = None
    link_l: dict[str, int] | None = None  # receive counts by reason ("accepted", …)
    link_f: dict[str, int] | None = None
    epoch_l: int | None = None
    epoch_f: int | None = None
    fingerprint_l: str | None = None
    fingerprint_f: str | None = None
    deadline_misses_l: int | None = None
    deadline_misses_f: int | None = None
    status: Literal["failed"] | None = None
    failure: str | None = None

    @model_validator(mode="after")
    def _channels(self) -> ActiveRun:
        for name, value in (self.model_extra or {}).items():
            if not _CHANNEL.match(name):
                raise ValueError(f"active.{name}: not a documented live field")
            if value is not None and (isinstance(value, bool)
                                      or not isinstance(value, int | float)):
                raise ValueError(f"active.{name}: expected a number or null, got {value!r}")
        return self


class LiveMessage(_Strict):
    """One message of ``GET /api/v1/live`` (a JSON object, sent when the state changed)."""

    active: ActiveRun | None = None
    safety: Literal["normal", "estop"] = "normal"  # the lab-wide e-stop latch
    batch: dict[str, BatchEntry] = Field(default_factory=dict)  # by run id (a string)
    server_time: float | None = None  # s since the epoch, when the state last changed
    last_finished: int | None = None  # the last batch run that ended
    storage_error: StorageError | None = None


def live_message(snapshot: dict[str, Any]) -> dict[str, Any]:
    """Validate a :class:`LiveHub` snapshot as a :class:`LiveMessage`; its JSON form.

    Raises:
        pydantic.ValidationError: the snapshot has a field the schema does not document.
    """
    # exclude_unset: a field the producer did not publish is absent, not null (the
    # console tells "no value yet" from "null = not finite" this way)
    return LiveMessage.model_validate(snapshot).model_dump(mode="json", exclude_unset=True)
