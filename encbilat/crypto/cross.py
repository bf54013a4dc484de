"""Cross-value randomness: a PRF key only the two plant sides share.

The values one side sends its peer (θ_own and τ̂_e,own, encrypted under the *peer's*
key) are ordinary ElGamal ciphertexts ``(g^r, m h_peer^r)``. Their randomizer ``r`` is
not drawn at random but derived from a key both plant sides can compute and nobody
else can: the Diffie–Hellman value of the two sides' ElGamal keys,

.. math::

    K = g^{s_l s_f} = h_f^{s_l} = h_l^{s_f},

run through HKDF-SHA256 per pair of key epochs. ``r`` is then
``HMAC(K', direction ‖ index ‖ joint ‖ column)``, so the receiver knows ``r`` as well
and computes the mask ``h_own^r`` with its own fixed-base table (19 multiplications at
ffdhe2048) instead of the variable-base ``c1^s`` (≈ 200). The secret key still decrypts
the ciphertext by the textbook path: nothing about the ciphertext changes.

Trust consequence: reading a cross signal needs the receiver's secret key *or* the
shared value ``K`` (which needs one of the two secret keys). The server, the
controller side and the link never see either. An attacker who learns ``K`` alone
can read the cross signals of that epoch pair (not the controller's state ξ or Φ).

Nonces: every (epoch pair, direction, index, joint, column) gives a distinct ``r``;
:class:`CrossKey` refuses an index that is not larger than the last one used per
(direction, joint), so ``r`` is never reused.

``K`` and the derived key live only inside :class:`CrossKey` (hidden from repr, no
pickling), like a :class:`~encbilat.crypto.keys.KeyPair`'s secret.

Example:
    >>> from encbilat.crypto.group import generate_group
    >>> from encbilat.crypto.keys import KeyPair
    >>> grp = generate_group(128)
    >>> a, b = KeyPair.generate(grp), KeyPair.generate(grp, epoch=3)
    >>> ka = CrossKey.derive(a, b.public, "leader")
    >>> kb = CrossKey.derive(b, a.public, "follower")
    >>> ka.exponent("leader", 7, "yaw", 0) == kb.exponent("leader", 7, "yaw", 0)
    True
    >>> ka.epochs, "hidden" in repr(ka)
    ((0, 3), True)
"""

from __future__ import annotations

import hashlib
import hmac
from typing import Any

from encbilat.crypto.group import Group
from encbilat.crypto.keys import KeyPair, PublicKey
from encbilat.errors import CiphertextError, ConfigError

__all__ = ["CrossKey"]

_ROLES = ("leader", "follower")
_JOINT_CODES = {"": 0, "yaw": 1, "pitch": 2}
_NAMED_JOINT = 0xFF


def _joint_code(joint: str) -> bytes:
    """The joint's part of the randomizer message: one byte for the seed's joints (their
    values are unchanged), else 0xFF and, after the fixed-length fields, the name's length
    and UTF-8 bytes, so that distinct names never give the same message."""
    code = _JOINT_CODES.get(joint)
    if code is not None:
        return bytes([code])
    if not (isinstance(joint, str) and joint.isidentifier()):
        raise ConfigError(f"joint: expected a joint name such as 'yaw', got {joint!r}")
    raw = joint.encode()
    if len(raw) > 255:
        raise ConfigError(f"joint: name longer than 255 bytes: {joint[:20]!r}...")
    return bytes([_NAMED_JOINT, len(raw)]) + raw


def _hkdf(ikm: bytes, salt: bytes, info: bytes, length: int = 32) -> bytes:
    # RFC 5869 (crypto may not import encbilat.link, which has the same helper)
    prk = hmac.new(salt, ikm, hashlib.sha256).digest()
    out, block, i = b"", b"", 1
    while len(out) < length:
        block = hmac.new(prk, block + info + bytes([i]), hashlib.sha256).digest()
        out += block
        i += 1
    return out[:length]


