"""The node's safety state machine.

States (:class:`~encbilat.safety_state.SafetyState`, the one vocabulary):

``RUNNING``
    the bilateral controller drives the arm.
``SAFE_HOLD``
    entered when the peer has been silent for more than N periods or a plant-side
    check faulted (a decoded value beyond its bound, a tampered value that got
    through). The follower holds its last angle with a local plaintext position loop;
    the leader drops force feedback and only compensates its identified gravity and
    cable spring. Never left by itself: only :meth:`SafetyMonitor.resume`.
``ESTOP``
    zero current from the next period on; left only by :meth:`SafetyMonitor.resume`.
``STOPPED``
    the trial ended (duration reached or a stop command); zero current.

Every transition is an :class:`Event` with the control step and a reason.

Example:
    >>> m = SafetyMonitor()
    >>> m.state
    <SafetyState.RUNNING: 'running'>
    >>> m.enter_safe_hold(step=12, reason="peer silent for 10 periods").kind
    'safe_hold'
    >>> m.resume(step=40).kind
    'resume'
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field

from encbilat.safety_state import SafetyState

__all__ = ["Event", "SafetyMonitor", "SafetyState"]


@dataclass(frozen=True, slots=True)
class Event:
    """One thing that happened in a trial (a transition, a fault, a rotation...)."""

    step: int
    kind: str
    detail: str = ""
    node: str = ""
    wall_time: float = field(default_factory=time.time)

    def to_dict(self) -> dict:
        """JSON-ready form (the run record's event list)."""
        return asdict(self)


class SafetyMonitor:
    """Thread-safe holder of a node's :class:`SafetyState` and its event log."""

    def __init__(self, node: str = "") -> None:
        self._state = SafetyState.RUNNING
        self._lock = threading.Lock()
        self._node = node
        self.events: list[Event] = []

    @property
    def state(self) -> SafetyState:
        """The current state."""
        return self._state

    def log(self, step: int, kind: str, detail: str = "") -> Event:
        """Record an event without changing state."""
        ev = Event(step=step, kind=kind, detail=detail, node=self._node)
        with self._lock:
            self.events.append(ev)
        return ev

    def _to(self, new: SafetyState, step: int, kind: str, reason: str) -> Event | None:
        with self._lock:
            old = self._state
            if old == new or old == SafetyState.STOPPED:
                return None
            if old == SafetyState.ESTOP and new == SafetyState.SAFE_HOLD:
                return None  # an e-stop is stronger than a hold
            self._state = new
        return self.log(step, kind, reason)

    def enter_safe_hold(self, step: int, reason: str) -> Event | None:
        """RUNNING → SAFE_HOLD (no-op in ESTOP/STOPPED or if already held)."""
        return self._to(SafetyState.SAFE_HOLD, step, "safe_hold", reason)

    def estop(self, step: int, reason: str = "e-stop command") -> Event | None:
        """Any state but STOPPED → ESTOP."""
        return self._to(SafetyState.ESTOP, step, "estop", reason)

    def resume(self, step: int, reason: str = "resume command") -> Event | None:
        """SAFE_HOLD or ESTOP → RUNNING, only by explicit command."""
        if self._state not in (SafetyState.SAFE_HOLD, SafetyState.ESTOP):
            return None
        return self._to(SafetyState.RUNNING, step, "resume", reason)

    def stop(self, step: int, reason: str = "trial ended") -> Event | None:
        """Any state → STOPPED (final)."""
        return self._to(SafetyState.STOPPED, step, "stopped", reason)
