"""Fixed-base exponentiation with precomputed window tables (the fast path).

For a fixed base ``b`` and exponents of at most ``E`` bits, the table holds
:math:`T[i][d] = b^{d \\cdot 2^{w i}} \\bmod p` for every window ``i`` and digit
``0 ≤ d < 2^w``. Then

.. math::

    b^e = \\prod_i T[i][e_i], \\qquad e = \\sum_i e_i 2^{w i},

i.e. ``ceil(E / w)`` modular multiplications and no squarings. ``w = 8`` (one byte per
window) for exponents up to 512 bits, ``w = 4`` above (keeps tables at ≲ 8k entries).

Example:
    >>> from encbilat.crypto.group import get_group
    >>> grp = get_group("ffdhe2048")
    >>> t = FixedBaseTable(grp.g, grp.p, 256)
    >>> t.pow(12345) == pow(grp.g, 12345, grp.p)
    True
"""

from __future__ import annotations

import threading
from typing import Any

from gmpy2 import mpz

__all__ = ["FixedBaseTable", "table_for"]


class FixedBaseTable:
    """Window table for ``base^e mod p`` with ``0 ≤ e < 2^max_bits``.

    Args:
        base: the fixed base (a group element).
        p: the modulus.
        max_bits: the largest exponent length this table serves.

    Building costs about ``ceil(max_bits/w) * 2^w`` multiplications (≈ 8k for 256 bit).
    Instances are immutable after construction and safe to share between threads.
    """

    __slots__ = ("_rows", "_width", "max_bits", "p")

    def __init__(self, base: Any, p: Any, max_bits: int) -> None:
        if max_bits < 1:
            raise ValueError(f"max_bits: expected >= 1, got {max_bits}")
        self.p = mpz(p)
        self.max_bits = int(max_bits)
        self._width = 8 if max_bits <= 512 else 4
        w = self._width
        nrows = -(-self.max_bits // w)
        rows: list[list[Any]] = []
        b = mpz(base) % self.p
        pm = self.p
        for _ in range(nrows):
            row = [mpz(1), b]
            acc = b
            for _d in range(2, 1 << w):
                acc = acc * b % pm
                row.append(acc)
            rows.append(row)
            b = acc * b % pm  # b^(2^w) relative to the previous row's base
        self._rows = rows

    def pow(self, e: int) -> Any:
        """Return ``base^e mod p`` (``0 ≤ e < 2^max_bits``)."""
        e = int(e)
        if e < 0 or e.bit_length() > self.max_bits:
            raise ValueError(
                f"exponent: expected 0 <= e < 2^{self.max_bits}, got {e.bit_length()} bits"
            )
        p = self.p
        rows = self._rows
        acc = mpz(1)
        if self._width == 8:
            digits = e.to_bytes(len(rows), "little")
            for row, d in zip(rows, digits):
                if d:
                    acc = acc * row[d] % p
        else:
            raw = e.to_bytes((len(rows) + 1) // 2, "little")
            i = 0
            for byte in raw:
                lo, hi = byte & 15, byte >> 4
                if lo:
                    acc = acc * rows[i][lo] % p
                if hi and i + 1 < len(rows):
                    acc = acc * rows[i + 1][hi] % p
                i += 2
        return acc


_tables: dict[tuple[int, int, int], FixedBaseTable] = {}
_tables_lock = threading.Lock()


def table_for(base: Any, p: Any, max_bits: int) -> FixedBaseTable:
    """Shared (cached, thread-safe) table for a *public* base such as the generator ``g``.

    Only public bases may be cached here; per-key tables (for ``h``) are owned by
    their key's objects so retired keys are freed with them.
    """
    key = (int(base), int(p), int(max_bits))
    with _tables_lock:
        t = _tables.get(key)
    if t is None:
        t = FixedBaseTable(base, p, max_bits)
        with _tables_lock:
            t = _tables.setdefault(key, t)
    return t