class CrossKey:
    """The PRF key of one (leader epoch, follower epoch) pair; derives cross randomizers.

    Build with :meth:`derive` on either side (same key on both). Holds secret
    material: hidden from repr, not picklable.

    Attributes:
        group: the group.
        epochs: ``(leader_epoch, follower_epoch)``.
        exponent_bits: length of the derived randomizers (the group default).
    """

    __slots__ = ("_key", "_last", "epochs", "exponent_bits", "group")

    def __init__(self, group: Group, key: bytes, epochs: tuple[int, int],
                 exponent_bits: int) -> None:
        self.group = group
        self._key = bytes(key)
        self.epochs = (int(epochs[0]), int(epochs[1]))
        self.exponent_bits = int(exponent_bits)
        self._last: dict[tuple[str, str], int] = {}

    @classmethod
    def derive(cls, own: KeyPair, peer: PublicKey, own_role: str, *,
               exponent_bits: int | None = None) -> CrossKey:
        """Key of ``own`` (this side's key pair, role ``own_role``) with the peer's key.

        One variable-base exponentiation ``h_peer^s`` (≈ 0.35 ms at ffdhe2048).

        Raises:
            ConfigError: bad role or keys of different groups.
            CiphertextError: the peer key is not a valid group element (or is 1).
        """
        if own_role not in _ROLES:
            raise ConfigError(f"own_role: expected 'leader' or 'follower', got {own_role!r}")
        grp = own.group
        if peer.group.p != grp.p or peer.group.g != grp.g:
            raise ConfigError("cross key: the two keys are in different groups")
        h = grp.validate_element(peer.h, "peer public key")
        if h == 1:
            raise CiphertextError("peer public key: h = 1 is not a valid public key")
        dh = own.power(h)
        if own_role == "leader":
            epochs = (own.epoch, peer.epoch)
            pks = (own.public, peer)
        else:
            epochs = (peer.epoch, own.epoch)
            pks = (peer, own.public)
        info = (b"encbilat-cross-v1" + int(epochs[0]).to_bytes(4, "big")
                + int(epochs[1]).to_bytes(4, "big")
                + b"".join(grp.element_to_bytes(pk.h) for pk in pks))
        salt = hashlib.sha256(b"encbilat-cross-salt" + int(grp.p).to_bytes(
            grp.byte_length, "big")).digest()
        key = _hkdf(grp.element_to_bytes(dh), salt, info)
        del dh
        bits = own.exponent_bits if exponent_bits is None else int(exponent_bits)
        return cls(grp, key, epochs, min(bits, grp.full_exponent_bits))

    def exponent(self, sender_role: str, index: int, joint: str, column: int) -> int:
        """The randomizer ``r`` for one cross value (``1 ≤ r < 2^bits``, or ``< q``).

        Args:
            sender_role: who encrypts ("leader" or "follower"): the direction.
            index: the sender's step (signed 64-bit).
            joint: the joint's name, e.g. "yaw" (or "" for a single-joint controller).
            column: which value of the message (0 = θ, 1 = τ̂_e).
        """
        if sender_role not in _ROLES:
            raise ConfigError(f"sender_role: expected 'leader' or 'follower', got {sender_role!r}")
        code = _joint_code(joint)
        grp = self.group
        full = self.exponent_bits >= grp.full_exponent_bits
        # 128 extra bits make the reduction mod q negligibly biased
        nbits = grp.full_exponent_bits + 128 if full else self.exponent_bits
        nbytes = (nbits + 7) // 8
        msg = (bytes([_ROLES.index(sender_role), code[0], int(column) & 0xFF])
               + int(index).to_bytes(8, "big", signed=True) + code[1:])
        ctr = 0
        while True:
            stream = b""
            blk = 0
            while len(stream) < nbytes:
                stream += hmac.new(self._key, msg + bytes([ctr, blk]),
                                   hashlib.sha256).digest()
                blk += 1
            v = int.from_bytes(stream[:nbytes], "big")
            if full:
                r = v % (int(grp.q) - 1) + 1
            else:
                r = v & ((1 << nbits) - 1)
            if r:
                return r
            ctr += 1  # r = 0 has probability 2^-bits; derive another

    def claim(self, sender_role: str, joint: str, index: int) -> None:
        """Record that ``index`` is used for (sender_role, joint); refuse a reuse.

        Raises:
            ConfigError: ``index`` is not larger than the last one claimed.
        """
        key = (sender_role, joint)
        last = self._last.get(key)
        if last is not None and int(index) <= last:
            raise ConfigError(
                f"cross-value index {index} for {sender_role}/{joint or '-'} is not larger "
                f"than the last one used ({last}): a randomizer would be reused"
            )
        self._last[key] = int(index)

    def __repr__(self) -> str:
        return f"CrossKey({self.group.name}, epochs={self.epochs}, key=<hidden>)"

    __str__ = __repr__

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise TypeError("CrossKey holds secret material and cannot be pickled or copied")
