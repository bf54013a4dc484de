"""Building and MACing packets: :class:`LinkSender`.

Example:
    >>> from encbilat.link import LinkConfig, LinkReceiver, new_link_secret
    >>> cfg = LinkConfig(session_id=bytes(16), mode="plain")
    >>> secret = new_link_secret()
    >>> tx = LinkSender(secret, cfg, "leader")
    >>> rx = LinkReceiver(secret, cfg, "follower")
    >>> pkt = rx.accept(tx.pack_data(7, [0.1, 0.0, 0.2, 0.0]))
    >>> pkt.step, pkt.payload.values[2]
    (7, 0.2)
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Sequence
from typing import Any

from encbilat.errors import ConfigError
from encbilat.link.packet import (
    HEADER,
    ROLE_CODES,
    VERSION,
    DataPayload,
    HeartbeatPayload,
    HelloPayload,
    KeyAckPayload,
    KeyAnnouncePayload,
    LinkConfig,
    NodeStateCode,
    PacketType,
    StopPayload,
    StopReason,
    encode_payload,
    payload_length,
)
from encbilat.link.secret import DirectionKeys, derive_direction_keys
from encbilat.types import Role

__all__ = ["LinkSender", "compute_tag"]

_U64_MAX = 2**64 - 1
_U32_MAX = 2**32 - 1


def compute_tag(key: bytes, data: bytes) -> bytes:
    """HMAC-SHA256 of ``data`` under ``key`` (32 bytes)."""
    return hmac.new(key, data, hashlib.sha256).digest()


class LinkSender:
    """Packs and authenticates the packets one side sends its peer.

    Args:
        secret: the 32-byte link secret (or pass ``keys`` already derived).
        config: the session's :class:`~encbilat.link.LinkConfig`.
        role: this side's role; packets are MACed with the ``role->peer`` key.
        keys: pre-derived :class:`~encbilat.link.DirectionKeys` (skips HKDF).
        first_seq: the first sequence number (default 1; 0 is never valid).

    Each packed packet consumes one sequence number, whatever its type.
    """

    def __init__(
        self,
        secret: bytes | None,
        config: LinkConfig,
        role: Role,
        *,
        keys: DirectionKeys | None = None,
        first_seq: int = 1,
    ) -> None:
        if role not in ROLE_CODES:
            raise ConfigError(f"role must be 'leader' or 'follower', got {role!r}")
        if keys is None:
            if secret is None:
                raise ConfigError("LinkSender needs the link secret or derived keys")
            keys = derive_direction_keys(secret, config.session_id)
        if isinstance(first_seq, bool) or not isinstance(first_seq, int) or first_seq < 1:
            raise ConfigError(f"first_seq must be an int >= 1, got {first_seq!r}")
        self.config = config
        self.role: Role = role
        self._key = keys.sending(role)
        self._next_seq = first_seq
        self.sent = 0

    def __repr__(self) -> str:
        return (
            f"LinkSender(role={self.role!r}, mode={self.config.mode!r}, "
            f"next_seq={self._next_seq})"
        )

    @property
    def next_seq(self) -> int:
        """The sequence number the next packet will carry."""
        return self._next_seq

    def pack(self, ptype: PacketType | int, payload: Any, *, step: int, epoch: int = 0) -> bytes:
        """Serialize, number and MAC one packet.

        Args:
            ptype: the :class:`PacketType`.
            payload: the matching payload object (e.g. :class:`DataPayload`).
            step: control step k (>= 0).
            epoch: header epoch (meaning per type, see :class:`PacketType`).

        Raises:
            ConfigError: payload/type mismatch or out-of-range fields.
        """
        body = encode_payload(ptype, payload, self.config)
        return self.pack_raw(ptype, body, step=step, epoch=epoch)

    def pack_raw(self, ptype: PacketType | int, body: bytes, *, step: int, epoch: int = 0) -> bytes:
        """MAC an already-serialized payload without validating its content.

        Meant for tests and tamper tools that model an attacker holding the MAC key
        (e.g. a correctly MACed packet carrying a non-residue). Only the payload
        length is checked.
        """
        t = PacketType(ptype)
        if len(body) != payload_length(t, self.config):
            raise ConfigError(
                f"{t.name} payload must be {payload_length(t, self.config)} bytes, "
                f"got {len(body)}"
            )
        for name, value, top in (("step", step, _U64_MAX), ("epoch", epoch, _U32_MAX)):
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= top:
                raise ConfigError(f"{name} must be an int in 0..{top}, got {value!r}")
        seq = self._next_seq
        if seq > _U64_MAX:
            raise ConfigError("sequence numbers exhausted; start a new session")
        header = HEADER.pack(
            VERSION, int(t), self.config.session_id, ROLE_CODES[self.role], seq, step, epoch
        )
        self._next_seq = seq + 1
        self.sent += 1
        data = header + body
        return data + compute_tag(self._key, data)

    # --------------------------------------------------------- conveniences

    def pack_data(self, step: int, values: Sequence[Any], *, epoch: int = 0) -> bytes:
        """A data packet: ``values`` = (θ, τ̂_e) per joint of the session, in joint order
        (the seed arm: yaw θ, yaw τ̂_e, pitch θ, pitch τ̂_e).

        In encrypted mode the values are Ciphertexts under the receiver's key of
        ``epoch``; in plain mode floats (epoch 0).
        """
        return self.pack(PacketType.DATA, DataPayload(tuple(values)), step=step, epoch=epoch)

    def pack_hello(self, step: int, *, public_key: Any = None, epoch: int = 0) -> bytes:
        """A hello: this side's role, key epoch, group fingerprint and public key."""
        payload = HelloPayload(self.role, epoch, self.config.fingerprint, public_key, b"")
        return self.pack(PacketType.HELLO, payload, step=step, epoch=epoch)

    def pack_key_announce(
        self, step: int, *, public_key: Any, epoch: int, switch_step: int
    ) -> bytes:
        """Announce this side's new public key (``epoch``) and the switch step."""
        payload = KeyAnnouncePayload(
            self.role, epoch, self.config.fingerprint, public_key, b"", switch_step
        )
        return self.pack(PacketType.KEY_ANNOUNCE, payload, step=step, epoch=epoch)

    def pack_key_ack(self, step: int, *, epoch: int) -> bytes:
        """Acknowledge the peer's announced ``epoch``."""
        return self.pack(PacketType.KEY_ACK, KeyAckPayload(epoch), step=step, epoch=epoch)

    def pack_heartbeat(
        self, step: int, *, state: int = NodeStateCode.RUNNING, epoch: int = 0
    ) -> bytes:
        """A heartbeat with this side's node state code."""
        return self.pack(PacketType.HEARTBEAT, HeartbeatPayload(int(state)), step=step,
                         epoch=epoch)

    def pack_stop(self, step: int, *, reason: int = StopReason.NORMAL, epoch: int = 0) -> bytes:
        """A stop packet with a reason code."""
        return self.pack(PacketType.STOP, StopPayload(int(reason)), step=step, epoch=epoch)
