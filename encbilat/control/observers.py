"""Disturbance observer (DOB), reaction-force observer (RFOB) and the pseudo-derivative.

Continuous forms (seed §III-A/B, DESIGN §2), per joint:

.. math::

    \\dot q = -g_d q + \\bar K g_d i + \\bar J g_d^2 \\omega, \\qquad
    \\hat\\tau_d = q - \\bar J g_d \\omega

    \\dot z = -g_r z + \\bar K g_r i + \\bar J g_r^2 \\omega - g_r f(\\theta, \\omega), \\qquad
    \\hat\\tau_e = z - \\bar J g_r \\omega

Both are discretized with the bilinear (Tustin) transform at the period T, with the
same realization as ``scipy.signal.cont2discrete(..., method="bilinear")``
(:func:`tustin` reproduces it with numpy only, so importing this module stays light).

The pseudo-derivative is the Tustin discretization of :math:`g_p s / (s + g_p)`:

.. math::

    \\omega_k = a\\,\\omega_{k-1} + b\\,(\\theta_k - \\theta_{k-1}),\\quad
    a = \\frac{2 - g_p T}{2 + g_p T},\\quad b = \\frac{2 g_p}{2 + g_p T}

Example:
    >>> from encbilat.control.observers import PseudoDerivative
    >>> pd = PseudoDerivative(g_p=200.0, T=0.001)
    >>> pd.step(0.0)
    0.0
    >>> round(pd.step(0.001), 4)   # a 1 mrad step after 1 ms
    0.1818
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from encbilat.control.params import ControllerParams, check_period
from encbilat.errors import ConfigError

__all__ = [
    "DiscreteSS",
    "PseudoDerivative",
    "dob_continuous",
    "dob_discrete",
    "pseudo_derivative_coefficients",
    "rfob_continuous",
    "rfob_discrete",
    "tustin",
]

Array = npt.NDArray[np.float64]


class DiscreteSS(NamedTuple):
    """A state-space realization ``x' = A x + B u, y = C x + D u`` (2-D arrays)."""

    A: Array
    B: Array
    C: Array
    D: Array


def tustin(A: Array, B: Array, C: Array, D: Array, T: float) -> DiscreteSS:
    """Bilinear (Tustin) discretization, identical to scipy's ``gbt`` with alpha = 1/2.

    Args:
        A, B, C, D: continuous realization (2-D arrays).
        T: sampling period in s.

    Returns:
        The discrete realization ``(Ad, Bd, Cd, Dd)``.
    """
    T = check_period(T)
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.atleast_2d(np.asarray(B, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    D = np.atleast_2d(np.asarray(D, dtype=float))
    eye = np.eye(A.shape[0])
    ima = eye - 0.5 * T * A
    Ad = np.linalg.solve(ima, eye + 0.5 * T * A)
    Bd = np.linalg.solve(ima, T * B)
    Cd = np.linalg.solve(ima.T, C.T).T
    Dd = D + 0.5 * (C @ Bd)
    f64 = np.float64  # solve() is typed floating[Any]; the arrays are float64
    return DiscreteSS(Ad.astype(f64, copy=False), Bd.astype(f64, copy=False),
                      Cd.astype(f64, copy=False), Dd.astype(f64, copy=False))


def dob_continuous(params: ControllerParams) -> DiscreteSS:
    """Continuous DOB: state q, inputs [i, ω], output τ̂_d."""
    g, J, K = params.g_d, params.J_nom, params.K_nom
    return DiscreteSS(
        np.array([[-g]]),
        np.array([[K * g, J * g * g]]),
        np.array([[1.0]]),
        np.array([[0.0, -J * g]]),
    )


def rfob_continuous(params: ControllerParams) -> DiscreteSS:
    """Continuous RFOB: state z, inputs [i, ω, f], output τ̂_e."""
    g, J, K = params.g_r, params.J_nom, params.K_nom
    return DiscreteSS(
        np.array([[-g]]),
        np.array([[K * g, J * g * g, -g]]),
        np.array([[1.0]]),
        np.array([[0.0, -J * g, 0.0]]),
    )


def dob_discrete(params: ControllerParams, T: float) -> DiscreteSS:
    """Tustin DOB at period T.

    ``q' = A_d q + B_d1 i + B_d2 ω``, ``τ̂_d = C_d q + D_d1 i + D_d2 ω``.
    """
    return tustin(*dob_continuous(params), T)


def rfob_discrete(params: ControllerParams, T: float) -> DiscreteSS:
    """Tustin RFOB at period T: inputs [i, ω, f], output τ̂_e (seed eq. for z_{k+1}, τ̂_e,k)."""
    return tustin(*rfob_continuous(params), T)


def pseudo_derivative_coefficients(g_p: float, T: float) -> tuple[float, float]:
    """``(a, b)`` of the Tustin pseudo-derivative.

    a = (2 − g_p T)/(2 + g_p T), b = 2 g_p/(2 + g_p T).
    """
    T = check_period(T)
    gp = float(g_p)
    if not gp > 0.0:

        raise ConfigError(f"g_p: expected a positive cut-off in rad/s, got {g_p!r}")
    return (2.0 - gp * T) / (2.0 + gp * T), 2.0 * gp / (2.0 + gp * T)


class PseudoDerivative:
    """ω from encoder angles: Tustin discretization of ``g_p s / (s + g_p)``.

    The first sample initializes the filter (ω = 0), so starting at any angle gives no
    spurious velocity spike.

    Args:
        g_p: cut-off in rad/s.
        T: sampling period in s.
    """

    __slots__ = ("_a", "_b", "_omega", "_prev")

    def __init__(self, g_p: float, T: float) -> None:
        self._a, self._b = pseudo_derivative_coefficients(g_p, T)
        self._prev: float | None = None
        self._omega = 0.0

    @property
    def omega(self) -> float:
        """The latest velocity estimate in rad/s."""
        return self._omega

    def reset(self, theta: float | None = None, omega: float = 0.0) -> None:
        """Forget the history (optionally seed the previous angle and velocity)."""
        self._prev = theta
        self._omega = omega

    def step(self, theta: float) -> float:
        """Feed θ_k (rad), return ω_k (rad/s)."""
        prev = self._prev
        self._prev = theta
        if prev is None:
            self._omega = 0.0
            return 0.0
        w = self._a * self._omega + self._b * (theta - prev)
        self._omega = w
        return w
