"""The receive path: :class:`LinkReceiver` checks every datagram, in a fixed order.

1. ``length`` — shorter than header + tag, or not the exact length of its type;
   ``version`` — unknown wire version; ``type`` — unknown packet type;
   ``session`` — session id differs.
2. ``mac`` — HMAC-SHA256 with the *peer→self* key, compared with
   :func:`hmac.compare_digest`. A packet this side sent itself (reflection) fails
   here, because the other direction has another key.
3. ``role`` — (authenticated) sender role is not the peer's role.
4. ``replay`` — sequence number already seen or older than the 64-packet window
   (the window only records authenticated packets).
5. ``stale`` — a data packet whose step is more than ``max_age_steps`` behind the
   newest data step seen or the receiver's own step (:attr:`LinkReceiver.current_step`);
   control packets (hello, key announce/ack, heartbeat, stop) carry an informational
   step and are protected by the replay window alone.
6. ``ciphertext`` — a ciphertext component or public key outside 1 ≤ c < p or not
   in the QR subgroup (or a non-finite plain value); ``session`` also for a hello
   naming another group.
7. ``epoch`` — a data packet under an epoch of this side's key that is not
   currently valid (:meth:`LinkReceiver.set_valid_epochs`).

:meth:`LinkReceiver.accept` never raises on bad input: it returns ``None`` and
counts the reason in :attr:`LinkReceiver.rejections`.

Example:
    >>> from encbilat.link import LinkConfig, LinkSender, new_link_secret
    >>> cfg = LinkConfig(session_id=bytes(16), mode="plain")
    >>> s = new_link_secret()
    >>> tx, rx = LinkSender(s, cfg, "leader"), LinkReceiver(s, cfg, "follower")
    >>> d = tx.pack_heartbeat(0)
    >>> rx.accept(d) is not None, rx.accept(d), rx.rejections["replay"]
    (True, None, 1)
"""

from __future__ import annotations

import hmac
from collections import Counter
from collections.abc import Callable, Iterable

from encbilat.errors import ConfigError, PacketError
from encbilat.link.packet import (
    HEADER,
    HEADER_BYTES,
    ROLE_CODES,
    TAG_BYTES,
    VERSION,
    HelloPayload,
    KeyAnnouncePayload,
    LinkConfig,
    Packet,
    PacketType,
    decode_payload,
    packet_length,
    peer_role,
)
from encbilat.link.replay import REPLAY_WINDOW, ReplayWindow
from encbilat.link.secret import DirectionKeys, derive_direction_keys
from encbilat.link.sender import compute_tag
from encbilat.types import Role

__all__ = ["REJECTION_REASONS", "LinkReceiver"]

REJECTION_REASONS: tuple[str, ...] = (
    "length",
    "version",
    "type",
    "session",
    "mac",
    "role",
    "replay",
    "stale",
    "ciphertext",
    "epoch",
)
"""Every reason :meth:`LinkReceiver.accept` can count, in check order."""

_TYPES = frozenset(int(t) for t in PacketType)


