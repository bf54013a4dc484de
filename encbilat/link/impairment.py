"""Seeded, deterministic network impairment: delay, jitter, loss, duplication,
reordering and tampering (bit flips, c2 scaling, replay, forgery).

:class:`Impairment` wraps any :class:`~encbilat.link.DatagramTransport` and is one
itself. By default it impairs what its owner *receives* (``direction="recv"``), so
the receiving node's polling drives it; ``direction="send"`` impairs what it sends.
Delays are counted either in steps (``delay_steps``/``jitter_steps``, advanced by
:meth:`Impairment.tick`, for the lock-step runner) or in seconds
(``delay_s``/``jitter_s``, against an injectable ``clock`` so tests stay
deterministic). All random draws come from one ``random.Random(seed)``.

What it did is counted in :attr:`ImpairmentPipeline.events`: ``lost``,
``duplicated``, ``reordered``, ``bitflip``, ``scale_c2``, ``replayed``, ``forged``,
``delayed``, ``overflow`` and ``delivered``.

Example:
    >>> from encbilat.link import InMemoryTransport
    >>> a, b = InMemoryTransport.pair()
    >>> rx = Impairment(b, seed=1, duplicate=1.0)
    >>> a.send(b"x"); rx.recv(), rx.recv(), rx.recv()
    (b'x', b'x', None)
"""

from __future__ import annotations

import heapq
import random
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Literal

from encbilat.errors import ConfigError
from encbilat.link.packet import HEADER_BYTES, TAG_BYTES, PacketType
from encbilat.link.transport import DatagramTransport

__all__ = ["Impairment", "ImpairmentConfig", "ImpairmentPipeline"]

_PROBABILITIES = ("loss", "duplicate", "reorder", "bitflip", "scale_c2", "replay", "forge")
_BODY_OFFSET = 18  # first byte after version, type and session id: only the MAC catches it


@dataclass(frozen=True, slots=True)
class ImpairmentConfig:
    """What an impairment does; every probability is per datagram, in [0, 1].

    Attributes:
        seed: seed of the private random generator.
        delay_steps, jitter_steps: delay in steps plus a uniform extra 0..jitter_steps.
        delay_s, jitter_s: delay in seconds plus a uniform extra in [0, jitter_s].
        loss: drop the datagram.
        duplicate: deliver it twice.
        reorder: hold it back until ``reorder_depth`` later datagrams were delivered.
        reorder_depth: see ``reorder``.
        bitflip: flip one random bit (in bytes >= 18 if ``bitflip_region="body"``,
            i.e. where only the MAC can notice; anywhere if ``"any"``).
        scale_c2: multiply one ciphertext's c2 by ``scale_factor`` mod p (encrypted
            data packets only; needs ``group``). With the default factor 4 (a QR)
            the result is still a valid group element, so only the MAC catches it.
        replay: after delivering a datagram, also re-deliver a copy of one of the
            last ``replay_depth`` delivered datagrams.
        forge: also deliver a forgery: the datagram's header with random payload
            and tag (the right length, so only the MAC catches it).
        group: the ElGamal group, for ``scale_c2``.
        max_queue: bound on datagrams in flight; excess are dropped ("overflow").
    """

    seed: int = 0
    delay_steps: int = 0
    jitter_steps: int = 0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_depth: int = 1
    bitflip: float = 0.0
    bitflip_region: Literal["body", "any"] = "body"
    scale_c2: float = 0.0
    scale_factor: int = 4
    replay: float = 0.0
    replay_depth: int = 8
    forge: float = 0.0
    group: Any = None
    max_queue: int = 4096

    def __post_init__(self) -> None:
        for name in _PROBABILITIES:
            v = getattr(self, name)
            if not isinstance(v, int | float) or not 0.0 <= float(v) <= 1.0:
                raise ConfigError(f"impairment {name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_steps", "jitter_steps", "reorder_depth", "replay_depth", "max_queue"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"impairment {name} must be an int >= 0, got {v!r}")
        if self.reorder_depth < 1 or self.replay_depth < 1 or self.max_queue < 1:
            raise ConfigError("reorder_depth, replay_depth and max_queue must be >= 1")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not 0.0 <= float(v) < 3600.0:
                raise ConfigError(f"impairment {name} must be seconds in [0, 3600), got {v!r}")
        if (self.delay_steps or self.jitter_steps) and (self.delay_s or self.jitter_s):
            raise ConfigError("use either step delays or second delays, not both")
        if self.bitflip_region not in ("body", "any"):
            raise ConfigError(
                f"bitflip_region must be 'body' or 'any', got {self.bitflip_region!r}"
            )
        if self.scale_c2 and self.group is None:
            raise ConfigError("scale_c2 needs the session's group: ImpairmentConfig(group=...)")

    @property
    def time_based(self) -> bool:
        """True if delays are in seconds."""
        return bool(self.delay_s or self.jitter_s)


