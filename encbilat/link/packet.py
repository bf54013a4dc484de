"""Fixed-layout, versioned link packets: header, typed payloads, sizes.

Every packet is ``header ‖ payload ‖ tag`` (big-endian, no padding):

======  =====  ==========  ==============================================
offset  bytes  field       meaning
======  =====  ==========  ==============================================
0       1      version     :data:`VERSION` (2)
1       1      type        :class:`PacketType`
2       16     session id  random per session; also the HKDF salt
18      1      role        sender role: 1 leader, 2 follower
19      8      seq         sender's sequence number, 1, 2, … (all types)
27      8      step        control step k at the sender
35      4      epoch       key epoch (see :class:`PacketType`)
39      n      payload     fixed length per type, mode and group
39+n    32     tag         HMAC-SHA256 over bytes 0 … 39+n−1
======  =====  ==========  ==============================================

The payload length depends only on the type and on the session's mode and group,
which are fixed at setup (:class:`LinkConfig`), so every packet of a session has a
known, fixed length. See ``docs/link.md`` for the payloads and the receive path.

Example:
    >>> cfg = LinkConfig(session_id=bytes(16), mode="plain")
    >>> packet_length(PacketType.DATA, cfg)
    103
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING, Any, Literal

from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.keys import PublicKey
from encbilat.errors import CiphertextError, ConfigError, PacketError
from encbilat.link.secret import SESSION_ID_BYTES
from encbilat.safety_state import NodeStateCode
from encbilat.types import Role

if TYPE_CHECKING:  # pragma: no cover - typing only
    from encbilat.crypto.group import Group

__all__ = [
    "FINGERPRINT_BYTES",
    "HEADER",
    "HEADER_BYTES",
    "JOINTS",
    "ROLE_CODES",
    "TAG_BYTES",
    "VERSION",
    "DataPayload",
    "HeartbeatPayload",
    "HelloPayload",
    "KeyAckPayload",
    "KeyAnnouncePayload",
    "LinkConfig",
    "LinkMode",
    "NodeStateCode",
    "Packet",
    "PacketType",
    "Payload",
    "StopPayload",
    "StopReason",
    "decode_payload",
    "encode_payload",
    "group_fingerprint",
    "packet_length",
    "payload_length",
    "peer_role",
]

VERSION = 2
"""Wire-format version; a receiver rejects any other value ("version"). Version 2: the
data payload carries (θ, τ̂_e) for each of the session's N joints (:attr:`LinkConfig.joints`);
version 1 carried exactly two joints and is refused."""

HEADER = struct.Struct(">BB16sBQQI")
"""version, type, session id, role, seq, step, epoch."""

HEADER_BYTES = HEADER.size  # 39
TAG_BYTES = 32
FINGERPRINT_BYTES = 32

JOINTS: tuple[str, ...] = ("yaw", "pitch")
"""The seed arm's joint order in a data payload: yaw θ, yaw τ̂_e, pitch θ, pitch τ̂_e."""
_MAX_JOINTS = 64

LinkMode = Literal["plain", "encrypted"]

ROLE_CODES: dict[str, int] = {"leader": 1, "follower": 2}
_ROLE_BY_CODE: dict[int, Role] = {1: "leader", 2: "follower"}

_U64_MAX = 2**64 - 1
_U32_MAX = 2**32 - 1


class PacketType(IntEnum):
    """Packet types and what their header ``epoch`` field means.

    - ``HELLO``: handshake; epoch = the epoch of the announced (sender's) public key.
    - ``DATA``: per-step signals; epoch = epoch of the *receiver's* key the
      ciphertexts are under (0 in plain mode). Checked against the valid epochs.
    - ``KEY_ANNOUNCE``: a rotated public key; epoch = its epoch.
    - ``KEY_ACK``: epoch = the acknowledged epoch (of the receiver's key).
    - ``HEARTBEAT``: epoch = the sender's current own-key epoch (informational).
    - ``STOP``: epoch = the sender's current own-key epoch (informational).
    """

    HELLO = 1
    DATA = 2
    KEY_ANNOUNCE = 3
    KEY_ACK = 4
    HEARTBEAT = 5
    STOP = 6


