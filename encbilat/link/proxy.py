"""A tiny UDP impairment proxy for real-time node tests.

The proxy binds ``listen``; the first datagram from an address other than
``forward_to`` makes that address the *client*. Client→``forward_to`` is the
forward direction, ``forward_to``→client the backward one; each direction has its
own :class:`~encbilat.link.ImpairmentPipeline` (seeded ``seed`` and ``seed + 1``),
with second-based delays on the real monotonic clock. Both nodes simply use the
proxy's address as their peer.

Setting :attr:`ImpairmentProxy.cut` cuts the link (both directions) until it is
cleared, as a pulled cable would. For tests, :meth:`ImpairmentProxy.reconfigure`
swaps the impairment mid-run, :attr:`ImpairmentProxy.taps` keeps the last datagrams
received per direction, and :meth:`ImpairmentProxy.inject` sends a datagram from the
proxy's own socket (so the receiving node sees it coming from its peer address).

It runs in a daemon thread and is bounded: it stops by itself after
``max_packets`` datagrams or ``max_seconds``, or when :meth:`ImpairmentProxy.close`
is called (also on leaving a ``with`` block).

Example:
    >>> from encbilat.link import ImpairmentConfig, UdpTransport
    >>> server = UdpTransport(("127.0.0.1", 0))
    >>> with ImpairmentProxy(("127.0.0.1", 0), server.local_address,
    ...                      ImpairmentConfig(seed=3)) as proxy:
    ...     client = UdpTransport(("127.0.0.1", 0), peer=proxy.address)
    ...     server.peer = proxy.address
    ...     client.send(b"ping")
    ...     # ... server.recv() returns b"ping" once the thread forwarded it
    ...     client.close()
    >>> server.close()
"""

from __future__ import annotations

import queue
import select
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Literal

from encbilat.errors import ConfigError
from encbilat.link.impairment import ImpairmentConfig, ImpairmentPipeline
from encbilat.link.transport import MAX_DATAGRAM, Address, resolve_udp_address

__all__ = ["ImpairmentProxy"]

_POLL_S = 0.02


