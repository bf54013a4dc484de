"""ElGamal ciphertexts ``(c1, c2) = (g^r, m h^r)`` and their fixed-length wire form.

Example:
    >>> from encbilat.crypto.group import get_group
    >>> grp = get_group("ffdhe2048")
    >>> ct = Ciphertext(grp.g, grp.g)
    >>> len(ct.to_bytes(grp)) == 2 * grp.byte_length
    True
    >>> Ciphertext.from_bytes(grp, ct.to_bytes(grp)) == ct
    True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from encbilat.crypto.group import Group
from encbilat.errors import CiphertextError

__all__ = ["Ciphertext"]


@dataclass(frozen=True, slots=True)
class Ciphertext:
    """One ElGamal ciphertext; ``c1``/``c2`` are ``gmpy2.mpz`` elements of the QR subgroup.

    The constructor does not validate (hot path); data from outside must go through
    :meth:`from_bytes` or :meth:`validated`.
    """

    c1: Any
    c2: Any

    def to_bytes(self, group: Group) -> bytes:
        """``c1 || c2``, each ``group.byte_length`` bytes big-endian."""
        n = group.byte_length
        return int(self.c1).to_bytes(n, "big") + int(self.c2).to_bytes(n, "big")

    @classmethod
    def from_bytes(cls, group: Group, data: bytes) -> Ciphertext:
        """Parse and validate (length, ``1 ≤ c < p``, QR) or raise :class:`CiphertextError`."""
        n = group.byte_length
        if len(data) != 2 * n:
            raise CiphertextError(
                f"ciphertext: expected {2 * n} bytes for {group.name}, got {len(data)}"
            )
        c1 = group.validate_element(int.from_bytes(data[:n], "big"), "ciphertext c1")
        c2 = group.validate_element(int.from_bytes(data[n:], "big"), "ciphertext c2")
        return cls(c1, c2)

    def validated(self, group: Group) -> Ciphertext:
        """Return self after checking both components are group elements."""
        return Ciphertext(group.validate_element(self.c1, "ciphertext c1"),
                          group.validate_element(self.c2, "ciphertext c2"))

    def multiply(self, other: Ciphertext, group: Group) -> Ciphertext:
        """Homomorphic product: decrypts to the product of the plaintexts mod p."""
        p = group.p
        return Ciphertext(self.c1 * other.c1 % p, self.c2 * other.c2 % p)