class StopReason(IntEnum):
    """Reason code carried in a stop packet (two bytes; other values pass through)."""

    NORMAL = 0
    OPERATOR = 1
    ESTOP = 2
    FAULT = 3
    LINK_LOST = 4
    KEY_ERROR = 5
    SHUTDOWN = 6


def peer_role(role: Role) -> Role:
    """The other side's role.

    Example:
        >>> peer_role("leader")
        'follower'
    """
    if role == "leader":
        return "follower"
    if role == "follower":
        return "leader"
    raise ConfigError(f"role must be 'leader' or 'follower', got {role!r}")


def group_fingerprint(group: Group | None) -> bytes:
    """32-byte fingerprint of a group: SHA-256 over a label, p and g (zeros if None).

    Both nodes must compute it the same way; a hello whose fingerprint differs from
    the receiver's is rejected ("session").
    """
    if group is None:
        return bytes(FINGERPRINT_BYTES)
    n = int(group.byte_length)
    p = int(group.p)
    g = int(group.g)
    return hashlib.sha256(
        b"encbilat group v1\x00" + p.to_bytes(n, "big") + g.to_bytes(n, "big")
    ).digest()


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """Session parameters fixed at setup (both nodes must agree).

    Attributes:
        session_id: 16 random bytes (:func:`~encbilat.link.new_session_id`).
        mode: ``"encrypted"`` (ciphertext payloads) or ``"plain"`` (float64 baseline,
            still MACed).
        group: the ElGamal group (required in encrypted mode, ignored in plain).
        max_age_steps: a packet whose step is more than this many steps behind the
            newest step seen (or the receiver's own step) is rejected "stale".
        public_key_length: bytes of ``PublicKey.to_bytes()``; default
            ``4 + group.byte_length`` (epoch u32 + h). 0 in plain mode.
        joints: the arm's number of joints N; a data payload carries 2N values.

    Example:
        >>> LinkConfig(session_id=bytes(16), mode="plain").max_age_steps
        4
    """

    session_id: bytes
    mode: LinkMode
    group: Any = None
    max_age_steps: int = 4
    public_key_length: int | None = None
    joints: int = 2
    fingerprint: bytes = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.session_id, bytes) or len(self.session_id) != SESSION_ID_BYTES:
            raise ConfigError(
                f"LinkConfig.session_id must be {SESSION_ID_BYTES} bytes, got "
                f"{self.session_id!r:.40}; create one with encbilat.link.new_session_id()"
            )
        if self.mode not in ("plain", "encrypted"):
            raise ConfigError(
                f"LinkConfig.mode must be 'plain' or 'encrypted', got {self.mode!r}"
            )
        if self.mode == "encrypted" and self.group is None:
            raise ConfigError(
                "LinkConfig.group is required in encrypted mode; pass the session's Group"
            )
        if isinstance(self.max_age_steps, bool) or not isinstance(self.max_age_steps, int) \
                or self.max_age_steps < 0:
            raise ConfigError(
                f"LinkConfig.max_age_steps must be an int >= 0, got {self.max_age_steps!r}"
            )
        if isinstance(self.joints, bool) or not isinstance(self.joints, int) \
                or not 1 <= self.joints <= _MAX_JOINTS:
            raise ConfigError(
                f"LinkConfig.joints must be an int in 1..{_MAX_JOINTS}, got {self.joints!r}"
            )
        if self.mode == "plain":
            object.__setattr__(self, "group", None)
            object.__setattr__(self, "public_key_length", 0)
        elif self.public_key_length is None:
            object.__setattr__(self, "public_key_length", 4 + int(self.group.byte_length))
        elif self.public_key_length < 1:
            raise ConfigError(
                f"LinkConfig.public_key_length must be >= 1, got {self.public_key_length}"
            )
        object.__setattr__(self, "fingerprint", group_fingerprint(self.group))

    @property
    def element_bytes(self) -> int:
        """Bytes of one group element (0 in plain mode)."""
        return 0 if self.group is None else int(self.group.byte_length)