class ImpairmentProxy:
    """Forward UDP datagrams between a client and ``forward_to``, impaired.

    Args:
        listen: ``(host, port)`` to bind (port 0: pick one; see :attr:`address`).
        forward_to: ``(host, port)`` of the server side.
        config: the impairment (second-based delays only; step delays are refused).
        directions: which direction(s) are impaired: ``"both"``, ``"forward"``
            (client → server) or ``"backward"``; the other passes unchanged.
        max_packets: stop after this many received datagrams.
        max_seconds: stop after this long.
    """

    def __init__(
        self,
        listen: Address,
        forward_to: Address,
        config: ImpairmentConfig | None = None,
        *,
        directions: Literal["both", "forward", "backward"] = "both",
        max_packets: int = 1_000_000,
        max_seconds: float = 600.0,
    ) -> None:
        config = config or ImpairmentConfig()
        if config.delay_steps or config.jitter_steps:
            raise ConfigError(
                "the UDP proxy runs on wall time; use delay_s/jitter_s, not step delays"
            )
        if directions not in ("both", "forward", "backward"):
            raise ConfigError(f"directions must be both/forward/backward, got {directions!r}")
        if max_packets < 1 or not 0 < max_seconds <= 86400:
            raise ConfigError("max_packets must be >= 1 and max_seconds in (0, 86400]")
        family, sockaddr = resolve_udp_address(listen[0], listen[1])
        _, fwd = resolve_udp_address(forward_to[0], forward_to[1], family)
        self._forward_to = fwd
        self._forward_key = (fwd[0], fwd[1])
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if family == socket.AF_INET6:
                self._sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            self._sock.bind(sockaddr)
        except OSError as exc:
            self._sock.close()
            raise ConfigError(f"cannot bind proxy to {listen!r}: {exc.strerror or exc}") from None
        self._sock.setblocking(False)
        name = self._sock.getsockname()
        self.address: Address = (name[0], name[1])
        self._client: tuple | None = None
        impair_fwd = directions in ("both", "forward")
        impair_bwd = directions in ("both", "backward")
        plain = ImpairmentConfig(seed=config.seed)
        self.forward = ImpairmentPipeline(config if impair_fwd else plain)
        self.backward = ImpairmentPipeline(_reseed(config, 1) if impair_bwd else plain)
        self.max_packets = max_packets
        self.max_seconds = float(max_seconds)
        self.counts: Counter[str] = Counter()
        self._stop = threading.Event()
        self.cut = threading.Event()
        """Set to cut the link: every datagram is dropped (counted "cut") until cleared."""
        self._directions = directions
        self._ops: queue.SimpleQueue[tuple[Callable[[], object], list, threading.Event]] = \
            queue.SimpleQueue()
        self.taps: dict[str, deque[bytes]] = {"forward": deque(maxlen=64),
                                              "backward": deque(maxlen=64)}
        """The last 64 datagrams received per direction (before impairment)."""
        self._thread = threading.Thread(target=self._run, name="encbilat-impair-proxy",
                                        daemon=True)
        self._thread.start()

    def __enter__(self) -> ImpairmentProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def running(self) -> bool:
        """True while the forwarding thread runs."""
        return self._thread.is_alive()

    def _send(self, data: bytes, to: tuple) -> None:
        try:
            self._sock.sendto(data, to)
            self.counts["sent"] += 1
        except OSError:
            self.counts["send_errors"] += 1

    def _run(self) -> None:
        deadline = time.monotonic() + self.max_seconds
        received = 0
        try:
            while not self._stop.is_set():
                self._run_ops()
                now = time.monotonic()
                if now >= deadline or received >= self.max_packets:
                    break
                waits = [deadline - now, _POLL_S]
                for pipe in (self.forward, self.backward):
                    due = pipe.next_due()
                    if due is not None:
                        waits.append(max(0.0, due - now))
                readable, _, _ = select.select([self._sock], [], [], max(0.0, min(waits)))
                now = time.monotonic()
                if readable:
                    for _ in range(256):
                        try:
                            data, source = self._sock.recvfrom(MAX_DATAGRAM)
                        except BlockingIOError:
                            break
                        except OSError:
                            self.counts["recv_errors"] += 1
                            continue
                        received += 1
                        self.counts["received"] += 1
                        if self.cut.is_set():
                            # A cut link: learn the client, deliver nothing either way.
                            self.counts["cut"] += 1
                            if (source[0], source[1]) != self._forward_key:
                                self._client = source
                            continue
                        if (source[0], source[1]) == self._forward_key:
                            self.taps["backward"].append(data)
                            self.backward.push(data, now)
                        else:
                            self._client = source
                            self.taps["forward"].append(data)
                            self.forward.push(data, now)
                        if received >= self.max_packets:
                            break
                for d in self.forward.pop_due(now):
                    self._send(d, self._forward_to)
                if self._client is not None:
                    for d in self.backward.pop_due(now):
                        self._send(d, self._client)
        finally:
            self._sock.close()

    def _run_ops(self) -> None:
        while True:
            try:
                fn, out, done = self._ops.get_nowait()
            except queue.Empty:
                return
            try:
                out.append(fn())
            except Exception as exc:  # handed back to the caller
                out.append(exc)
            done.set()

    def _call(self, fn: Callable[[], object], timeout: float) -> object:
        if not self.running:
            raise ConfigError("the impairment proxy is not running (closed or expired)")
        out: list = []
        done = threading.Event()
        self._ops.put((fn, out, done))
        if not done.wait(timeout):
            raise TimeoutError("the impairment proxy thread did not answer")
        if isinstance(out[0], Exception):
            raise out[0]
        return out[0]

    def reconfigure(self, config: ImpairmentConfig, *, timeout: float = 2.0
                    ) -> tuple[ImpairmentPipeline, ImpairmentPipeline]:
        """Swap the impairment (same ``directions``) from now on.

        Whatever the old pipelines still hold (delayed or held back for reordering)
        is delivered at once. Returns the old ``(forward, backward)`` pipelines, whose
        :attr:`~ImpairmentPipeline.events` count what they did.

        Example:
            >>> # old_fwd, old_bwd = proxy.reconfigure(ImpairmentConfig(seed=1, replay=0.2))
        """
        if config.delay_steps or config.jitter_steps:
            raise ConfigError(
                "the UDP proxy runs on wall time; use delay_s/jitter_s, not step delays"
            )

        def swap() -> tuple[ImpairmentPipeline, ImpairmentPipeline]:
            old = (self.forward, self.backward)
            for d in self.forward.flush():
                self._send(d, self._forward_to)
            for d in self.backward.flush():
                if self._client is not None:
                    self._send(d, self._client)
            plain = ImpairmentConfig(seed=config.seed)
            self.forward = ImpairmentPipeline(
                config if self._directions in ("both", "forward") else plain)
            self.backward = ImpairmentPipeline(
                _reseed(config, 1) if self._directions in ("both", "backward") else plain)
            return old

        return self._call(swap, timeout)  # type: ignore[return-value]

    def inject(self, data: bytes, *, to: Literal["server", "client"],
               timeout: float = 2.0) -> None:
        """Send ``data`` from the proxy's socket to the server side or the client.

        Raises:
            ConfigError: ``to="client"`` before any client datagram was seen.
        """
        if to not in ("server", "client"):
            raise ConfigError(f"inject: to must be 'server' or 'client', got {to!r}")

        def send() -> None:
            target = self._forward_to if to == "server" else self._client
            if target is None:
                raise ConfigError("inject: no client has sent a datagram yet")
            self._sock.sendto(bytes(data), target)
            self.counts["injected"] += 1

        self._call(send, timeout)

    def close(self, timeout: float = 2.0) -> None:
        """Stop the thread and close the socket (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)


def _reseed(config: ImpairmentConfig, offset: int) -> ImpairmentConfig:
    from dataclasses import replace

    return replace(config, seed=config.seed + offset)
