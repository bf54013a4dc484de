"""Fixed-base exponentiation with precomputed window tables (the fast path).

For a fixed base ``b`` and exponents of at most ``E`` bits, the table holds
:math:`T[i][d] = b^{d \\cdot 2^{w i}} \\bmod p` for every window ``i`` and digit
``0 ≤ d < 2^w``. Then

.. math::

    b^e = \\prod_i T[i][e_i], \\qquad e = \\sum_i e_i 2^{w i},

i.e. ``ceil(E / w)`` modular multiplications and no squarings. The time per
exponentiation is proportional to the number of windows (measured ≈ 1.7 µs per
multiplication at 2048 bit for every width 8…12), so the default window is the widest
``w ≤ 12`` whose table stays within :data:`TABLE_BUDGET_BYTES` (exponents up to 512
bits; ``w = 4`` above, for full-length exponents). Measured on ffdhe2048 with 256-bit
exponents (one table; build time on the shared 2-core machine):

=====  ==========  ========  =======  ========
``w``  mults/exp   µs/exp    MB       build
=====  ==========  ========  =======  ========
8      32          53        2.5      0.03 s
10     26          45        7.8      0.07 s
11     24          42        14.3     0.15 s
12     22          39        26.2     0.24 s
=====  ==========  ========  =======  ========

Defaults (the groups' RFC 7919 exponent lengths): ffdhe2048/225-bit w = 12 (19
multiplications, ≈ 23 MB), ffdhe3072/275-bit w = 11 (≈ 23 MB), ffdhe4096/325-bit
w = 10 (≈ 19 MB); w = 8 for the small fresh groups. The last window
only holds the digits the exponent length can reach.

Tables for a public key ``h`` are shared between every object that encrypts under that
key (:func:`key_table`, a weak cache: a retired key's table is freed with its last
user). :func:`batch_invert` is Montgomery's trick (one inversion for many elements).

Example:
    >>> from encbilat.crypto.group import get_group
    >>> grp = get_group("ffdhe2048")
    >>> t = FixedBaseTable(grp.g, grp.p, 256)
    >>> t.pow(12345) == pow(grp.g, 12345, grp.p)
    True
    >>> t.pow_many([1, 2]) == [grp.g, grp.g * grp.g % grp.p]
    True
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Generator, Sequence
from typing import Any

import gmpy2
from gmpy2 import mpz

__all__ = [
    "TABLE_BUDGET_BYTES",
    "FixedBaseTable",
    "batch_invert",
    "default_width",
    "key_table",
    "key_table_steps",
    "table_for",
]

#: Python object overhead per table entry on top of the limbs (measured: ≈ 56 bytes).
_ENTRY_OVERHEAD_BYTES = 56
#: Memory a default-width table may use (a node holds three: g, own h, peer h).
TABLE_BUDGET_BYTES = 32 * 1024 * 1024


def _table_bytes(max_bits: int, modulus_bits: int, w: int) -> int:
    full, rest = divmod(max_bits, w)
    entries = full * (1 << w) + ((1 << rest) if rest else 0)
    return entries * ((modulus_bits + 7) // 8 + _ENTRY_OVERHEAD_BYTES)


def default_width(max_bits: int, modulus_bits: int = 2048) -> int:
    """Window width used when none is given.

    Exponents above 512 bits (full length): 4. Moduli below 1536 bits (the fresh,
    insecure demonstration groups): 8 — a multiplication is so cheap there that cache
    misses dominate and wider tables are measured slower (safe-128: 3.7 µs per
    exponentiation at ``w = 8``, 7.1 µs at ``w = 10``). Otherwise the widest ``w`` in
    8…12 whose table fits :data:`TABLE_BUDGET_BYTES`.

    Example:
        >>> default_width(256, 2048), default_width(320, 3072), default_width(2047, 2048)
        (12, 11, 4)
        >>> default_width(127, 128)
        8
    """
    if max_bits > 512:
        return 4
    if modulus_bits < 1536:
        return 8
    for w in (12, 11, 10, 9):
        if _table_bytes(max_bits, modulus_bits, w) <= TABLE_BUDGET_BYTES:
            return w
    return 8


class FixedBaseTable:
    """Window table for ``base^e mod p`` with ``0 ≤ e < 2^max_bits``.

    Args:
        base: the fixed base (a group element).
        p: the modulus.
        max_bits: the largest exponent length this table serves.
        width: window width in bits (1…16); None = :func:`default_width`.

    Building costs about ``ceil(max_bits/w) * 2^w`` multiplications (≈ 86k for 256 bit
    at ``w = 12``, ≈ 0.24 s at 2048 bit). Instances are immutable after construction
    and safe to share between threads.

    Example:
        >>> from encbilat.crypto.group import get_group
        >>> grp = get_group("ffdhe2048")
        >>> FixedBaseTable(grp.g, grp.p, 256, width=8).pow(3) == grp.g ** 3 % grp.p
        True
    """

    __slots__ = ("__weakref__", "_rows", "_width", "max_bits", "p")

    def __init__(self, base: Any, p: Any, max_bits: int, width: int | None = None) -> None:
        for _ in self._build(base, p, max_bits, width, 0):
            pass

    @classmethod
    def build_steps(cls, base: Any, p: Any, max_bits: int, width: int | None = None,
                    chunk: int = 128) -> Generator[None, None, FixedBaseTable]:
        """Build a table in slices: a generator that yields after every ``chunk`` entries.

        Lets a real-time loop build a key's table in the slack of its periods (each
        ``next()`` costs about ``chunk`` modular multiplications); the table is the
        generator's return value (``table = yield from FixedBaseTable.build_steps(...)``).
        """
        table = cls.__new__(cls)
        yield from table._build(base, p, max_bits, width, max(1, int(chunk)))
        return table

    def _build(self, base: Any, p: Any, max_bits: int, width: int | None,
               chunk: int) -> Generator[None, None, None]:
        if max_bits < 1:
            raise ValueError(f"max_bits: expected >= 1, got {max_bits}")
        pm = mpz(p)
        w = default_width(int(max_bits), int(pm.bit_length())) if width is None else int(width)
        if not 1 <= w <= 16:
            raise ValueError(f"width: expected 1..16 bits, got {width}")
        self.p = pm
        self.max_bits = int(max_bits)
        self._width = w
        nrows = -(-self.max_bits // w)
        rows: list[list[Any]] = []
        b = mpz(base) % pm
        done = 0
        for i in range(nrows):
            # the last window only needs the digits a max_bits exponent can reach
            size = 1 << min(w, self.max_bits - w * i)
            row = [mpz(1), b]
            acc = b
            for _d in range(2, size):
                acc = acc * b % pm
                row.append(acc)
                done += 1
                if chunk and done % chunk == 0:
                    yield
            rows.append(row[:size])
            if i + 1 < nrows:
                b = acc * b % pm  # b^(2^w) relative to this row's base
        self._rows = rows

    def release_steps(self, rows_per_slice: int = 1) -> Generator[None, None, None]:
        """Free the table a few rows at a time (a generator; the table is unusable after).

        Freeing a 26 MB table (≈ 90k integers) at once takes ~10 ms; a real-time loop
        releases a retired key's table in its slack instead. Only for a table nobody
        uses any more.
        """
        rows = self._rows
        while rows:
            del rows[-max(1, int(rows_per_slice)):]
            yield

    @property
    def width(self) -> int:
        """Window width in bits."""
        return self._width

    @property
    def entries(self) -> int:
        """Number of stored group elements."""
        return sum(len(r) for r in self._rows)

    @property
    def memory_bytes(self) -> int:
        """Approximate memory of the table (limbs plus per-object overhead)."""
        return self.entries * ((int(self.p.bit_length()) + 7) // 8 + _ENTRY_OVERHEAD_BYTES)

    @property
    def multiplications(self) -> int:
        """Modular multiplications per exponentiation (at most; zero digits are skipped)."""
        return len(self._rows)

    def _check(self, e: int) -> int:
        e = int(e)
        if e < 0 or e.bit_length() > self.max_bits:
            raise ValueError(
                f"exponent: expected 0 <= e < 2^{self.max_bits}, got {e.bit_length()} bits"
            )
        return e

    def pow(self, e: int) -> Any:
        """Return ``base^e mod p`` (``0 ≤ e < 2^max_bits``)."""
        return self.pow_many((e,))[0]

    def pow_many(self, exponents: Sequence[int]) -> list[Any]:
        """``[base^e mod p for e in exponents]`` (one call, less interpreter overhead)."""
        p = self.p
        rows = self._rows
        first, rest = rows[0], rows[1:]
        w = self._width
        mask = (1 << w) - 1
        out: list[Any] = []
        append = out.append
        for e in exponents:
            e = self._check(e)
            if w == 8:
                digits = e.to_bytes(len(rows), "little")
                acc = first[digits[0]]  # no multiplication by 1 for the first window
                for row, d in zip(rest, digits[1:]):
                    if d:
                        acc = acc * row[d] % p
            else:
                acc = first[e & mask]
                e >>= w
                for row in rest:
                    d = e & mask
                    if d:
                        acc = acc * row[d] % p
                    e >>= w
            append(acc)
        return out


def batch_invert(values: Sequence[Any], p: Any) -> list[Any]:
    """Inverses mod ``p`` of all ``values`` with one ``invert`` (Montgomery's trick).

    ``3(n − 1)`` multiplications plus one inversion instead of ``n`` inversions.

    Raises:
        ZeroDivisionError: some value is not invertible mod ``p``.

    Example:
        >>> batch_invert([2, 3], 7) == [4, 5]
        True
    """
    n = len(values)
    if n == 0:
        return []
    pm = mpz(p)
    prefix = [mpz(values[0]) % pm]
    for v in values[1:]:
        prefix.append(prefix[-1] * v % pm)
    inv = gmpy2.invert(prefix[-1], pm)
    if inv == 0:  # gmpy2 returns 0 for modulus 1; keep the contract explicit
        raise ZeroDivisionError("batch_invert: a value is not invertible")
    out: list[Any] = [None] * n
    for i in range(n - 1, 0, -1):
        out[i] = inv * prefix[i - 1] % pm
        inv = inv * values[i] % pm
    out[0] = inv
    return out


_tables: dict[tuple[int, int, int, int], FixedBaseTable] = {}
_tables_lock = threading.Lock()
_key_tables: weakref.WeakValueDictionary[tuple[int, int, int, int], FixedBaseTable] = \
    weakref.WeakValueDictionary()
#: Tables built in slices (:func:`key_table_steps`) that no holder has taken yet. The
#: weak cache alone would drop such a table the moment the building generator returns
#: (a caller that ignores the generator's value, e.g. a real-time loop's slack runner),
#: and its first user would then rebuild it at once: a 20–40 ms stall on a key switch.
#: Kept strongly until :func:`key_table` hands it out; bounded (oldest dropped first).
_handoff: dict[tuple[int, int, int, int], FixedBaseTable] = {}
_HANDOFF_MAX = 4


def _cached(cache: Any, base: Any, p: Any, max_bits: int,
            width: int | None) -> FixedBaseTable:
    pm = mpz(p)
    w = default_width(int(max_bits), int(pm.bit_length())) if width is None else int(width)
    key = (int(base), int(pm), int(max_bits), w)
    with _tables_lock:
        t = cache.get(key)
        if cache is _key_tables:
            pinned = _handoff.pop(key, None)  # the caller holds it from now on
            t = pinned if t is None else t
    if t is None:
        built = FixedBaseTable(base, p, max_bits, w)  # outside the lock (≈ 0.1 s)
        with _tables_lock:
            t = cache.get(key)
            if t is None:
                cache[key] = t = built
    return t


def table_for(base: Any, p: Any, max_bits: int, width: int | None = None) -> FixedBaseTable:
    """Shared (cached for the process lifetime, thread-safe) table for a group generator.

    Only long-lived public bases such as ``g`` belong here; for public keys use
    :func:`key_table`, whose entries are freed with their last user.
    """
    return _cached(_tables, base, p, max_bits, width)


def key_table(h: Any, p: Any, max_bits: int, width: int | None = None) -> FixedBaseTable:
    """Table for a public key ``h``, shared by every holder while one is alive (weak cache).

    The yaw and pitch controllers of one side (same key pair) and their peer's
    encryptors share one table per key instead of building one each. The table holds
    public data only (powers of ``h``); a retired key's table goes away with the last
    :class:`~encbilat.crypto.plant.PlantSide` or
    :class:`~encbilat.crypto.encryptor.Encryptor` that used it.
    """
    return _cached(_key_tables, h, p, max_bits, width)


def key_table_steps(h: Any, p: Any, max_bits: int, width: int | None = None,
                    chunk: int = 128) -> Generator[None, None, FixedBaseTable]:
    """:func:`key_table` built in slices (see :meth:`FixedBaseTable.build_steps`).

    A table already cached for ``h`` is returned at once; otherwise the generator
    yields every ``chunk`` entries and caches the finished table. The finished table
    is also kept (strongly) until the next :func:`key_table` call for the same key
    takes it, so a caller may drop the generator's value: the table's first user (an
    :class:`~encbilat.crypto.encryptor.Encryptor` under that key, built at a key
    switch) then finds it instead of rebuilding it inside a period.
    """
    pm = mpz(p)
    w = default_width(int(max_bits), int(pm.bit_length())) if width is None else int(width)
    key = (int(h), int(pm), int(max_bits), w)
    with _tables_lock:
        t = _key_tables.get(key)
    if t is not None:
        return t
    built = yield from FixedBaseTable.build_steps(h, pm, max_bits, w, chunk)
    with _tables_lock:
        t = _key_tables.get(key)
        if t is None:
            _key_tables[key] = t = built
        _handoff.pop(key, None)
        _handoff[key] = t
        while len(_handoff) > _HANDOFF_MAX:
            del _handoff[next(iter(_handoff))]
    return t
