"""ElGamal key pairs: secret exponent ``s``, public key ``h = g^s``.

Exponent length is selectable: the group's default (RFC 7919 §5.2 short exponents of
225/275/325 bits for ffdhe2048/3072/4096, :attr:`Group.default_exponent_bits`; full
length ``|q|`` for fresh ``safe-N`` groups) or any length from 64 bits (clamped to
``|q|``) up to full length. Decryption does not depend on the length.

The secret never appears in ``repr``/``str``, and a :class:`KeyPair` refuses to be
pickled or copied, so it cannot leak into logs, databases or subprocess arguments by
accident.

Example:
    >>> from encbilat.crypto.group import get_group
    >>> kp = KeyPair.generate(get_group("ffdhe2048"))
    >>> kp.exponent_bits, kp.epoch
    (225, 0)
    >>> "hidden" in repr(kp)
    True
"""

from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass
from typing import Any

import gmpy2
from gmpy2 import mpz

from encbilat.crypto.group import Group
from encbilat.errors import CiphertextError, ConfigError

__all__ = ["MIN_EXPONENT_BITS", "KeyPair", "PublicKey", "random_exponent", "random_exponents"]

#: Shortest exponent accepted (anything shorter is trivially brute-forced).
MIN_EXPONENT_BITS = 64


def random_exponent(group: Group, exponent_bits: int) -> Any:
    """Uniform random exponent from ``secrets``: ``1 ≤ r < 2^bits`` (short) or ``1 ≤ r < q``."""
    if exponent_bits >= group.full_exponent_bits:
        return mpz(secrets.randbelow(int(group.q) - 1) + 1)
    r = 0
    while r == 0:
        r = secrets.randbits(exponent_bits)
    return mpz(r)


def random_exponents(group: Group, exponent_bits: int, n: int) -> list[int]:
    """``n`` independent exponents distributed exactly as :func:`random_exponent`.

    Short exponents come from one ``secrets.token_bytes`` call (``n`` disjoint slices,
    each masked to ``exponent_bits`` and redrawn if zero); full-length ones use
    ``secrets.randbelow`` per exponent. Returns Python ints (what the window tables
    consume fastest).

    Example:
        >>> from encbilat.crypto.group import get_group
        >>> rs = random_exponents(get_group("ffdhe2048"), 256, 3)
        >>> len(rs), all(0 < r < 2**256 for r in rs)
        (3, True)
    """
    if n <= 0:
        return []
    if exponent_bits >= group.full_exponent_bits:
        qm1 = int(group.q) - 1
        return [secrets.randbelow(qm1) + 1 for _ in range(n)]
    nb = (exponent_bits + 7) // 8
    mask = (1 << exponent_bits) - 1
    buf = secrets.token_bytes(n * nb)
    out = [int.from_bytes(buf[i:i + nb], "little") & mask for i in range(0, n * nb, nb)]
    for k, r in enumerate(out):
        while r == 0:  # probability 2^-bits per draw
            r = secrets.randbits(exponent_bits)
        out[k] = r
    return out


def _resolve_bits(group: Group, exponent_bits: int | None) -> int:
    if exponent_bits is None:
        return group.default_exponent_bits
    if isinstance(exponent_bits, bool) or not isinstance(exponent_bits, int):
        raise ConfigError(f"exponent_bits: expected an int or None, got {exponent_bits!r}")
    if exponent_bits < MIN_EXPONENT_BITS:
        raise ConfigError(
            f"exponent_bits: expected >= {MIN_EXPONENT_BITS} (or None for the group "
            f"default {group.default_exponent_bits}), got {exponent_bits}"
        )
    return min(exponent_bits, group.full_exponent_bits)


