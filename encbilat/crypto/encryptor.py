"""Fast encryption under one public key: window tables plus a randomizer pool.

An :class:`Encryptor` serves one public key — the plant side's own key or a *peer's*
(the leader encrypts θ and τ̂_e for the follower under the follower's key). Per
encryption the online cost is one encoding and one modular multiplication,
``(g^r, m·h^r)``, with ``(g^r, h^r)`` taken from a pool that :meth:`Encryptor.refill`
fills between control periods using fixed-base tables for ``g`` and ``h`` (the ``h``
table is shared with every other user of the same public key; a refill draws all its
exponents from one ``secrets`` call). An empty
pool never fails: the pair is then computed on the spot (slower; counted in
``pool_misses``).

Thread safety: one Encryptor is used from one thread (encrypt and refill on the same
thread); different Encryptors may run in parallel (the shared ``g`` and ``h`` tables are
immutable; the caches that hand them out are lock-protected).

Example:
    >>> from encbilat.crypto.group import generate_group
    >>> from encbilat.crypto.keys import KeyPair
    >>> from encbilat.crypto import reference
    >>> kp = KeyPair.generate(generate_group(128))
    >>> enc = Encryptor(kp.public, 1e6)
    >>> enc.refill(8)
    8
    >>> ct = enc.encrypt(1.5)
    >>> enc.encoder.decode_real(reference.decrypt(kp, ct))
    1.5
"""

from __future__ import annotations

from collections import deque
from typing import Any

from gmpy2 import mpz

from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.encoding import Encoder
from encbilat.crypto.fastexp import key_table, table_for
from encbilat.crypto.keys import PublicKey, _resolve_bits, random_exponent, random_exponents

__all__ = ["Encryptor"]


class Encryptor:
    """Encrypt reals under ``public_key`` with scaling ``gamma``.

    Args:
        public_key: the receiver's public key.
        gamma: scaling γ (γ_p for signals).
        exponent_bits: randomizer length; None = the group's default (short for RFC
            groups, full for fresh groups).
        pool_capacity: how many randomizers :meth:`refill` keeps ready by default.
        table_width: window width of the key's table (None = the default; a narrow
            table builds in a fraction of the time, e.g. for a peer's rotated key).
    """

    def __init__(self, public_key: PublicKey, gamma: float, *,
                 exponent_bits: int | None = None, pool_capacity: int = 32,
                 table_width: int | None = None) -> None:
        grp = public_key.group
        self.public_key = public_key
        self.group = grp
        self.encoder = Encoder(grp, gamma)
        self.exponent_bits = _resolve_bits(grp, exponent_bits)
        self.pool_capacity = int(pool_capacity)
        self._g_table = table_for(grp.g, grp.p, self.exponent_bits)
        self._h_table = key_table(public_key.h, grp.p, self.exponent_bits, table_width)
        self._pool: deque[tuple[Any, Any]] = deque()
        self.pool_misses = 0

    @property
    def epoch(self) -> int:
        """Epoch of the public key encrypted under."""
        return self.public_key.epoch

    @property
    def pool_size(self) -> int:
        """Randomizer pairs ready for use."""
        return len(self._pool)

    def _fresh(self) -> tuple[Any, Any]:
        r = random_exponent(self.group, self.exponent_bits)
        return self._g_table.pow(r), self._h_table.pow(r)

    def refill(self, n: int | None = None) -> int:
        """Top the pool up to ``n`` pairs (default ``pool_capacity``); returns pairs added.

        Call between control periods (off the critical path).
        """
        target = self.pool_capacity if n is None else int(n)
        pool = self._pool
        added = max(0, target - len(pool))
        if added:
            rs = random_exponents(self.group, self.exponent_bits, added)
            pool.extend(zip(self._g_table.pow_many(rs), self._h_table.pow_many(rs)))
        return added

    def randomizer_pairs(self, exponents: list[int]) -> list[tuple[Any, Any]]:
        """``(g^r, h^r)`` for given randomizers (e.g. derived by a CrossKey), from the tables."""
        return list(zip(self._g_table.pow_many(exponents), self._h_table.pow_many(exponents)))

    def encrypt_with(self, x: float, pair: tuple[Any, Any]) -> Ciphertext:
        """``Enc(encode(x))`` with the randomizer pair ``(g^r, h^r)`` given (one mulmod)."""
        return Ciphertext(pair[0], self.encoder.encode(x) * pair[1] % self.group.p)

    def encrypt_plaintext(self, m: Any) -> Ciphertext:
        """Encrypt an already-encoded plaintext ``m`` (a QR in ``[1, p)``)."""
        if self._pool:
            gr, hr = self._pool.popleft()
        else:
            self.pool_misses += 1
            gr, hr = self._fresh()
        return Ciphertext(gr, mpz(m) * hr % self.group.p)

    def encrypt(self, x: float) -> Ciphertext:
        """``Enc(encode(x))`` with a pooled randomizer (fresh if the pool is empty)."""
        return self.encrypt_plaintext(self.encoder.encode(x))
