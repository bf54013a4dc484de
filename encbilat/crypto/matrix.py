"""Enc(Φ) and the untrusted controller side of the encrypted product (seed's f^×).

:class:`EncryptedMatrix` is *public* material: the group, the plant's public key and
epoch, Φ's shape, its nonzero mask and one ciphertext per nonzero entry (row-major).
Structural zeros of Φ are skipped; the mask reveals only Φ's sparsity pattern, which
the seed paper publishes anyway.

:class:`ControllerSide` is built from an EncryptedMatrix only (e.g. one received as
bytes over the network), so it cannot reach a secret key. :meth:`ControllerSide.multiply`
returns the element-wise products ``Enc(Φ̄_ij) · Enc(ξ̄_j)`` as real ciphertexts
``(c1, c2)`` — the plant side decrypts and sums them.

Wire format of an EncryptedMatrix (:meth:`EncryptedMatrix.to_bytes`)::

    b"EBEM" | version u8 (=1) | header length u32 | header (UTF-8 JSON: group, h,
    epoch, shape, mask as '0'/'1' string) | nnz × (c1 || c2), fixed length each

Example:
    >>> import numpy as np
    >>> from encbilat.crypto.group import generate_group
    >>> from encbilat.crypto.keys import KeyPair
    >>> from encbilat.crypto.plant import PlantSide
    >>> kp = KeyPair.generate(generate_group(128))
    >>> phi = np.array([[1.0, 0.0], [0.5, -2.0]])
    >>> plant = PlantSide(kp, phi, gamma_c=1e8, gamma_p=1e8, xi_bound=np.array([5.0, 5.0]))
    >>> ctrl = ControllerSide(EncryptedMatrix.from_bytes(plant.encrypted_matrix().to_bytes()))
    >>> psi = plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(np.array([2.0, 1.0]))))
    >>> [round(float(v), 6) for v in psi]
    [2.0, -1.0]
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.group import Group
from encbilat.crypto.keys import PublicKey
from encbilat.errors import CiphertextError, ConfigError

__all__ = ["ControllerSide", "EncryptedMatrix", "Products"]

_MAGIC = b"EBEM"
_VERSION = 1
_PMAGIC = b"EBPR"


class EncryptedMatrix:
    """Enc(Φ) for the nonzero entries of Φ; public material only.

    Attributes:
        public_key: the plant's public key (its ``group`` and ``epoch``).
        shape: (rows, cols) of Φ.
        mask: boolean (rows, cols) array, True where Φ is structurally nonzero (read-only).
        ciphertexts: one :class:`Ciphertext` per True in ``mask``, row-major.
    """

    __slots__ = ("ciphertexts", "mask", "public_key", "shape")

    def __init__(self, public_key: PublicKey, mask: npt.ArrayLike,
                 ciphertexts: Sequence[Ciphertext]) -> None:
        m = np.array(mask, dtype=bool)
        if m.ndim != 2:
            raise CiphertextError(f"encrypted matrix: mask must be 2-D, got shape {m.shape}")
        if int(m.sum()) != len(ciphertexts):
            raise CiphertextError(
                f"encrypted matrix: mask has {int(m.sum())} nonzero entries but "
                f"{len(ciphertexts)} ciphertexts were given"
            )
        m.setflags(write=False)
        self.public_key = public_key
        self.mask = m
        self.shape: tuple[int, int] = (int(m.shape[0]), int(m.shape[1]))
        self.ciphertexts: tuple[Ciphertext, ...] = tuple(ciphertexts)

    @property
    def group(self) -> Group:
        """The group of the public key."""
        return self.public_key.group

    @property
    def epoch(self) -> int:
        """Key epoch the entries are encrypted under."""
        return self.public_key.epoch

    @property
    def nnz(self) -> int:
        """Number of encrypted (nonzero) entries."""
        return len(self.ciphertexts)

    def to_bytes(self) -> bytes:
        """Serialize (see the module docstring for the layout)."""
        grp = self.group
        header = json.dumps({
            "group": grp.to_json(),
            "h": format(int(self.public_key.h), "x"),
            "epoch": self.epoch,
            "shape": list(self.shape),
            "mask": "".join("1" if v else "0" for v in self.mask.ravel()),
        }, separators=(",", ":")).encode()
        body = b"".join(ct.to_bytes(grp) for ct in self.ciphertexts)
        return (_MAGIC + bytes([_VERSION]) + len(header).to_bytes(4, "big") + header + body)

    @classmethod
    def from_bytes(cls, data: bytes) -> EncryptedMatrix:
        """Parse and validate everything: group, public key, mask, every ciphertext."""

        if len(data) < 9 or data[:4] != _MAGIC:
            raise CiphertextError("encrypted matrix: bad magic; expected an EBEM blob")
        if data[4] != _VERSION:
            raise CiphertextError(
                f"encrypted matrix: version {data[4]} unsupported (expected {_VERSION})"
            )
        hlen = int.from_bytes(data[5:9], "big")
        try:
            header = json.loads(data[9 : 9 + hlen].decode())
            grp = Group.from_json(header["group"])
            h = grp.validate_element(int(header["h"], 16), "public key h")
            pk = PublicKey(grp, h, int(header["epoch"]))
            rows, cols = (int(v) for v in header["shape"])
            bits = header["mask"]
            if len(bits) != rows * cols or set(bits) - {"0", "1"}:
                raise CiphertextError("encrypted matrix: mask does not match shape")
            mask = np.array([c == "1" for c in bits], dtype=bool).reshape(rows, cols)
        except (KeyError, TypeError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CiphertextError(f"encrypted matrix: bad header ({exc!r})") from exc
        except ConfigError as exc:
            raise CiphertextError(f"encrypted matrix: bad group ({exc})") from exc
        body = data[9 + hlen :]
        n = 2 * grp.byte_length
        nnz = int(mask.sum())
        if len(body) != nnz * n:
            raise CiphertextError(
                f"encrypted matrix: expected {nnz} ciphertexts ({nnz * n} bytes), "
                f"got {len(body)} bytes"
            )
        cts = [Ciphertext.from_bytes(grp, body[k * n : (k + 1) * n]) for k in range(nnz)]
        return cls(pk, mask, cts)

    def __repr__(self) -> str:
        return (f"EncryptedMatrix({self.group.name}, epoch={self.epoch}, shape={self.shape}, "
                f"nnz={self.nnz}, key={self.public_key.fingerprint})")


class Products:
    """Ciphertexts of the products ``Φ̄_ij ξ̄_j`` for Φ's nonzero entries, row-major.

    Stored as two parallel lists ``c1``, ``c2`` (fast); indexing gives a Ciphertext.
    :meth:`ControllerSide.multiply` computes ``c1`` on first access: the plant side's
    fast decryption needs only ``c2`` (it knows the masks), so a period does not pay
    for ``c1`` unless someone reads it (the textbook decryption, serialization).
    """

    __slots__ = ("_c1", "_lazy", "c2", "epoch")

    def __init__(self, c1: list[Any] | None, c2: list[Any], epoch: int, *,
                 _lazy: tuple[list[Any], list[Any], list[int], Any] | None = None) -> None:
        if c1 is None and _lazy is None:
            raise CiphertextError("Products: c1 missing")
        self._c1 = c1
        self._lazy = _lazy
        self.c2 = c2
        self.epoch = int(epoch)

    @property
    def c1(self) -> list[Any]:
        """First components ``c1(Φ_ij)·c1(ξ_j)`` (computed on first access)."""
        if self._c1 is None:
            a1, x1, cols, p = self._lazy  # type: ignore[misc]
            self._c1 = [a * x1[j] % p for a, j in zip(a1, cols)]
            self._lazy = None
        return self._c1

    def __len__(self) -> int:
        return len(self.c1)

    def __getitem__(self, k: int) -> Ciphertext:
        return Ciphertext(self.c1[k], self.c2[k])

    def ciphertexts(self) -> list[Ciphertext]:
        """All products as :class:`Ciphertext` objects."""
        return [Ciphertext(a, b) for a, b in zip(self.c1, self.c2)]

    def to_bytes(self, group: Group) -> bytes:
        """``b"EBPR" | epoch u32 | count u16 | count × (c1 || c2)``."""
        n = group.byte_length
        parts = [_PMAGIC, self.epoch.to_bytes(4, "big"), len(self).to_bytes(2, "big")]
        for a, b in zip(self.c1, self.c2):
            parts.append(int(a).to_bytes(n, "big"))
            parts.append(int(b).to_bytes(n, "big"))
        return b"".join(parts)

    @classmethod
    def from_bytes(cls, group: Group, data: bytes) -> Products:
        """Parse and validate every product ciphertext."""
        if len(data) < 10 or data[:4] != _PMAGIC:
            raise CiphertextError("products: bad magic; expected an EBPR blob")
        epoch = int.from_bytes(data[4:8], "big")
        count = int.from_bytes(data[8:10], "big")
        n = 2 * group.byte_length
        body = data[10:]
        if len(body) != count * n:
            raise CiphertextError(
                f"products: expected {count * n} bytes for {count} ciphertexts, got {len(body)}"
            )
        cts = [Ciphertext.from_bytes(group, body[k * n : (k + 1) * n]) for k in range(count)]
        return cls([c.c1 for c in cts], [c.c2 for c in cts], epoch)


class ControllerSide:
    """The untrusted encrypted controller: Enc(Φ) and a public key, no secret.

    Args:
        enc_matrix: Enc(Φ), typically ``EncryptedMatrix.from_bytes(...)``.

    Thread safety: immutable after construction; :meth:`multiply` may run anywhere.
    """

    __slots__ = ("_a1", "_a2", "_cols", "_p", "enc_matrix")

    def __init__(self, enc_matrix: EncryptedMatrix) -> None:
        if not isinstance(enc_matrix, EncryptedMatrix):
            raise TypeError(
                f"ControllerSide: expected an EncryptedMatrix, got {type(enc_matrix).__name__}"
            )
        self.enc_matrix = enc_matrix
        self._p = enc_matrix.group.p
        self._a1 = [ct.c1 for ct in enc_matrix.ciphertexts]
        self._a2 = [ct.c2 for ct in enc_matrix.ciphertexts]
        self._cols = [int(j) for _, j in zip(*np.nonzero(enc_matrix.mask))]

    @property
    def epoch(self) -> int:
        """Key epoch of Enc(Φ); inputs must be under the same key."""
        return self.enc_matrix.epoch

    @property
    def public_key(self) -> PublicKey:
        """The plant's public key."""
        return self.enc_matrix.public_key

    def multiply(self, enc_xi: Sequence[Ciphertext]) -> Products:
        """Element-wise ``Enc(Φ̄_ij) · Enc(ξ̄_j)`` for every nonzero (i, j), row-major.

        Args:
            enc_xi: one ciphertext per column of Φ, all under this key (already
                validated when they were received); None for a column without a
                nonzero entry.
        """
        ncols = self.enc_matrix.shape[1]
        if len(enc_xi) != ncols:
            raise CiphertextError(
                f"multiply: expected {ncols} input ciphertexts (one per column of Φ), "
                f"got {len(enc_xi)}"
            )
        p = self._p
        # a column no nonzero entry uses may be None (the plant side skips it)
        x1 = [None if ct is None else ct.c1 for ct in enc_xi]
        x2 = [None if ct is None else ct.c2 for ct in enc_xi]
        cols = self._cols
        c2 = [a * x2[j] % p for a, j in zip(self._a2, cols)]
        return Products(None, c2, self.epoch, _lazy=(self._a1, x1, cols, p))
