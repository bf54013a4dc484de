"""The one step transport between the two sides of a trial: :class:`StepTransport`.

Per step k each side calls ``send(k, msgs)`` with its per-joint
:class:`~encbilat.control.interface.PeerMessage` dict, then ``recv()`` for the peer's.
``recv`` returns ``None`` when nothing has arrived (the lock-step runner then holds the
last input and flags ``stale_input``). Two implementations:

- :class:`MemoryPeer` / :func:`memory_pair`: in memory, FIFO, lossless, zero delay (the
  lock-step runner's default);
- :class:`~encbilat.link.PeerChannel`: authenticated packets over any datagram transport
  (in memory, UDP, impaired), so a lock-step trial can run over the real packet path.

Example:
    >>> from encbilat.control.interface import PeerMessage
    >>> a, b = memory_pair()
    >>> a.send(0, {"yaw": PeerMessage(0.1, 0.0)})
    >>> b.recv()
    (0, {'yaw': PeerMessage(theta=0.1, tau_e=0.0, epoch=0)})
    >>> b.recv() is None
    True
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from typing import Protocol, runtime_checkable

from encbilat.control.interface import PeerMessage

__all__ = ["MemoryPeer", "StepTransport", "StepTransportPairFactory", "memory_pair"]


@runtime_checkable
class StepTransport(Protocol):
    """One side's end of the per-step link to its peer."""

    def send(self, step: int, msgs: Mapping[str, PeerMessage]) -> None:
        """Send this side's messages (one per joint) of step ``step`` to the peer."""
        ...

    def recv(self) -> tuple[int, dict[str, PeerMessage]] | None:
        """The peer's oldest undelivered ``(step, msgs)``, or ``None`` if none arrived."""
        ...


StepTransportPairFactory = Callable[[], tuple[StepTransport, StepTransport]]


class MemoryPeer:
    """An in-memory step transport (FIFO, lossless, zero delay)."""

    __slots__ = ("_inbox", "_peer")

    def __init__(self) -> None:
        self._inbox: deque[tuple[int, dict[str, PeerMessage]]] = deque()
        self._peer: MemoryPeer | None = None

    def send(self, step: int, msgs: Mapping[str, PeerMessage]) -> None:
        """Deliver ``(step, msgs)`` to the connected peer's inbox (zero delay)."""
        if self._peer is None:
            raise RuntimeError("MemoryPeer: not connected; build the pair with memory_pair()")
        self._peer._inbox.append((step, dict(msgs)))

    def recv(self) -> tuple[int, dict[str, PeerMessage]] | None:
        """The oldest undelivered ``(step, msgs)``, or None when the inbox is empty."""
        inbox = self._inbox
        return inbox.popleft() if inbox else None


def memory_pair() -> tuple[MemoryPeer, MemoryPeer]:
    """``(leader, follower)`` step transports connected to each other in memory."""
    a, b = MemoryPeer(), MemoryPeer()
    a._peer, b._peer = b, a
    return a, b