# ---------------------------------------------------------------- payloads


@dataclass(frozen=True, slots=True)
class DataPayload:
    """Per-step signals: (θ, τ̂_e) per joint, in the arm's joint order.

    ``values`` holds 2N :class:`~encbilat.crypto.Ciphertext` (encrypted mode) or 2N
    floats (plain mode) for the session's N joints: joint 0 θ, joint 0 τ̂_e, joint 1 θ,
    ... (the seed arm: yaw θ, yaw τ̂_e, pitch θ, pitch τ̂_e).
    """

    values: tuple[Any, ...]


@dataclass(frozen=True, slots=True)
class HelloPayload:
    """Handshake: the sender's role, key epoch, group fingerprint and public key.

    ``public_key`` is the parsed :class:`~encbilat.crypto.PublicKey` (None in plain
    mode); ``public_key_bytes`` its wire form.
    """

    role: Role
    epoch: int
    group_fingerprint: bytes
    public_key: Any
    public_key_bytes: bytes


@dataclass(frozen=True, slots=True)
class KeyAnnouncePayload:
    """A rotated public key and the step at which the announcer's controller switches."""

    role: Role
    epoch: int
    group_fingerprint: bytes
    public_key: Any
    public_key_bytes: bytes
    switch_step: int


@dataclass(frozen=True, slots=True)
class KeyAckPayload:
    """Acknowledges the peer's announced epoch."""

    epoch: int


@dataclass(frozen=True, slots=True)
class HeartbeatPayload:
    """Liveness plus the sender's node state (:class:`NodeStateCode`, one byte)."""

    state: int = NodeStateCode.RUNNING


@dataclass(frozen=True, slots=True)
class StopPayload:
    """The sender is stopping; ``reason`` is a :class:`StopReason` code (two bytes)."""

    reason: int = StopReason.NORMAL


Payload = (
    DataPayload | HelloPayload | KeyAnnouncePayload | KeyAckPayload | HeartbeatPayload
    | StopPayload
)

_PAYLOAD_CLASS: dict[PacketType, type[Any]] = {
    PacketType.HELLO: HelloPayload,
    PacketType.DATA: DataPayload,
    PacketType.KEY_ANNOUNCE: KeyAnnouncePayload,
    PacketType.KEY_ACK: KeyAckPayload,
    PacketType.HEARTBEAT: HeartbeatPayload,
    PacketType.STOP: StopPayload,
}


@dataclass(frozen=True, slots=True)
class Packet:
    """An accepted (authenticated, fresh, validated) packet.

    Attributes:
        type: the packet type.
        role: the sender's role.
        seq: the sender's sequence number.
        step: control step k at the sender.
        epoch: header epoch (meaning per type, see :class:`PacketType`).
        payload: the decoded payload object.
        session_id: the session id.
        version: the wire version.
    """

    type: PacketType
    role: Role
    seq: int
    step: int
    epoch: int
    payload: Any
    session_id: bytes
    version: int = VERSION


# ---------------------------------------------------------------- sizes


def _key_payload_fixed(ptype: PacketType) -> int:
    # role u8, epoch u32, fingerprint 32 [, switch_step u64]
    return 1 + 4 + FINGERPRINT_BYTES + (8 if ptype == PacketType.KEY_ANNOUNCE else 0)