class LinkReceiver:
    """Verifies the packets one side receives from its peer.

    Args:
        secret: the 32-byte link secret (or pass ``keys``).
        config: the session's :class:`~encbilat.link.LinkConfig`.
        role: THIS side's role; only packets from the peer role are accepted.
        keys: pre-derived :class:`~encbilat.link.DirectionKeys`.
        valid_epochs: epochs of this side's own key that data may be under
            (default ``{0}``).
        on_reject: called with the reason of every rejection (e.g. to write the run
            record); exceptions it raises are swallowed.

    Attributes:
        rejections: count per reason (see :data:`REJECTION_REASONS`).
        accepted: number of accepted packets.
        highest_step: newest step among accepted data packets (-1 before the first).
        current_step: this side's own step, set by the node (None: use only
            ``highest_step`` for staleness).
    """

    def __init__(
        self,
        secret: bytes | None,
        config: LinkConfig,
        role: Role,
        *,
        keys: DirectionKeys | None = None,
        valid_epochs: Iterable[int] = (0,),
        on_reject: Callable[[str], None] | None = None,
        window: int = REPLAY_WINDOW,
    ) -> None:
        if role not in ROLE_CODES:
            raise ConfigError(f"role must be 'leader' or 'follower', got {role!r}")
        if keys is None:
            if secret is None:
                raise ConfigError("LinkReceiver needs the link secret or derived keys")
            keys = derive_direction_keys(secret, config.session_id)
        self.config = config
        self.role: Role = role
        self.peer: Role = peer_role(role)
        self._peer_code = ROLE_CODES[self.peer]
        self._key = keys.receiving(role)
        self._window = ReplayWindow(window)
        self._lengths = {int(t): packet_length(t, config) for t in PacketType}
        self._min_len = HEADER_BYTES + TAG_BYTES
        self.valid_epochs: frozenset[int] = frozenset()
        self.set_valid_epochs(valid_epochs)
        self.on_reject = on_reject
        self.rejections: Counter[str] = Counter()
        self.accepted = 0
        self.highest_step = -1
        self.current_step: int | None = None

    def __repr__(self) -> str:
        return (
            f"LinkReceiver(role={self.role!r}, mode={self.config.mode!r}, "
            f"accepted={self.accepted}, rejections={dict(self.rejections)})"
        )

    def set_valid_epochs(self, epochs: Iterable[int]) -> None:
        """Set which epochs of THIS side's key incoming data may be under.

        Typically ``{e}``, or ``{e, e + 1}`` during a rotation's grace window.
        """
        values = frozenset(int(e) for e in epochs)
        if not values or any(e < 0 for e in values):
            raise ConfigError(f"valid epochs must be a non-empty set of ints >= 0, got {epochs}")
        self.valid_epochs = values

    def stats(self) -> dict[str, int]:
        """Counts for the run record: ``accepted`` plus one entry per reason."""
        out = {"accepted": self.accepted}
        out.update({r: self.rejections.get(r, 0) for r in REJECTION_REASONS})
        return out

    #: "reason: message" of the latest rejected datagram (None before any), for logs
    last_rejection: str | None = None

    def _reject(self, reason: str) -> None:
        self.rejections[reason] += 1
        if self.on_reject is not None:
            try:
                self.on_reject(reason)
            except Exception:  # noqa: S110 - a faulty hook must never crash the node
                pass

    def accept(self, datagram: bytes) -> Packet | None:
        """Check one datagram; return the :class:`Packet` or ``None`` (counted).

        Never raises on any input (bytes-like or not).
        """
        try:
            packet = self._check(datagram)
        except PacketError as exc:
            self.last_rejection = f"{exc.reason}: {exc}"
            self._reject(exc.reason)
            return None
        self.accepted += 1
        if packet.type == PacketType.DATA and packet.step > self.highest_step:
            self.highest_step = packet.step
        return packet

    def _check(self, datagram: bytes) -> Packet:
        if not isinstance(datagram, bytes | bytearray | memoryview):
            raise PacketError("length", f"datagram must be bytes, got {type(datagram).__name__}")
        data = bytes(datagram)
        if len(data) < self._min_len:
            raise PacketError("length", f"{len(data)} bytes < minimum {self._min_len}")
        if data[0] != VERSION:
            old = " (version 1: the two-joint wire format, no longer accepted)" \
                if data[0] == 1 else ""
            raise PacketError("version", f"version {data[0]}, expected {VERSION}{old}; "
                              "fix: run the same encbilat version on both nodes")
        if data[1] not in _TYPES:
            raise PacketError("type", f"unknown packet type {data[1]}")
        expected = self._lengths[data[1]]
        if len(data) != expected:
            raise PacketError("length", f"{len(data)} bytes, expected {expected}")
        _, ptype, session_id, role_code, seq, step, epoch = HEADER.unpack_from(data, 0)
        if not hmac.compare_digest(session_id, self.config.session_id):
            raise PacketError("session", "session id differs")
        body_end = len(data) - TAG_BYTES
        tag = compute_tag(self._key, data[:body_end])
        if not hmac.compare_digest(tag, data[body_end:]):
            raise PacketError("mac", "tag does not verify")
        if role_code != self._peer_code:
            raise PacketError("role", f"sender role code {role_code}, expected the peer's")
        if not self._window.check_and_commit(seq):
            raise PacketError("replay", f"sequence number {seq} already seen or too old")
        reference = self.highest_step
        if self.current_step is not None and self.current_step > reference:
            reference = self.current_step
        # Staleness concerns the data stream only: a control packet's step is
        # informational (the replay window already refuses old control packets).
        if ptype == PacketType.DATA and step + self.config.max_age_steps < reference:
            raise PacketError("stale", f"step {step} is older than {reference} - "
                                       f"{self.config.max_age_steps}")
        t = PacketType(ptype)
        try:
            payload = decode_payload(t, data[HEADER_BYTES:body_end], self.config)
        except PacketError:
            raise
        except Exception as exc:  # a validator raising something unexpected: still a reject
            raise PacketError("ciphertext", f"payload failed validation: {exc!r:.80}") from None
        if isinstance(payload, HelloPayload | KeyAnnouncePayload):
            if payload.role != self.peer:
                raise PacketError("role", "payload role differs from the header role")
            if payload.epoch != epoch:
                raise PacketError("epoch", "payload epoch differs from the header epoch")
        if t == PacketType.DATA and epoch not in self.valid_epochs:
            raise PacketError(
                "epoch", f"data under epoch {epoch}, valid {sorted(self.valid_epochs)}"
            )
        return Packet(
            type=t,
            role=self.peer,
            seq=seq,
            step=step,
            epoch=epoch,
            payload=payload,
            session_id=session_id,
        )
