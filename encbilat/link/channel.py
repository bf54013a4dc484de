"""Per-step peer messages over authenticated packets: :class:`PeerChannel`.

:class:`PeerChannel` implements the one step transport,
:class:`~encbilat.link.peer.StepTransport` (``send(step, msgs)`` /
``recv() -> (step, msgs) | None``), over :class:`~encbilat.link.LinkSender`,
:class:`~encbilat.link.LinkReceiver` and any :class:`~encbilat.link.DatagramTransport`
(in-memory, UDP, impaired), with the hello / key-announce / key-ack / heartbeat / stop
bookkeeping of one side.

Neither runner uses it today: the lock-step runner talks through
:func:`~encbilat.link.peer.memory_pair` (its servo-on preroll numbers steps negatively,
which the u64 packet step cannot carry), and the real-time node
(:mod:`encbilat.node.loop`) drives :class:`~encbilat.link.LinkSender` and
:class:`~encbilat.link.LinkReceiver` on its own clock. It is the step-level packet link
for scripts and tests that exercise the link end to end (handshake, rotation epochs,
impairment, rejection counts).

Example:
    >>> from encbilat.control.interface import PeerMessage
    >>> from encbilat.link import InMemoryTransport, LinkConfig, new_link_secret
    >>> cfg = LinkConfig(session_id=bytes(16), mode="plain")
    >>> s = new_link_secret()
    >>> a, b = InMemoryTransport.pair()
    >>> leader = PeerChannel(a, secret=s, config=cfg, role="leader")
    >>> follower = PeerChannel(b, secret=s, config=cfg, role="follower")
    >>> leader.send(0, {"yaw": PeerMessage(0.5, 0.0), "pitch": PeerMessage(0.2, 0.0)})
    >>> step, msgs = follower.recv()
    >>> step, msgs["yaw"].theta
    (0, 0.5)
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from encbilat.control.interface import PeerMessage
from encbilat.errors import ConfigError
from encbilat.link.impairment import Impairment
from encbilat.link.packet import (
    JOINTS,
    HeartbeatPayload,
    HelloPayload,
    KeyAckPayload,
    KeyAnnouncePayload,
    LinkConfig,
    NodeStateCode,
    Packet,
    PacketType,
    StopPayload,
    StopReason,
)
from encbilat.link.receiver import LinkReceiver
from encbilat.link.secret import DirectionKeys, derive_direction_keys, new_link_secret
from encbilat.link.sender import LinkSender
from encbilat.link.transport import DatagramTransport, InMemoryTransport
from encbilat.types import Role

if TYPE_CHECKING:  # pragma: no cover - typing only
    from encbilat.link.impairment import ImpairmentConfig

__all__ = ["PeerChannel"]

_MAX_PER_RECV = 1024  # bound on datagrams examined per recv() call


class PeerChannel:
    """Adapts ``dict[str, PeerMessage]`` per step to packets on a datagram transport.

    Args:
        transport: any :class:`~encbilat.link.DatagramTransport`.
        secret: the 32-byte link secret (or ``keys``).
        config: the session's :class:`~encbilat.link.LinkConfig` (mode, group).
        role: this side's role.
        public_key: this side's :class:`~encbilat.crypto.PublicKey` (encrypted mode;
            sent in hello / key-announce).
        own_epoch: epoch of this side's current key (what incoming data must be
            under; also the header epoch of heartbeats/stops).
        on_reject: called with each rejection reason (for the run record).

    Attributes:
        sender, receiver: the underlying :class:`LinkSender` / :class:`LinkReceiver`.
        control: non-data packets accepted so far (hello, key-announce, key-ack,
            heartbeat, stop), oldest first, bounded to 256; the node consumes them.
        peer_keys: the peer's public keys by epoch, from hello / key-announce.
        peer_switch_steps: per announced peer epoch, the step at which the peer
            switches to it.
        peer_acked: epochs of this side's key the peer acknowledged.
        peer_state: last heartbeat state code (None before the first).
        peer_stop: the peer's stop reason code, once a stop arrived.
    """

    def __init__(
        self,
        transport: DatagramTransport,
        *,
        secret: bytes | None = None,
        config: LinkConfig,
        role: Role,
        public_key: Any = None,
        own_epoch: int = 0,
        keys: DirectionKeys | None = None,
        on_reject: Callable[[str], None] | None = None,
        joints: Sequence[str] = JOINTS,
    ) -> None:
        self.joints = tuple(joints)
        if len(self.joints) != config.joints:
            raise ConfigError(f"PeerChannel: {len(self.joints)} joint names for a session of "
                              f"{config.joints} joints (LinkConfig.joints)")  # fmt: skip
        if keys is None:
            if secret is None:
                raise ConfigError("PeerChannel needs secret= (the link secret) or keys=")
            keys = derive_direction_keys(secret, config.session_id)
        if config.mode == "encrypted" and public_key is None:
            raise ConfigError("PeerChannel in encrypted mode needs this side's public_key=")
        self.transport = transport
        self.config = config
        self.role: Role = role
        self.public_key = public_key
        self.own_epoch = int(own_epoch)
        self.sender = LinkSender(None, config, role, keys=keys)
        self.receiver = LinkReceiver(
            None, config, role, keys=keys, valid_epochs=(self.own_epoch,), on_reject=on_reject
        )
        self.control: deque[Packet] = deque(maxlen=256)
        self.peer_keys: dict[int, Any] = {}
        self.peer_switch_steps: dict[int, int] = {}
        self.peer_acked: set[int] = set()
        self.peer_state: int | None = None
        self.peer_stop: int | None = None

    def __repr__(self) -> str:
        return f"PeerChannel(role={self.role!r}, mode={self.config.mode!r})"

    @classmethod
    def pair(
        cls,
        config: LinkConfig,
        *,
        secret: bytes | None = None,
        leader_public_key: Any = None,
        follower_public_key: Any = None,
        leader_impairment: ImpairmentConfig | None = None,
        follower_impairment: ImpairmentConfig | None = None,
    ) -> tuple[PeerChannel, PeerChannel]:
        """``(leader, follower)`` channels over an in-memory pair (lock-step runs).

        Args:
            config: the session's link configuration.
            secret: the link secret (default: a fresh one).
            leader_public_key, follower_public_key: each side's own public key
                (encrypted mode).
            leader_impairment, follower_impairment: impair what that side
                receives (step delays follow ``send(step, ...)``).

        Example:
            >>> cfg = LinkConfig(session_id=bytes(16), mode="plain")
            >>> leader, follower = PeerChannel.pair(cfg)
            >>> leader.role, follower.role
            ('leader', 'follower')
        """

        secret = new_link_secret() if secret is None else secret
        a, b = InMemoryTransport.pair()
        ta: DatagramTransport = a if leader_impairment is None else Impairment(
            a, leader_impairment)
        tb: DatagramTransport = b if follower_impairment is None else Impairment(
            b, follower_impairment)
        return (
            cls(ta, secret=secret, config=config, role="leader",
                public_key=leader_public_key),
            cls(tb, secret=secret, config=config, role="follower",
                public_key=follower_public_key),
        )

    @property
    def rejections(self) -> Counter[str]:
        """Rejected datagrams by reason (the receiver's counter)."""
        return self.receiver.rejections

    def set_valid_epochs(self, epochs: Iterable[int]) -> None:
        """Which epochs of this side's key incoming data may be under."""
        self.receiver.set_valid_epochs(epochs)

    # ------------------------------------------------------------------ send

    def send(self, step: int, msgs: Mapping[str, PeerMessage]) -> None:
        """Send this side's ``msgs`` (keys ``"yaw"`` and ``"pitch"``) for ``step``.

        In encrypted mode the fields are Ciphertexts under the *receiver's* key and
        every message carries the same ``epoch``. Also sets the receiver's own
        step (staleness reference) to ``step`` and, if the transport has
        ``advance_to`` (an :class:`~encbilat.link.Impairment`), its step clock.

        Raises:
            ConfigError: missing joints, mixed epochs or values of the wrong kind.
        """
        joints = self.joints
        missing = [j for j in joints if j not in msgs]
        if missing:
            raise ConfigError(f"PeerChannel.send needs messages for {joints}, missing {missing}")
        epochs = {int(msgs[j].epoch) for j in joints}
        if len(epochs) != 1:
            raise ConfigError(f"all joints' messages must share one key epoch, got {epochs}")
        values = [v for j in joints for v in (msgs[j].theta, msgs[j].tau_e)]
        datagram = self.sender.pack_data(step, values, epoch=epochs.pop())
        self.receiver.current_step = max(step, self.receiver.current_step or 0)
        if isinstance(self.transport, Impairment):  # step delays follow the step
            self.transport.advance_to(step)
        self.transport.send(datagram)

    def send_hello(self, step: int = 0) -> None:
        """Announce this side's role, group and current public key."""
        self.transport.send(
            self.sender.pack_hello(step, public_key=self.public_key, epoch=self.own_epoch)
        )

    def send_key_announce(self, step: int, *, public_key: Any, epoch: int,
                          switch_step: int) -> None:
        """Announce this side's rotated key; the peer encrypts under it from ``switch_step``."""
        self.transport.send(self.sender.pack_key_announce(
            step, public_key=public_key, epoch=epoch, switch_step=switch_step))

    def send_key_ack(self, step: int, *, epoch: int) -> None:
        """Acknowledge the peer's announced ``epoch``."""
        self.transport.send(self.sender.pack_key_ack(step, epoch=epoch))

    def send_heartbeat(self, step: int, *, state: int = NodeStateCode.RUNNING) -> None:
        """Send a heartbeat with this side's state code."""
        self.transport.send(self.sender.pack_heartbeat(step, state=state, epoch=self.own_epoch))

    def send_stop(self, step: int, *, reason: int = StopReason.NORMAL) -> None:
        """Tell the peer this side stops."""
        self.transport.send(self.sender.pack_stop(step, reason=reason, epoch=self.own_epoch))

    # ------------------------------------------------------------------ recv

    def _note(self, packet: Packet) -> None:
        p = packet.payload
        if isinstance(p, HelloPayload):
            self.peer_keys[p.epoch] = p.public_key
        elif isinstance(p, KeyAnnouncePayload):
            self.peer_keys[p.epoch] = p.public_key
            self.peer_switch_steps[p.epoch] = p.switch_step
        elif isinstance(p, KeyAckPayload):
            self.peer_acked.add(p.epoch)
        elif isinstance(p, HeartbeatPayload):
            self.peer_state = p.state
        elif isinstance(p, StopPayload):
            self.peer_stop = p.reason
        self.control.append(packet)

    def recv_packet(self) -> Packet | None:
        """The next accepted packet of any type (non-data ones are also noted)."""
        for _ in range(_MAX_PER_RECV):
            datagram = self.transport.recv()
            if datagram is None:
                return None
            packet = self.receiver.accept(datagram)
            if packet is None:
                continue
            if packet.type != PacketType.DATA:
                self._note(packet)
            return packet
        return None

    def recv(self) -> tuple[int, dict[str, PeerMessage]] | None:
        """The peer's next accepted data: ``(step, {"yaw": msg, "pitch": msg})``.

        Rejected datagrams are counted and skipped; control packets are recorded
        (see :attr:`control`) and skipped. Returns ``None`` when nothing is waiting.
        In encrypted mode the message fields are validated
        :class:`~encbilat.crypto.Ciphertext` objects with ``epoch`` set.
        """
        for _ in range(_MAX_PER_RECV):
            packet = self.recv_packet()
            if packet is None:
                return None
            if packet.type == PacketType.DATA:
                v = packet.payload.values
                return packet.step, {
                    j: PeerMessage(v[2 * n], v[2 * n + 1], packet.epoch, packet.step, True)
                    for n, j in enumerate(self.joints)
                }
        return None

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()
