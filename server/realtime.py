"""The seam for REAL-TIME trials: node processes driving the arms (wired by the lead).

The server is never in the control path. A :class:`RealtimeBackend` spawns the leader
and follower node processes, configures them over a pipe, watches their heartbeats and
reports through a :class:`RealtimeSink` that the supervisor provides (samples, events,
live state, key epochs, the end of the trial). The supervisor guarantees that at most
one real-time trial runs at a time (there is one pair of arms).

Until a real backend exists the server uses :class:`NoRealtimeBackend`: real-time runs,
key rotation and resume answer 409 with a clear message; e-stop still stops every batch
trial.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal, Protocol

import numpy as np

from encbilat.errors import EncbilatError

__all__ = ["NoRealtimeBackend", "RealtimeBackend", "RealtimeSink", "RealtimeUnavailable"]

NodeSel = Literal["leader", "follower", "both"]


class RealtimeUnavailable(EncbilatError, RuntimeError):
    """No real-time trial can do this now (none active, or no backend); HTTP 409."""


class RealtimeSink(Protocol):
    """Where a real-time backend reports; implemented by the supervisor."""

    def samples(self, columns: list[str], data: np.ndarray) -> None:
        """Append record rows (shape ``(n, len(columns))``, must include ``t``)."""
        ...

    def event(self, event: dict[str, Any]) -> None:
        """A fault, safe hold, resume, e-stop, key rotation or rejected-packet count."""
        ...

    def state(self, state: dict[str, Any]) -> None:
        """Live state for the WebSocket feed (postures, torques, currents, ...)."""
        ...

    def key(self, *, node: str, epoch: int, group: str, fingerprint: str) -> None:
        """A node's new public key (fingerprint of the public key, never a secret)."""
        ...

    def failing(self, reason: str) -> None:
        """A node died: mark the run ``failed`` now (``finished`` follows with its record)."""
        ...

    def finished(self, *, status: str, reason: str | None, metrics: dict[str, Any],
                 columns: list[str] | None = None, data: np.ndarray | None = None) -> None:
        """The trial ended (``completed``, ``stopped`` or ``failed``).

        ``columns``/``data``: the merged hand-over record; the sink stores the steps not
        stored yet (by step) in the same transaction as the final status.
        """
        ...


class RealtimeBackend(Protocol):
    """Drives the node processes of one real-time trial at a time."""

    def start(self, run_id: int, config: dict[str, Any], sink: RealtimeSink) -> None:
        """Spawn and configure both nodes; return once they run (raise on failure)."""
        ...

    def stop(self, reason: str) -> None:
        """Stop the active trial safely (arms to a safe state); ``finished`` follows."""
        ...

    def estop(self) -> None:
        """Emergency stop: cut the arm currents now, in any state."""
        ...

    def resume(self) -> None:
        """Leave safe hold (only after an operator's explicit request)."""
        ...

    def rotate_keys(self, node: NodeSel) -> list[dict[str, Any]]:
        """Rotate the keys of one node or both; returns the new public key infos."""
        ...

    def key_status(self) -> list[dict[str, Any]]:
        """Per node: group, epoch, public-key fingerprint, creation time."""
        ...

    def active_run(self) -> int | None:
        """The run id of the active real-time trial, if any."""
        ...

    def set_target(self, theta: Sequence[float]) -> None:
        """Interactive operator: move the leader's hand targets (rad, one per joint of
        the run's arm); no-op when idle; ``ConfigError`` (nothing sent) for a bad one."""
        ...

    def shutdown(self, timeout: float = 10.0, reason: str = "server shut down") -> None:
        """Stop the active trial and wait until its record is stored (server exit)."""
        ...


class NoRealtimeBackend:
    """The default until the node supervisor is wired: nothing real-time is possible."""

    _MSG = ("no real-time trial is active (the real-time node backend is not configured); "
            "start a real-time trial first — batch trials have no live keys or arms")

    def start(self, run_id: int, config: dict[str, Any], sink: RealtimeSink) -> None:
        raise RealtimeUnavailable(
            "real-time trials are not available on this server yet (no node backend); "
            "use kind='batch' for a lock-step trial"
        )

    def stop(self, reason: str) -> None:
        raise RealtimeUnavailable(self._MSG)

    def estop(self) -> None:
        """Nothing to stop (no arms are driven)."""

    def resume(self) -> None:
        raise RealtimeUnavailable(self._MSG)

    def rotate_keys(self, node: NodeSel) -> list[dict[str, Any]]:
        raise RealtimeUnavailable(self._MSG)

    def key_status(self) -> list[dict[str, Any]]:
        return []

    def active_run(self) -> int | None:
        return None

    def set_target(self, theta: Sequence[float]) -> None:
        """No arms, no operator target: nothing to move."""

    def shutdown(self, timeout: float = 10.0, reason: str = "server shut down") -> None:
        """Nothing runs, nothing to stop."""