def payload_length(ptype: PacketType | int, config: LinkConfig) -> int:
    """Payload bytes of a packet type in a session.

    Example:
        >>> payload_length(PacketType.KEY_ACK, LinkConfig(session_id=bytes(16), mode="plain"))
        4
    """
    t = PacketType(ptype)
    if t == PacketType.DATA:
        n = 2 * config.joints
        return 8 * n if config.mode == "plain" else n * 2 * config.element_bytes
    if t in (PacketType.HELLO, PacketType.KEY_ANNOUNCE):
        return _key_payload_fixed(t) + int(config.public_key_length or 0)
    if t == PacketType.KEY_ACK:
        return 4
    if t == PacketType.HEARTBEAT:
        return 1
    return 2  # STOP


def packet_length(ptype: PacketType | int, config: LinkConfig) -> int:
    """Total datagram bytes (header + payload + tag) of a packet type in a session."""
    return HEADER_BYTES + payload_length(ptype, config) + TAG_BYTES


# ---------------------------------------------------------------- encode


def _check_uint(name: str, value: int, maximum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= maximum:
        raise ConfigError(f"{name} must be an int in 0..{maximum}, got {value!r}")
    return value


def _public_key_bytes(public_key: PublicKey | None, config: LinkConfig, epoch: int) -> bytes:
    if config.mode == "plain":
        if public_key is not None:
            raise ConfigError("plain mode sends no public key; pass public_key=None")
        return b""
    if public_key is None:
        raise ConfigError("encrypted mode needs the sender's PublicKey in hello/key-announce")
    if not isinstance(public_key, PublicKey):
        raise ConfigError(f"public_key: expected a PublicKey, got {type(public_key).__name__}")
    pk_group, group = public_key.group, config.group
    if group is None or (int(pk_group.p), int(pk_group.g)) != (int(group.p), int(group.g)):
        raise ConfigError(
            f"public key is in group {pk_group.name}, the session uses "
            f"{group.name if group is not None else None}; both nodes must use the session's group"
        )
    if int(public_key.epoch) != epoch:
        raise ConfigError(
            f"public key has epoch {public_key.epoch}, the packet announces epoch {epoch}"
        )
    data = public_key.to_bytes()
    if len(data) != config.public_key_length:
        raise ConfigError(
            f"public key is {len(data)} bytes, the session expects "
            f"{config.public_key_length}; set LinkConfig.public_key_length"
        )
    return bytes(data)


def encode_payload(ptype: PacketType | int, payload: Any, config: LinkConfig) -> bytes:
    """Serialize a payload object for ``ptype`` (fixed length for the session).

    Raises:
        ConfigError: wrong payload class, wrong number of values, out-of-range
            fields, or a ciphertext/key that does not fit the session's group.
    """
    t = PacketType(ptype)
    expected_cls = _PAYLOAD_CLASS[t]
    if not isinstance(payload, expected_cls):
        raise ConfigError(
            f"a {t.name} packet needs a {expected_cls.__name__}, got {type(payload).__name__}"
        )
    if t == PacketType.DATA:
        values = tuple(payload.values)
        if len(values) != 2 * config.joints:
            raise ConfigError(
                f"a data payload has {2 * config.joints} values ((θ, τ̂_e) for each of the "
                f"session's {config.joints} joints), got {len(values)}"
            )
        if config.mode == "plain":
            floats = [float(v) for v in values]
            if not all(math.isfinite(v) for v in floats):
                raise ConfigError(f"plain data values must be finite, got {floats}")
            out = struct.pack(f">{len(floats)}d", *floats)
        else:
            parts = []
            for v in values:
                if not hasattr(v, "to_bytes") or isinstance(v, int | float):
                    raise ConfigError(
                        f"encrypted mode needs Ciphertext values, got {type(v).__name__}"
                    )
                parts.append(bytes(v.to_bytes(config.group)))
            out = b"".join(parts)
    elif t in (PacketType.HELLO, PacketType.KEY_ANNOUNCE):
        pk = _public_key_bytes(payload.public_key, config, payload.epoch)
        out = (
            struct.pack(">BI", ROLE_CODES[payload.role], _check_uint("epoch", payload.epoch,
                                                                    _U32_MAX))
            + config.fingerprint
            + pk
        )
        if t == PacketType.KEY_ANNOUNCE:
            out += struct.pack(">Q", _check_uint("switch_step", payload.switch_step, _U64_MAX))
    elif t == PacketType.KEY_ACK:
        out = struct.pack(">I", _check_uint("epoch", payload.epoch, _U32_MAX))
    elif t == PacketType.HEARTBEAT:
        out = struct.pack(">B", _check_uint("state", int(payload.state), 255))
    else:
        out = struct.pack(">H", _check_uint("reason", int(payload.reason), 65535))
    if len(out) != payload_length(t, config):
        raise ConfigError(
            f"{t.name} payload is {len(out)} bytes, the session expects "
            f"{payload_length(t, config)} (ciphertext from another group?)"
        )
    return out


# ---------------------------------------------------------------- decode


def _decode_key_payload(t: PacketType, data: bytes, config: LinkConfig) -> Any:
    role_code, epoch = struct.unpack_from(">BI", data, 0)
    role = _ROLE_BY_CODE.get(role_code)
    if role is None:
        raise PacketError("role", f"hello/key-announce names unknown role code {role_code}")
    fp = bytes(data[5 : 5 + FINGERPRINT_BYTES])
    if fp != config.fingerprint:
        raise PacketError("session", "peer's group fingerprint differs from this session's")
    start = 5 + FINGERPRINT_BYTES
    pk_bytes = bytes(data[start : start + int(config.public_key_length or 0)])
    public_key = None
    if config.mode == "encrypted":

        try:
            public_key = PublicKey.from_bytes(config.group, pk_bytes)
        except (CiphertextError, ValueError, TypeError) as exc:
            raise PacketError("ciphertext", f"peer public key is invalid: {exc}") from None
        if int(getattr(public_key, "epoch", epoch)) != epoch:
            raise PacketError("epoch", "public key epoch differs from the announced epoch")
    if t == PacketType.HELLO:
        return HelloPayload(role, epoch, fp, public_key, pk_bytes)
    (switch_step,) = struct.unpack_from(">Q", data, start + len(pk_bytes))
    return KeyAnnouncePayload(role, epoch, fp, public_key, pk_bytes, switch_step)


def decode_payload(ptype: PacketType | int, data: bytes, config: LinkConfig) -> Any:
    """Parse and validate a payload whose length already matches the session.

    Raises:
        PacketError: ``ciphertext`` (a ciphertext or key fails range/subgroup
            validation, or a plain value is not finite), ``session`` (group
            fingerprint differs) or ``role`` (unknown role code).
    """
    t = PacketType(ptype)
    if t == PacketType.DATA:
        if config.mode == "plain":
            floats = struct.unpack(f">{2 * config.joints}d", data)
            if not all(math.isfinite(v) for v in floats):
                raise PacketError("ciphertext", "plain data value is not finite")
            return DataPayload(tuple(floats))

        n = 2 * config.element_bytes
        values = []
        for i in range(2 * config.joints):
            chunk = bytes(data[i * n : (i + 1) * n])
            try:
                values.append(Ciphertext.from_bytes(config.group, chunk))
            except (CiphertextError, ValueError, TypeError) as exc:
                raise PacketError("ciphertext", f"ciphertext {i} invalid: {exc}") from None
        return DataPayload(tuple(values))
    if t in (PacketType.HELLO, PacketType.KEY_ANNOUNCE):
        return _decode_key_payload(t, data, config)
    if t == PacketType.KEY_ACK:
        return KeyAckPayload(struct.unpack(">I", data)[0])
    if t == PacketType.HEARTBEAT:
        return HeartbeatPayload(data[0])
    return StopPayload(struct.unpack(">H", data)[0])


def role_from_code(code: int) -> Role | None:
    """The role for a wire role code, or None if unknown."""
    return _ROLE_BY_CODE.get(code)
