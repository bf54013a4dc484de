"""The one safety-state vocabulary: a node's arm state and its three encodings.

:class:`SafetyState` is used everywhere a safety state appears: the node's
:class:`~encbilat.node.safety.SafetyMonitor`, the record's ``safety_state`` column
(:attr:`SafetyState.code`), the heartbeat packet's state byte (:attr:`SafetyState.wire`,
the link's :class:`NodeStateCode`), the supervisor channel's heartbeats and the live
state the console reads (:attr:`SafetyState.value`, a string), and the server's own
e-stop latch (:attr:`SafetyState.NORMAL` / :attr:`SafetyState.ESTOP`).

The encodings are those of the earlier vocabularies, unchanged: records, packets and
the console keep reading what they read before.

=============  ===========  ==========  ===================================
member         value        code        wire (heartbeat byte)
=============  ===========  ==========  ===================================
RUNNING        "running"    0           2 (NodeStateCode.RUNNING)
SAFE_HOLD      "safe_hold"  1           3 (NodeStateCode.SAFE_HOLD)
ESTOP          "estop"      2           3 (held: the peer sees a hold)
STOPPED        "stopped"    3           4 (NodeStateCode.STOPPING)
NORMAL         "normal"     (server)    — the server's latch: no e-stop
=============  ===========  ==========  ===================================

Example:
    >>> SafetyState.from_code(1), SafetyState.SAFE_HOLD.wire
    (<SafetyState.SAFE_HOLD: 'safe_hold'>, <NodeStateCode.SAFE_HOLD: 3>)
    >>> SafetyState.worst(["running", "safe_hold", "estop"]).value
    'estop'
"""

from __future__ import annotations

import enum
from collections.abc import Iterable

__all__ = ["NODE_STATES", "NodeStateCode", "SafetyState"]


class NodeStateCode(enum.IntEnum):
    """The heartbeat packet's state byte (other values are passed through).

    The wire form of :class:`SafetyState` (:attr:`SafetyState.wire`); UNKNOWN and
    STARTING are never sent by a running node.
    """

    UNKNOWN = 0
    STARTING = 1
    RUNNING = 2
    SAFE_HOLD = 3
    STOPPING = 4


class SafetyState(enum.StrEnum):
    """Where a node's arm is (see :mod:`encbilat.node.safety`), or the server's latch."""

    RUNNING = "running"
    SAFE_HOLD = "safe_hold"
    ESTOP = "estop"
    STOPPED = "stopped"
    #: the server's e-stop latch released (never a node's state; no record code)
    NORMAL = "normal"

    @property
    def code(self) -> int:
        """Small integer for the record's ``safety_state`` column (0…3)."""
        try:
            return _CODE[self]
        except KeyError:
            raise ValueError(f"{self.value!r} is the server's latch, not a node state") from None

    @property
    def wire(self) -> NodeStateCode:
        """The heartbeat packet's state byte."""
        try:
            return _WIRE[self]
        except KeyError:
            raise ValueError(f"{self.value!r} is the server's latch, not a node state") from None

    @classmethod
    def from_code(cls, code: int) -> SafetyState:
        """The node state of a record ``safety_state`` code; ValueError if unknown."""
        try:
            return NODE_STATES[int(code)]
        except (IndexError, ValueError, TypeError):
            raise ValueError(
                f"safety_state code {code!r}: expected 0..{len(NODE_STATES) - 1}"
            ) from None

    @classmethod
    def worst(cls, states: Iterable[str | None]) -> SafetyState:
        """The most severe of several node states (ESTOP > SAFE_HOLD > RUNNING)."""
        out = cls.RUNNING
        for s in states:
            if s == cls.ESTOP:
                return cls.ESTOP
            if s == cls.SAFE_HOLD:
                out = cls.SAFE_HOLD
        return out


#: The states a node can be in, in record-code order.
NODE_STATES: tuple[SafetyState, ...] = (
    SafetyState.RUNNING, SafetyState.SAFE_HOLD, SafetyState.ESTOP, SafetyState.STOPPED,
)  # fmt: skip
_CODE = {s: i for i, s in enumerate(NODE_STATES)}
_WIRE = {
    SafetyState.RUNNING: NodeStateCode.RUNNING,
    SafetyState.SAFE_HOLD: NodeStateCode.SAFE_HOLD,
    SafetyState.ESTOP: NodeStateCode.SAFE_HOLD,
    SafetyState.STOPPED: NodeStateCode.STOPPING,
}
