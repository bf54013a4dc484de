"""Datagram transports behind one interface: UDP and in-memory.

A :class:`DatagramTransport` moves opaque datagrams; it never parses them (the
packet code in :mod:`encbilat.link.receiver` does). ``recv()`` never blocks, and
neither method raises on network conditions (a full buffer, ICMP port-unreachable):
UDP is lossy anyway and the link layer counts what goes missing.

Example:
    >>> a, b = InMemoryTransport.pair()
    >>> a.send(b"hi"); b.recv(), b.recv()
    (b'hi', None)
"""

from __future__ import annotations

import collections
import socket
from typing import Protocol, runtime_checkable

from encbilat.errors import ConfigError

__all__ = [
    "MAX_DATAGRAM",
    "DatagramTransport",
    "InMemoryTransport",
    "SocketTransport",
    "UdpTransport",
    "resolve_udp_address",
]

MAX_DATAGRAM = 65535
"""Largest datagram read by :meth:`UdpTransport.recv`."""

Address = tuple[str, int]
_MAX_RECV_TRIES = 1024  # bound on skipped (foreign/error) datagrams per recv() call


@runtime_checkable
class DatagramTransport(Protocol):
    """What the link layer needs from a transport."""

    def send(self, data: bytes) -> None:
        """Queue one datagram for the peer (never blocks; may drop)."""
        ...

    def recv(self) -> bytes | None:
        """The next received datagram, or ``None`` if none is waiting (never blocks)."""
        ...

    def close(self) -> None:
        """Release resources; further sends are dropped."""
        ...


@runtime_checkable
class SocketTransport(DatagramTransport, Protocol):
    """A transport on a socket (:class:`UdpTransport`): a descriptor to wait on, and a
    count of datagrams dropped for coming from another address than the peer's."""

    foreign: int

    def fileno(self) -> int:
        """The socket's descriptor (for ``select``)."""
        ...


class InMemoryTransport:
    """One end of an in-process datagram pipe (used by the lock-step runner).

    Create both ends with :meth:`pair`. Delivery is immediate, in order, lossless;
    wrap an end in :class:`~encbilat.link.Impairment` for anything else.

    Args:
        maxlen: bound of the inbound queue; the oldest datagram is dropped when full.
    """

    def __init__(self, maxlen: int = 4096) -> None:
        if maxlen < 1:
            raise ConfigError(f"maxlen must be >= 1, got {maxlen}")
        self._inbox: collections.deque[bytes] = collections.deque(maxlen=maxlen)
        self._peer: InMemoryTransport | None = None
        self.closed = False
        self.sent = 0
        self.dropped = 0

    @classmethod
    def pair(cls, maxlen: int = 4096) -> tuple[InMemoryTransport, InMemoryTransport]:
        """Two connected ends ``(a, b)``: what ``a`` sends, ``b`` receives and vice versa."""
        a, b = cls(maxlen), cls(maxlen)
        a._peer, b._peer = b, a
        return a, b

    def send(self, data: bytes) -> None:
        """Deliver ``data`` to the peer's inbox (dropped if either end is closed)."""
        peer = self._peer
        if self.closed or peer is None or peer.closed:
            self.dropped += 1
            return
        if len(peer._inbox) == peer._inbox.maxlen:
            peer.dropped += 1
        peer._inbox.append(bytes(data))
        self.sent += 1

    def recv(self) -> bytes | None:
        """Pop the oldest waiting datagram, or ``None``."""
        if self._inbox:
            return self._inbox.popleft()
        return None

    def pending(self) -> int:
        """Datagrams waiting in this end's inbox."""
        return len(self._inbox)

    def close(self) -> None:
        """Close this end; pending datagrams are discarded."""
        self.closed = True
        self._inbox.clear()