@dataclass(slots=True)
class _Held:
    data: bytes
    countdown: int


class ImpairmentPipeline:
    """The transport-free core: push datagrams in, pop the ones that are due.

    Args:
        config: the :class:`ImpairmentConfig`.

    ``now`` is a step count (step delays) or seconds (second delays), supplied by
    the caller on every call.
    """

    def __init__(self, config: ImpairmentConfig) -> None:
        self.config = config
        self._rng = random.Random(config.seed)
        self._heap: list[tuple[float, int, bytes, bool]] = []
        self._order = 0
        self._held: list[_Held] = []
        self._history: deque[bytes] = deque(maxlen=config.replay_depth)
        self.events: Counter[str] = Counter()

    def in_flight(self) -> int:
        """Datagrams scheduled or held back."""
        return len(self._heap) + len(self._held)

    def _chance(self, p: float) -> bool:
        # Always draw, so the random stream does not depend on which features are on.
        return self._rng.random() < p

    def _delay(self) -> float:
        c = self.config
        if c.time_based:
            return float(c.delay_s) + (self._rng.uniform(0.0, float(c.jitter_s)) if c.jitter_s
                                       else 0.0)
        return float(c.delay_steps + (self._rng.randint(0, c.jitter_steps) if c.jitter_steps
                                      else 0))

    def _schedule(self, data: bytes, now: float, reorder: bool) -> None:
        if self.in_flight() >= self.config.max_queue:
            self.events["overflow"] += 1
            return
        delay = self._delay()
        if delay > 0:
            self.events["delayed"] += 1
        heapq.heappush(self._heap, (now + delay, self._order, data, reorder))
        self._order += 1

    def _flip(self, data: bytes) -> bytes:
        start = _BODY_OFFSET if self.config.bitflip_region == "body" else 0
        if len(data) <= start:
            start = 0
        buf = bytearray(data)
        bit = self._rng.randrange(start * 8, len(buf) * 8)
        buf[bit // 8] ^= 1 << (bit % 8)
        return bytes(buf)

    def _scale(self, data: bytes) -> bytes | None:
        group = self.config.group
        n = int(group.byte_length)
        if len(data) != HEADER_BYTES + 8 * n + TAG_BYTES or data[1] != PacketType.DATA:
            return None
        i = self._rng.randrange(4)
        off = HEADER_BYTES + i * 2 * n + n
        p = int(group.p)
        c2 = int.from_bytes(data[off : off + n], "big")
        c2 = (c2 * self.config.scale_factor) % p
        return data[:off] + c2.to_bytes(n, "big") + data[off + n :]

    def push(self, data: bytes, now: float) -> None:
        """Impair one datagram sent at ``now``."""
        c = self.config
        data = bytes(data)
        lose, dup, reorder = self._chance(c.loss), self._chance(c.duplicate), self._chance(
            c.reorder)
        flip, scale, forge = self._chance(c.bitflip), self._chance(c.scale_c2), self._chance(
            c.forge)
        if lose:
            self.events["lost"] += 1
            return
        if flip and data:
            data = self._flip(data)
            self.events["bitflip"] += 1
        if scale:
            scaled = self._scale(data)
            if scaled is not None:
                data = scaled
                self.events["scale_c2"] += 1
        if reorder:
            self.events["reordered"] += 1
        self._schedule(data, now, reorder)
        if dup:
            self.events["duplicated"] += 1
            self._schedule(data, now, False)
        if forge and len(data) > HEADER_BYTES:
            fake = data[:HEADER_BYTES] + self._rng.randbytes(len(data) - HEADER_BYTES)
            self.events["forged"] += 1
            self._schedule(fake, now, False)

    def _deliver(self, data: bytes, out: list[bytes]) -> None:
        out.append(data)
        self.events["delivered"] += 1
        self._history.append(data)

    def pop_due(self, now: float) -> list[bytes]:
        """Datagrams whose delivery time is ``<= now``, in delivery order.

        A reordered datagram is delivered right after the ``reorder_depth``-th
        datagram scheduled after it (held ones included), so its displacement is
        exactly ``reorder_depth`` (unless :meth:`flush` releases it earlier).
        """
        out: list[bytes] = []
        while self._heap and self._heap[0][0] <= now:
            _, _, data, reorder = heapq.heappop(self._heap)
            for h in self._held:
                h.countdown -= 1
            if reorder:
                self._held.append(_Held(data, self.config.reorder_depth))
            else:
                self._deliver(data, out)
                if self._chance(self.config.replay) and self._history:
                    out.append(self._rng.choice(list(self._history)))
                    self.events["replayed"] += 1
            ready = [h for h in self._held if h.countdown <= 0]
            if ready:
                self._held = [h for h in self._held if h.countdown > 0]
                for h in ready:
                    self._deliver(h.data, out)
        return out

    def next_due(self) -> float | None:
        """When the next scheduled datagram is due (None if none is scheduled)."""
        return self._heap[0][0] if self._heap else None

    def flush(self) -> list[bytes]:
        """Everything in flight, delays and holds ignored."""
        out: list[bytes] = []
        while self._heap:
            _, _, data, _ = heapq.heappop(self._heap)
            out.append(data)
        out.extend(h.data for h in self._held)
        self._held = []
        self.events["delivered"] += len(out)
        return out


class Impairment:
    """A :class:`~encbilat.link.DatagramTransport` that impairs another one.

    Args:
        transport: the wrapped transport.
        config: an :class:`ImpairmentConfig`; or give its fields as keywords
            (``seed=``, ``loss=``, ...). ``jitter=`` is accepted as an alias of
            ``jitter_s`` when ``delay_s`` is given, else of ``jitter_steps``.
        direction: ``"recv"`` (impair what arrives) or ``"send"`` (what leaves).
        clock: seconds source for ``delay_s``/``jitter_s`` (default
            :func:`time.monotonic`); inject a fake for deterministic tests.

    Example:
        >>> from encbilat.link import InMemoryTransport
        >>> a, b = InMemoryTransport.pair()
        >>> rx = Impairment(b, seed=0, delay_steps=2)
        >>> a.send(b"x"); rx.recv()
        >>> rx.tick(); rx.tick(); rx.recv()
        b'x'
    """

    def __init__(
        self,
        transport: DatagramTransport,
        config: ImpairmentConfig | None = None,
        *,
        direction: Literal["recv", "send"] = "recv",
        clock: Callable[[], float] | None = None,
        **options: Any,
    ) -> None:
        if config is None:
            if "jitter" in options:  # alias in the unit of the configured delay
                jitter = options.pop("jitter")
                if options.get("delay_s"):
                    options["jitter_s"] = jitter
                else:
                    options["jitter_steps"] = jitter
            names = {f.name for f in fields(ImpairmentConfig)}
            unknown = sorted(set(options) - names)
            if unknown:
                raise ConfigError(
                    f"unknown impairment option(s) {unknown}; expected some of {sorted(names)}"
                )
            config = ImpairmentConfig(**options)
        elif options:
            raise ConfigError("pass either config= or keyword options, not both")
        if direction not in ("recv", "send"):
            raise ConfigError(f"direction must be 'recv' or 'send', got {direction!r}")
        self.inner = transport
        self.config = config
        self.direction = direction
        self.pipeline = ImpairmentPipeline(config)
        self._clock = clock or time.monotonic
        self._steps = 0
        self._out: deque[bytes] = deque()

    @property
    def events(self) -> Counter[str]:
        """What the impairment did (see the module docstring)."""
        return self.pipeline.events

    def _now(self) -> float:
        return float(self._clock()) if self.config.time_based else float(self._steps)

    def _release(self) -> None:
        due = self.pipeline.pop_due(self._now())
        if self.direction == "send":
            for d in due:
                self.inner.send(d)
        else:
            self._out.extend(due)

    def tick(self, steps: int = 1) -> None:
        """Advance the step clock (step delays) and release what became due."""
        self._steps += steps
        self._release()

    def advance_to(self, step: int) -> None:
        """Set the step clock to ``step`` (never backwards) and release what is due.

        :class:`~encbilat.link.PeerChannel` calls this from ``send(step, ...)``, so
        step delays follow the control step without explicit :meth:`tick` calls.
        """
        if step > self._steps:
            self._steps = step
        self._release()

    def send(self, data: bytes) -> None:
        """Send (impaired if ``direction="send"``)."""
        if self.direction == "send":
            self.pipeline.push(data, self._now())
            self._release()
        else:
            self.inner.send(data)

    def recv(self) -> bytes | None:
        """Receive (impaired if ``direction="recv"``); never blocks."""
        if self.direction == "recv":
            while True:
                d = self.inner.recv()
                if d is None:
                    break
                self.pipeline.push(d, self._now())
            self._release()
            return self._out.popleft() if self._out else None
        self._release()
        return self.inner.recv()

    def flush(self) -> None:
        """Deliver everything in flight now (ignores delays and reorder holds)."""
        due = self.pipeline.flush()
        if self.direction == "send":
            for d in due:
                self.inner.send(d)
        else:
            self._out.extend(due)

    def fileno(self) -> int:
        """The wrapped transport's file descriptor (if it has one)."""
        return self.inner.fileno()  # type: ignore[attr-defined]

    def close(self) -> None:
        """Close the wrapped transport and drop what is in flight."""
        self._out.clear()
        self.inner.close()
