"""The straightforward ElGamal implementation: the reference the fast path is tested against.

Each encryption costs two full ``powmod`` (``g^r``, ``h^r``), each decryption one
(``c1^s``, then an inverse). Nothing is cached.

Example:
    >>> from encbilat.crypto.group import generate_group
    >>> from encbilat.crypto.keys import KeyPair
    >>> kp = KeyPair.generate(generate_group(64))
    >>> m = kp.group.g ** 5 % kp.group.p
    >>> decrypt(kp, encrypt(kp.public, m)) == m
    True
"""

from __future__ import annotations

from typing import Any

import gmpy2
from gmpy2 import mpz

from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.group import Group
from encbilat.crypto.keys import KeyPair, PublicKey, random_exponent

__all__ = ["decrypt", "encrypt", "encrypt_with", "multiply"]


def encrypt(pk: PublicKey, m: Any, exponent_bits: int | None = None) -> Ciphertext:
    """``Enc(m) = (g^r, m h^r)`` with fresh ``r`` of ``exponent_bits`` (default: group's)."""
    grp = pk.group
    r = random_exponent(grp, exponent_bits or grp.default_exponent_bits)
    return encrypt_with(pk, m, r)


def encrypt_with(pk: PublicKey, m: Any, r: Any) -> Ciphertext:
    """Deterministic encryption with a given randomizer ``r`` (tests only)."""
    grp = pk.group
    p = grp.p
    return Ciphertext(gmpy2.powmod(grp.g, r, p), mpz(m) * gmpy2.powmod(pk.h, r, p) % p)


def decrypt(keypair: KeyPair, ct: Ciphertext) -> Any:
    """``Dec(c) = c2 · c1^(−s) mod p`` (one powmod and one inverse)."""
    return keypair.decrypt_element(ct.c1, ct.c2)


def multiply(a: Ciphertext, b: Ciphertext, group: Group) -> Ciphertext:
    """Homomorphic product ``(a1 b1, a2 b2) mod p``: ``Dec(a·b) = Dec(a) Dec(b) mod p``."""
    p = group.p
    return Ciphertext(a.c1 * b.c1 % p, a.c2 * b.c2 % p)
