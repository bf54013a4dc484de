"""Overflow safety of the encrypted product Φ̄ ⊙ ξ̄ (DESIGN §4).

Each product ``Φ̄_ij ξ̄_j`` is decrypted and decoded *individually* (the row sum is
done afterwards with exact Python integers), so the condition is per product:

.. math::

    |\\bar\\Phi_{ij}| \\cdot B_j < q/2, \\qquad
    B_j = \\lceil \\gamma_p\\, \\mathrm{bound}_j \\rceil + 1 + \\mathrm{QR\\_MAX\\_STEP},

where ``Φ̄_ij`` is the exact encoded parameter (nearest QR to round(γ_c Φ_ij)) and
``B_j`` bounds any encoded signal with ``|ξ_j| ≤ bound_j`` (rounding + QR search).
``margin_bits = log2(q/2) − log2(max_ij |Φ̄_ij| B_j)``; the configuration fits iff the
margin is positive. At run time, :class:`~encbilat.crypto.PlantSide` checks every
decoded product against ``|Φ̄_ij| B_j`` and raises :class:`DecodeBoundError` otherwise.

Example:
    >>> import numpy as np
    >>> from encbilat.crypto.group import generate_group
    >>> grp = generate_group(128)
    >>> rep = check_overflow(np.ones((7, 11)), 1e16, 1e16, np.full(11, 10.0), grp)
    >>> rep.fits, rep.margin_bits > 10
    (True, True)
    >>> check_overflow(np.ones((7, 11)), 1e16, 1e16, np.full(11, 1e9), grp).fits
    False
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from encbilat.crypto.encoding import QR_MAX_STEP, Encoder
from encbilat.crypto.group import Group
from encbilat.errors import ConfigError, OverflowRiskError

__all__ = ["OverflowReport", "check_overflow", "product_bounds", "signal_bound_int"]


@dataclass(frozen=True, slots=True)
class OverflowReport:
    """Result of :func:`check_overflow`.

    Attributes:
        fits: every product stays below q/2.
        margin_bits: ``log2(q/2) − log2(worst product bound)`` (negative = overflow).
        worst_entry: (i, j) of the product with the smallest margin.
        message: human-readable summary naming the entry and the margin.
    """

    fits: bool
    margin_bits: float
    worst_entry: tuple[int, int]
    message: str

    def raise_if_unsafe(self) -> None:
        """Raise :class:`OverflowRiskError` with :attr:`message` unless :attr:`fits`."""
        if not self.fits:
            raise OverflowRiskError(self.message)


def signal_bound_int(gamma_p: float, bound: float) -> int:
    """Largest |ξ̄_j| an encoded signal with ``|ξ_j| ≤ bound`` can have."""
    return math.ceil(gamma_p * bound) + 1 + QR_MAX_STEP


def _check_inputs(phi: Any, xi_bound: Any) -> tuple[npt.NDArray[np.float64],
                                                      npt.NDArray[np.float64]]:
    phi_a = np.asarray(phi, dtype=np.float64)
    if phi_a.ndim != 2:
        raise ConfigError(f"phi: expected a 2-D matrix, got shape {phi_a.shape}")
    b = np.asarray(xi_bound, dtype=np.float64)
    if b.shape != (phi_a.shape[1],):
        raise ConfigError(
            f"xi_bound: expected shape ({phi_a.shape[1]},) (one bound per ξ entry), "
            f"got {b.shape}"
        )
    if not (np.all(np.isfinite(phi_a)) and np.all(np.isfinite(b)) and np.all(b >= 0)):
        raise ConfigError("phi / xi_bound: expected finite values and bounds >= 0")
    return phi_a, b


def product_bounds(phi_bar: dict[tuple[int, int], int], gamma_p: float,
                   xi_bound: npt.NDArray[np.float64]) -> dict[tuple[int, int], int]:
    """Exact integer bound ``|Φ̄_ij| B_j`` of every encoded product."""
    sig = [signal_bound_int(gamma_p, float(v)) for v in xi_bound]
    return {(i, j): abs(a) * sig[j] for (i, j), a in phi_bar.items()}


def check_overflow(phi: Any, gamma_c: float, gamma_p: float, xi_bound: Any,
                   group: Group) -> OverflowReport:
    """Say whether every encrypted product fits below q/2, and by how many bits.

    Args:
        phi: controller matrix Φ (structural zeros are skipped, never encrypted).
        gamma_c: scaling of Φ.
        gamma_p: scaling of the signals ξ.
        xi_bound: declared bound on ``|ξ_j|`` for each column.
        group: the group (its ``q`` sets the limit).

    Returns:
        An :class:`OverflowReport`; call ``.raise_if_unsafe()`` to refuse.
    """
    phi_a, b = _check_inputs(phi, xi_bound)
    enc_c = Encoder(group, gamma_c)
    Encoder(group, gamma_p)  # validates gamma_p
    limit = int(group.q // 2)
    phi_bar: dict[tuple[int, int], int] = {}
    for i, j in zip(*np.nonzero(phi_a)):
        a = round(float(phi_a[i, j]) * enc_c.gamma)
        if abs(a) >= limit - QR_MAX_STEP:
            msg = (f"overflow: γ_c·Φ[{i},{j}] alone has {abs(a).bit_length()} bits, "
                   f"above q/2 ({int(limit).bit_length()} bits) of {group.name}; "
                   "lower γ_c or use a larger group")
            return OverflowReport(False, math.log2(limit) - math.log2(abs(a)),
                                  (int(i), int(j)), msg)
        phi_bar[(int(i), int(j))] = enc_c.quantize(float(phi_a[i, j]))
    if not phi_bar:
        return OverflowReport(True, math.inf, (0, 0), "Φ is all zeros: nothing to overflow")
    bounds = product_bounds(phi_bar, gamma_p, b)
    worst = max(bounds, key=lambda k: bounds[k])
    margin = math.log2(limit) - math.log2(bounds[worst])
    i, j = worst
    fits = bounds[worst] < limit
    detail = (f"worst product Φ[{i},{j}]·ξ[{j}] (|Φ|={abs(phi_a[i, j]):.3g}, "
              f"|ξ| ≤ {b[j]:.3g}, γ_c={gamma_c:.3g}, γ_p={gamma_p:.3g}) needs "
              f"{math.log2(bounds[worst]):.1f} bits; q/2 of {group.name} has "
              f"{math.log2(limit):.1f}: margin {margin:+.1f} bits")
    if fits:
        msg = f"fits: {detail}"
    else:
        msg = (f"overflow risk: {detail}. Fix: lower γ_c·γ_p by ≥ 2^{-margin:.1f}, "
               "tighten the signal bound, or use a larger group")
    return OverflowReport(fits, margin, (int(i), int(j)), msg)