@dataclass(frozen=True, slots=True)
class PublicKey:
    """Public key ``h = g^s`` in ``group``, tagged with its key ``epoch``.

    Serialized form (:meth:`to_bytes`): ``epoch`` as 4-byte big-endian, then ``h`` in
    ``group.byte_length`` bytes.
    """

    group: Group
    h: Any
    epoch: int = 0

    @property
    def fingerprint(self) -> str:
        """Short hex fingerprint (SHA-256 over p, g, h; 16 hex digits) for display."""
        grp = self.group
        digest = hashlib.sha256(
            b"encbilat-pk1"
            + int(grp.p).to_bytes(grp.byte_length, "big")
            + grp.element_to_bytes(grp.g)
            + grp.element_to_bytes(self.h)
        ).hexdigest()
        return digest[:16]

    def to_bytes(self) -> bytes:
        """``epoch`` (u32 big-endian) + ``h`` (fixed length)."""
        return int(self.epoch).to_bytes(4, "big") + self.group.element_to_bytes(self.h)

    @classmethod
    def from_bytes(cls, group: Group, data: bytes) -> PublicKey:
        """Load and validate (``h`` must be a QR in ``group``; CiphertextError otherwise)."""
        if len(data) != 4 + group.byte_length:
            raise CiphertextError(
                f"public key: expected {4 + group.byte_length} bytes for {group.name}, "
                f"got {len(data)}"
            )
        epoch = int.from_bytes(data[:4], "big")
        h = group.element_from_bytes(data[4:], "public key h")
        if h == 1:
            raise CiphertextError("public key h: h = 1 is not a valid public key")
        return cls(group, h, epoch)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict with the group, ``h`` (hex) and ``epoch``."""
        return {
            "group": self.group.to_json(),
            "h": format(int(self.h), "x"),
            "epoch": int(self.epoch),
            "fingerprint": self.fingerprint,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PublicKey:
        """Inverse of :meth:`to_json`; validates the group and ``h``."""
        try:
            group = Group.from_json(d["group"])
            h = group.validate_element(int(str(d["h"]), 16), "public key h")
            epoch = int(d.get("epoch", 0))
        except KeyError as exc:
            raise ConfigError(f"public key JSON: missing field {exc.args[0]!r}") from exc
        except ValueError as exc:
            if isinstance(exc, (ConfigError, CiphertextError)):
                raise
            raise ConfigError(f"public key JSON: bad value ({exc})") from exc
        return cls(group, h, epoch)

    def __str__(self) -> str:
        return f"PublicKey({self.group.name}, epoch={self.epoch}, fp={self.fingerprint})"


class KeyPair:
    """An ElGamal key pair. The secret exponent is hidden from repr/str/pickle/copy.

    Use :meth:`generate`. Only this class reads the secret exponent: the rest of the
    library uses :meth:`power`, :meth:`powers`, :meth:`decrypt_element` and
    :meth:`shifted` (a test greps the tree for ``._s``).

    Attributes:
        group: the group.
        public: the :class:`PublicKey` (same epoch).
        epoch: key epoch (0, 1, 2, … on rotation).
        exponent_bits: the length bound of the secret exponent.
    """

    __slots__ = ("__weakref__", "_s", "exponent_bits", "group", "public")

    def __init__(self, group: Group, secret: Any, *, epoch: int = 0,
                 exponent_bits: int | None = None) -> None:
        s = mpz(secret) % group.q
        if s == 0:
            raise ConfigError("secret exponent: must be nonzero mod q")
        self.group = group
        self._s = s
        self.exponent_bits = int(exponent_bits or max(int(s.bit_length()), MIN_EXPONENT_BITS))
        self.public = PublicKey(group, gmpy2.powmod(group.g, s, group.p), int(epoch))

    @classmethod
    def generate(cls, group: Group, *, exponent_bits: int | None = None,
                 epoch: int = 0) -> KeyPair:
        """New key pair with a secret from ``secrets``.

        Args:
            group: the group (never regenerated on rotation; pass the same one).
            exponent_bits: secret length; None = ``group.default_exponent_bits``.
            epoch: key epoch number (rotation: previous epoch + 1).
        """
        bits = _resolve_bits(group, exponent_bits)
        return cls(group, random_exponent(group, bits), epoch=epoch, exponent_bits=bits)

    @property
    def epoch(self) -> int:
        """Key epoch (same as ``public.epoch``)."""
        return self.public.epoch

    @property
    def fingerprint(self) -> str:
        """Fingerprint of the public key."""
        return self.public.fingerprint

    def __repr__(self) -> str:
        return (
            f"KeyPair(group={self.group.name}, epoch={self.epoch}, "
            f"fingerprint={self.fingerprint}, exponent_bits={self.exponent_bits}, "
            "secret=<hidden>)"
        )

    __str__ = __repr__

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise TypeError(
            "KeyPair holds a secret key and cannot be pickled or copied; send the "
            "PublicKey (kp.public.to_bytes()) instead"
        )

    def __getstate__(self) -> Any:
        raise TypeError("KeyPair holds a secret key and cannot be serialized")

    def __eq__(self, other: object) -> bool:
        return self is other

    __hash__ = object.__hash__

    # The only uses of the secret exponent s: every operation that needs it is here.
    def power(self, x: Any) -> Any:
        """``x^s mod p`` (the unmasking ``c1^s`` of a ciphertext, or a DH value ``h^s``)."""
        return gmpy2.powmod(x, self._s, self.group.p)

    def powers(self, xs: list[Any]) -> list[Any]:
        """``[x^s mod p for x in xs]`` in one batched call (the same exponent for all)."""
        if not xs:
            return []
        return list(gmpy2.powmod_base_list(xs, self._s, self.group.p))

    def decrypt_element(self, c1: Any, c2: Any) -> Any:
        """Textbook ElGamal decryption ``c2 · c1^(−s) mod p`` (the group element)."""
        p = self.group.p
        return c2 * gmpy2.invert(gmpy2.powmod(c1, self._s, p), p) % p

    def shifted(self, t: Any) -> KeyPair:
        """The key pair with secret ``s + t mod q`` at the next epoch (key update).

        Raises:
            ConfigError: ``s + t = 0 mod q``.
        """
        grp = self.group
        s_new = (self._s + mpz(t)) % grp.q
        if s_new == 0:
            raise ConfigError("update_key: s + t = 0 mod q; choose another t")
        bits = max(self.exponent_bits + 1, int(s_new.bit_length()))
        return KeyPair(grp, s_new, epoch=self.epoch + 1,
                       exponent_bits=min(bits, grp.full_exponent_bits))

    def describe(self) -> str:
        """JSON line with the public facts only (for logs)."""
        return json.dumps({"group": self.group.name, "epoch": self.epoch,
                           "fingerprint": self.fingerprint,
                           "exponent_bits": self.exponent_bits})
