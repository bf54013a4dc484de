"""Real numbers ↔ plaintexts (quadratic residues mod p) with a scaling factor γ.

Encoding (seed §IV, DESIGN §4):

.. math::

    x \\mapsto a = \\operatorname{round}(\\gamma x) \\in \\mathbb{Z}, \\qquad
    \\bar x = a' \\bmod p,

where ``a'`` is the nearest *signed* integer to ``a`` whose residue is a QR. Because
:math:`p \\equiv 3 \\pmod 4`, −1 is a non-residue, so ``a'`` is QR iff
``jacobi(|a'|, p) = sign(a')``; the search runs on the signed integer (never on the
residue), alternating toward zero first (``a - sign(a) d`` before ``a + sign(a) d``,
``d = 1, 2, …``; for ``a = 0``: ``+1`` first, and 1 is always a QR). The search is
deterministic, so decoded results never depend on encryption randomness.

Zero: 0 is not in the group. A *signal* that rounds to 0 encodes to the nearest QR, 1,
an extra error of 1/γ (inside the quantization bound). Structural zeros of Φ are not
encoded at all: :class:`~encbilat.crypto.EncryptedMatrix` skips them and carries the
public nonzero mask, which reveals only Φ's sparsity pattern (published in the paper).

Decoding: ``m ≤ q → m``, else ``m − p`` (the signed representative), then ``/ scale``.

Example:
    >>> from encbilat.crypto.group import get_group
    >>> enc = Encoder(get_group("ffdhe2048"), 1e6)
    >>> m = enc.encode(-0.25)
    >>> abs(enc.decode(m) + 250000) <= QR_MAX_STEP      # nearest QR to -250000
    True
    >>> round(enc.decode_real(m), 4)
    -0.25
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import gmpy2
from gmpy2 import mpz

from encbilat.crypto.group import Group
from encbilat.errors import ConfigError, OverflowRiskError

__all__ = ["QR_MAX_STEP", "Encoder", "nearest_qr", "signed_decode"]

#: Largest distance the QR search may move a rounded value; the overflow check budgets
#: this much slack. Runs of consecutive non-residues are far shorter in practice
#: (tens at 4096 bit); a longer run raises instead of silently drifting.
QR_MAX_STEP = 4096


def _is_qr_signed(a: int, p: Any) -> bool:
    if a > 0:
        return gmpy2.jacobi(a, p) == 1
    if a < 0:
        return gmpy2.jacobi(-a, p) == -1
    return False


def nearest_qr(a: int, group: Group) -> int:
    """Nearest signed integer to ``a`` whose residue mod p is a QR (deterministic ties).

    Raises:
        OverflowRiskError: ``|a|`` is too large for the plaintext space (≥ q/2 - slack).
    """
    a = int(a)
    if abs(a) >= group.q // 2 - QR_MAX_STEP:
        raise OverflowRiskError(
            f"encode: |round(γx)| has {abs(a).bit_length()} bits, expected below "
            f"{int(group.q.bit_length()) - 2} bits for {group.name}; lower γ or the signal"
        )
    p = group.p
    if _is_qr_signed(a, p):
        return a
    sgn = 1 if a >= 0 else -1
    for d in range(1, QR_MAX_STEP + 1):
        toward, away = a - sgn * d, a + sgn * d
        if a != 0 and _is_qr_signed(toward, p):
            return toward
        if _is_qr_signed(away, p):
            return away
        if a == 0 and _is_qr_signed(-d, p):
            return -d
    raise OverflowRiskError(  # pragma: no cover - astronomically unlikely
        f"encode: no quadratic residue within ±{QR_MAX_STEP} of {a}"
    )


def signed_decode(m: Any, group: Group) -> int:
    """Signed representative of a plaintext: ``m`` if ``m ≤ q`` else ``m − p``."""
    m = mpz(m)
    return int(m) if m <= group.q else int(m - group.p)


class Encoder:
    """Scale-and-round encoder for one scaling factor γ (γ_c for Φ, γ_p for signals).

    Args:
        group: the group whose QR subgroup is the plaintext space.
        gamma: scaling factor γ > 0 (e.g. 1e16, the seed's value).
    """

    __slots__ = ("gamma", "group")

    def __init__(self, group: Group, gamma: float) -> None:
        g = float(gamma)
        if not math.isfinite(g) or g <= 0:
            raise ConfigError(f"gamma: expected a finite value > 0, got {gamma!r}")
        self.group = group
        self.gamma = g

    def quantize(self, x: float) -> int:
        """Signed integer ``a'`` (nearest QR to round(γx)) — what :meth:`encode` reduces mod p."""
        xf = float(x)
        if not math.isfinite(xf):
            raise ConfigError(f"encode: expected a finite number, got {x!r}")
        return nearest_qr(round(xf * self.gamma), self.group)

    def encode(self, x: float) -> Any:
        """Plaintext ``mpz`` in ``[1, p)`` (a QR) for the real ``x``."""
        return mpz(self.quantize(x)) % self.group.p

    def encode_int(self, a: int) -> Any:
        """Plaintext for an already-scaled integer (nearest QR to ``a``)."""
        return mpz(nearest_qr(a, self.group)) % self.group.p

    def decode(self, m: Any) -> int:
        """Signed integer for the plaintext ``m``."""
        return signed_decode(m, self.group)

    def decode_real(self, m: Any, scale: float | None = None) -> float:
        """``decode(m) / scale`` as float; ``scale`` defaults to γ (γ_c·γ_p for a product)."""
        return int_to_real(self.decode(m), self.gamma if scale is None else scale)


def int_to_real(value: int, scale: float) -> float:
    """``value / scale`` rounded once, also for integers beyond the float range."""
    if abs(value) < (1 << 1000):
        return value / scale
    return float(Fraction(value) / Fraction(scale))
