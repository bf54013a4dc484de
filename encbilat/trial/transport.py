"""The transport between the two sides of a lock-step trial: a tiny protocol.

One endpoint per side. Per step k each side calls ``send(k, msgs)`` with its per-joint
:class:`~encbilat.control.interface.PeerMessage` dict, then ``recv()`` for the peer's.
``recv`` returns ``None`` when nothing has arrived (the runner then holds the last input
and flags ``stale_input``). The link layer puts authenticated packets behind the same
two methods.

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
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from encbilat.control.interface import PeerMessage

__all__ = ["Endpoint", "EndpointPairFactory", "MemoryEndpoint", "memory_pair"]


@runtime_checkable
class Endpoint(Protocol):
    """One side's end of the link."""

    def send(self, step: int, msgs: dict[str, PeerMessage]) -> None:
        """Send this side's messages of step ``step`` to the peer."""
        ...

    def recv(self) -> tuple[int, dict[str, PeerMessage]] | None:
        """The oldest undelivered ``(step, msgs)`` from the peer, or None."""
        ...


EndpointPairFactory = Callable[[], tuple[Endpoint, Endpoint]]


class MemoryEndpoint:
    """An in-memory endpoint (FIFO, lossless, zero delay)."""

    __slots__ = ("_inbox", "_peer")

    def __init__(self) -> None:
        self._inbox: deque[tuple[int, dict[str, PeerMessage]]] = deque()
        self._peer: MemoryEndpoint | None = None

    def send(self, step: int, msgs: dict[str, PeerMessage]) -> None:
        """Deliver ``(step, msgs)`` to the connected peer's inbox (zero delay)."""
        if self._peer is None:
            raise RuntimeError("MemoryEndpoint: not connected; build endpoints with memory_pair()")
        self._peer._inbox.append((step, msgs))

    def recv(self) -> tuple[int, dict[str, PeerMessage]] | None:
        """The oldest undelivered ``(step, msgs)``, or None when the inbox is empty."""
        inbox = self._inbox
        return inbox.popleft() if inbox else None


def memory_pair() -> tuple[MemoryEndpoint, MemoryEndpoint]:
    """``(leader_endpoint, follower_endpoint)`` connected to each other in memory."""
    a, b = MemoryEndpoint(), MemoryEndpoint()
    a._peer, b._peer = b, a
    return a, b
