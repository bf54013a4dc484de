"""Dynamic keys (the seed's future work; Teranishi et al. 2020).

Key update with a fresh random ``t``:

.. math::

    s' = s + t \\bmod q, \\qquad h' = h\\,g^t,

and ciphertext update with a fresh ``u`` (re-randomizes, moves to the new key without
decrypting):

.. math::

    (c_1, c_2) \\mapsto (c_1 g^u,\\; c_2\\, c_1^t\\, h'^u).

Check: :math:`\\mathrm{Dec}'(\\cdot) = c_2 c_1^t h'^u / (c_1 g^u)^{s+t} = m`.

Who holds what (following Teranishi et al.): ``t`` is generated and kept by the
**plant side** (it holds ``s`` anyway; ``t`` together with either key yields the other,
so a :class:`KeyUpdate` is secret, hidden from repr and unpicklable). The plant side
updates Enc(Φ) (:func:`update_encrypted_matrix`) and sends the controller the
re-randomized ciphertexts plus the new public key; the controller never sees ``t``.
Fresh signals are simply encrypted under ``h'``. The old key is dropped after the switch.

Example:
    >>> from encbilat.crypto.group import generate_group
    >>> from encbilat.crypto.keys import KeyPair
    >>> from encbilat.crypto import reference
    >>> kp = KeyPair.generate(generate_group(128))
    >>> m = kp.group.g ** 7 % kp.group.p
    >>> ct = reference.encrypt(kp.public, m)
    >>> kp2, upd = update_key(kp)
    >>> reference.decrypt(kp2, update_ciphertext(ct, upd, kp2.public)) == m
    True
    >>> kp2.epoch
    1
"""

from __future__ import annotations

from typing import Any

import gmpy2
from gmpy2 import mpz

from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.keys import KeyPair, PublicKey, random_exponent
from encbilat.crypto.matrix import EncryptedMatrix
from encbilat.errors import ConfigError, KeyEpochError

__all__ = ["KeyUpdate", "update_ciphertext", "update_encrypted_matrix", "update_key"]


class KeyUpdate:
    """The secret update token ``t`` from epoch ``old_epoch`` to ``new_epoch``.

    Attributes:
        old_public: public key before the update.
        new_public: public key after (``h' = h g^t``).
    """

    __slots__ = ("_t", "new_public", "old_public")

    def __init__(self, t: Any, old_public: PublicKey, new_public: PublicKey) -> None:
        self._t = mpz(t)
        self.old_public = old_public
        self.new_public = new_public

    @property
    def old_epoch(self) -> int:
        """Epoch of the old key."""
        return self.old_public.epoch

    @property
    def new_epoch(self) -> int:
        """Epoch of the new key."""
        return self.new_public.epoch

    def __repr__(self) -> str:
        return (f"KeyUpdate({self.old_public.fingerprint}@{self.old_epoch} -> "
                f"{self.new_public.fingerprint}@{self.new_epoch}, t=<hidden>)")

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise TypeError("KeyUpdate holds the secret t and cannot be pickled or copied")


def update_key(keypair: KeyPair, t: int | None = None) -> tuple[KeyPair, KeyUpdate]:
    """New key ``s' = s + t`` (epoch + 1) and the update token.

    Args:
        keypair: the current key pair.
        t: the update exponent; None draws one from ``secrets`` with the key's length.
    """
    grp = keypair.group
    tt = random_exponent(grp, keypair.exponent_bits) if t is None else mpz(t) % grp.q
    if tt == 0:
        raise ConfigError("update_key: t must be nonzero mod q")
    new = keypair.shifted(tt)
    return new, KeyUpdate(tt, keypair.public, new.public)


def update_ciphertext(ct: Ciphertext, update: KeyUpdate,
                      new_public_key: PublicKey) -> Ciphertext:
    """Move ``ct`` from the old key to ``new_public_key`` and re-randomize it."""
    if new_public_key.h != update.new_public.h:
        raise KeyEpochError(
            f"update_ciphertext: the update leads to key {update.new_public.fingerprint}, "
            f"got {new_public_key.fingerprint}"
        )
    grp = new_public_key.group
    p = grp.p
    u = random_exponent(grp, grp.default_exponent_bits)
    c1 = ct.c1 * gmpy2.powmod(grp.g, u, p) % p
    c2 = ct.c2 * gmpy2.powmod(ct.c1, update._t, p) % p * gmpy2.powmod(new_public_key.h, u, p) % p
    return Ciphertext(c1, c2)


def update_encrypted_matrix(em: EncryptedMatrix, update: KeyUpdate) -> EncryptedMatrix:
    """Enc(Φ) under the new key (new epoch), every entry re-randomized.

    The plant side adopts it with ``PlantSide(new_kp, phi, ..., encrypted_phi=em2)``.
    """
    if em.public_key.h != update.old_public.h:
        raise KeyEpochError(
            f"update_encrypted_matrix: matrix is under key {em.public_key.fingerprint}, "
            f"the update starts from {update.old_public.fingerprint}"
        )
    new_pk = update.new_public
    return EncryptedMatrix(new_pk, em.mask,
                           [update_ciphertext(ct, update, new_pk) for ct in em.ciphertexts])