def resolve_udp_address(host: str, port: int, family: int = 0) -> tuple[int, tuple]:
    """Resolve ``(host, port)`` to ``(family, sockaddr)`` for a UDP socket.

    Raises:
        ConfigError: if the address cannot be resolved.
    """
    try:
        infos = socket.getaddrinfo(host, port, family, socket.SOCK_DGRAM, 0,
                                   socket.AI_NUMERICSERV)
    except (socket.gaierror, UnicodeError, OverflowError, TypeError) as exc:
        raise ConfigError(
            f"cannot resolve UDP address ({host!r}, {port!r}): {exc}; expected e.g. "
            "('127.0.0.1', 5600) or ('::1', 5600)"
        ) from None
    fam, _, _, _, sockaddr = infos[0]
    return fam, sockaddr


class UdpTransport:
    """A non-blocking UDP socket bound to ``local`` that talks to ``peer``.

    Works with IPv4 and IPv6 (``"127.0.0.1"``, ``"::1"`` or any local address).
    Datagrams from any other source address are dropped (counted in
    :attr:`foreign`), so a stray sender cannot even reach the MAC check.

    Args:
        local: ``(host, port)`` to bind; port 0 picks a free port
            (see :attr:`local_address`).
        peer: ``(host, port)`` of the peer; may be set later via :attr:`peer`.
        accept_any_source: accept datagrams from any address (the MAC still
            authenticates them).

    Example:
        >>> a = UdpTransport(("127.0.0.1", 0))
        >>> b = UdpTransport(("127.0.0.1", 0), peer=a.local_address)
        >>> a.peer = b.local_address
        >>> a.close(); b.close()
    """

    def __init__(
        self,
        local: Address,
        peer: Address | None = None,
        *,
        accept_any_source: bool = False,
        rcvbuf: int | None = None,
    ) -> None:
        family, sockaddr = resolve_udp_address(local[0], local[1])
        self.family = family
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if family == socket.AF_INET6:
                self._sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            if rcvbuf:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            self._sock.bind(sockaddr)
        except OSError as exc:
            self._sock.close()
            raise ConfigError(
                f"cannot bind UDP socket to {local!r}: {exc.strerror or exc}; "
                "is the port in use or the address not on this host?"
            ) from None
        self._sock.setblocking(False)
        self.accept_any_source = accept_any_source
        self._peer: tuple | None = None
        self._peer_key: tuple[str, int] | None = None
        if peer is not None:
            self.peer = peer
        self.closed = False
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self.recv_errors = 0
        self.foreign = 0

    def __repr__(self) -> str:
        state = "closed" if self.closed else f"local={self.local_address}"
        return f"UdpTransport({state}, peer={self._peer_key})"

    @property
    def local_address(self) -> Address:
        """The bound ``(host, port)`` (the real port when bound to 0)."""
        name = self._sock.getsockname()
        return (name[0], name[1])

    @property
    def peer(self) -> Address | None:
        """The peer ``(host, port)``; assignable (resolved in this socket's family)."""
        return self._peer_key

    @peer.setter
    def peer(self, address: Address) -> None:
        _, sockaddr = resolve_udp_address(address[0], address[1], self.family)
        self._peer = sockaddr
        self._peer_key = (sockaddr[0], sockaddr[1])

    def fileno(self) -> int:
        """The socket's file descriptor (for ``select``/``selectors``)."""
        return self._sock.fileno()

    def send(self, data: bytes) -> None:
        """Send one datagram to the peer; errors are counted, never raised."""
        if self.closed:
            return
        if self._peer is None:
            raise ConfigError("UdpTransport has no peer address; set transport.peer first")
        try:
            self._sock.sendto(data, self._peer)
            self.sent += 1
        except OSError:
            # BlockingIOError (buffer full), ConnectionRefusedError (ICMP), ... : a loss.
            self.send_errors += 1

    def recv(self) -> bytes | None:
        """The next datagram from the peer, or ``None`` if none is waiting."""
        if self.closed:
            return None
        for _ in range(_MAX_RECV_TRIES):
            try:
                data, source = self._sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                return None
            except OSError:
                # e.g. ConnectionRefusedError from an earlier ICMP port-unreachable.
                self.recv_errors += 1
                continue
            if not self.accept_any_source and (source[0], source[1]) != self._peer_key:
                self.foreign += 1
                continue
            self.received += 1
            return data
        return None

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if not self.closed:
            self.closed = True
            self._sock.close()
