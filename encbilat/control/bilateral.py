"""The four-channel controller matrix Φ (seed §III-D, DESIGN §2 with the D_c typo fixed).

Per joint, with state :math:`x = [e, \\dot e, q, z, i]`, input
:math:`v = [\\theta_{peer}, \\theta_{own}, \\omega, \\hat\\tau^e_{peer}, \\hat\\tau^e_{own}, f]`
and output :math:`u = [\\hat\\tau_d, \\hat\\tau^e_{own}]`:

.. math::

    \\psi_k = \\Phi \\xi_k,\\quad \\xi = [x; v] \\in R^{11},\\quad
    \\psi = [x_{k+1}; u_k] \\in R^7,\\quad
    \\Phi = \\begin{bmatrix} A_c & B_c \\\\ C_c & D_c \\end{bmatrix}

with a = (2 − g_p T)/(2 + g_p T), b = 2 g_p/(2 + g_p T), s = J̄/(2K̄):

- row 1 (e):  e_{k+1} = θ_peer − θ_own
- row 2 (ė):  ė_{k+1} = −b e + a ė + b (θ_peer − θ_own)   (the seed prints A_c21 with an
  extra factor K_d; the position-controller equation it comes from has none)
- row 3 (q):  DOB, A_d q + B_d1 i + B_d2 ω
- row 4 (z):  RFOB, A_r z + B_r1 i + B_r2 ω + B_r3 f
- row 5 (i):  [−s K_d b, s K_d a, C_d/K̄, 0, D_d1/K̄ | s(K_p + K_d b), −s(K_p + K_d b),
  D_d2/K̄, −K_f/2K̄, −K_f/2K̄, 0]
- row 6 (τ̂_d): [0, 0, C_d, 0, D_d1 | 0, 0, D_d2, 0, 0, 0]
- row 7 (τ̂_e): [0, 0, 0, C_r, D_r1 | 0, 0, D_r2, 0, 0, D_r3]  (seed prints D_r3 for the ω entry)

Leader and follower use the same Φ; the follower's ξ has own/peer swapped, which the
ordering [peer, own] already expresses.

Example:
    >>> from encbilat.control import SEED_YAW, controller_matrix
    >>> phi = controller_matrix(SEED_YAW, 0.02)
    >>> phi.shape
    (7, 11)
    >>> float(phi[0, 5]), float(phi[0, 6])
    (1.0, -1.0)
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from encbilat.control.interface import N_PSI, N_XI
from encbilat.control.observers import (
    dob_discrete,
    pseudo_derivative_coefficients,
    rfob_discrete,
)
from encbilat.control.params import ControllerParams, check_period
from encbilat.errors import ConfigError

__all__ = ["controller_matrix", "signal_bounds"]

Array = npt.NDArray[np.float64]


def controller_matrix(params: ControllerParams, T: float) -> Array:
    """Φ ∈ R^{7×11} of one joint at sampling period T (seconds).

    Args:
        params: nominal model and gains (e.g. :data:`~encbilat.control.SEED_YAW`).
        T: sampling period in s.

    Returns:
        A new float64 array of shape (7, 11); rows ψ = [e, ė, q, z, i, τ̂_d, τ̂_e].

    Raises:
        ConfigError: ``params`` is not a ControllerParams or T is not a valid period.
    """
    if not isinstance(params, ControllerParams):
        raise ConfigError(
            f"controller_matrix: expected ControllerParams, got {type(params).__name__}; "
            "fix: pass e.g. encbilat.control.SEED_YAW"
        )
    T = check_period(T)
    a, b = pseudo_derivative_coefficients(params.g_p, T)
    K = params.K_nom
    s = params.J_nom / (2.0 * K)
    dob = dob_discrete(params, T)
    rfob = rfob_discrete(params, T)
    A_d, (B_d1, B_d2) = dob.A[0, 0], dob.B[0]
    C_d, (D_d1, D_d2) = dob.C[0, 0], dob.D[0]
    A_r, (B_r1, B_r2, B_r3) = rfob.A[0, 0], rfob.B[0]
    C_r, (D_r1, D_r2, D_r3) = rfob.C[0, 0], rfob.D[0]
    Kp, Kd, Kf = params.K_p, params.K_d, params.K_f

    phi = np.zeros((N_PSI, N_XI))
    # row 1: e_{k+1} = θ_peer − θ_own
    phi[0, 5], phi[0, 6] = 1.0, -1.0
    # row 2: ė_{k+1} = −b e + a ė + b (θ_peer − θ_own)
    phi[1, 0], phi[1, 1], phi[1, 5], phi[1, 6] = -b, a, b, -b
    # row 3: DOB state
    phi[2, 2], phi[2, 4], phi[2, 7] = A_d, B_d1, B_d2
    # row 4: RFOB state
    phi[3, 3], phi[3, 4], phi[3, 7], phi[3, 10] = A_r, B_r1, B_r2, B_r3
    # row 5: current law i_{k+1}
    phi[4, 0] = -s * Kd * b
    phi[4, 1] = s * Kd * a
    phi[4, 2] = C_d / K
    phi[4, 4] = D_d1 / K
    phi[4, 5] = s * (Kp + Kd * b)
    phi[4, 6] = -s * (Kp + Kd * b)
    phi[4, 7] = D_d2 / K
    phi[4, 8] = -Kf / (2.0 * K)
    phi[4, 9] = -Kf / (2.0 * K)
    # row 6: τ̂_d
    phi[5, 2], phi[5, 4], phi[5, 7] = C_d, D_d1, D_d2
    # row 7: τ̂_e,own (D_c second row fixed: ω entry is D_r2)
    phi[6, 3], phi[6, 4], phi[6, 7], phi[6, 10] = C_r, D_r1, D_r2, D_r3
    return phi


def _l1_scalar(A: float, B: Array, bounds: Array) -> float:
    """ℓ1 bound of a stable scalar system's state from bounded inputs."""
    if abs(A) >= 1.0:
        raise ConfigError(f"signal_bounds: observer pole {A} is not stable (|A| >= 1)")
    return float(np.abs(B) @ bounds) / (1.0 - abs(A))


def signal_bounds(
    params: ControllerParams,
    T: float,
    *,
    theta_range: tuple[float, float] = (-math.pi, math.pi),
    current_max: float = 5.0,
    omega_max: float = 10.0,
    tau_max: float = 5.0,
    f_max: float = 2.0,
    margin: float = 2.0,
) -> Array:
    """Conservative bounds on |ξ_j| for the encryption overflow check (shape (11,)).

    Physical inputs (angles, speeds, torques, f) are bounded by the arm's limits; the
    controller states are bounded by the ℓ1 norms of the (stable, scalar) filters that
    produce them from those inputs. Every bound is multiplied by ``margin``.

    Args:
        params: the joint's controller parameters.
        T: sampling period in s.
        theta_range: (lo, hi) joint range in rad.
        current_max: largest |commanded current| fed back as the state i, in A.
        omega_max: largest joint speed in rad/s (two arms: relative speed ≤ 2 ω_max).
        tau_max: largest |τ̂_e| in Nm.
        f_max: largest |f̂(θ, ω)| in Nm.
        margin: safety factor (≥ 1).

    Returns:
        Bounds for ξ = [e, ė, q, z, i, θ_peer, θ_own, ω, τ̂_e,peer, τ̂_e,own, f].

    Example:
        >>> from encbilat.control import SEED_PITCH, signal_bounds
        >>> signal_bounds(SEED_PITCH, 0.02, theta_range=(0.17, 1.4)).shape
        (11,)
    """
    T = check_period(T)
    lo, hi = float(theta_range[0]), float(theta_range[1])
    vals = {
        "theta_range": hi - lo,
        "current_max": current_max,
        "omega_max": omega_max,
        "tau_max": tau_max,
        "f_max": f_max,
    }
    for name, v in vals.items():
        if not (math.isfinite(float(v)) and float(v) > 0.0):
            raise ConfigError(
                f"signal_bounds: {name} must be positive and finite, got {v!r} "
                "(theta_range as (lo, hi) with lo < hi)"
            )
    if not (math.isfinite(margin) and margin >= 1.0):
        raise ConfigError(f"signal_bounds: margin must be >= 1, got {margin!r}")
    a, b = pseudo_derivative_coefficients(params.g_p, T)
    gain_pd = b / (1.0 - abs(a))  # ℓ1 norm from increments to the pseudo-derivative
    theta_abs = max(abs(lo), abs(hi))
    span = hi - lo
    # One encoder count of quantization per sample on top of the motion.
    count = 2.0 * math.pi / 131072
    omega_b = gain_pd * (omega_max * T + count)
    edot_b = gain_pd * (2.0 * omega_max * T + 2.0 * count)
    dob = dob_discrete(params, T)
    rfob = rfob_discrete(params, T)
    q_b = _l1_scalar(dob.A[0, 0], dob.B[0], np.array([current_max, omega_b]))
    z_b = _l1_scalar(rfob.A[0, 0], rfob.B[0], np.array([current_max, omega_b, f_max]))
    bounds = np.array(
        [
            span,
            edot_b,
            q_b,
            z_b,
            current_max,
            theta_abs,
            theta_abs,
            omega_b,
            tau_max,
            tau_max,
            f_max,
        ]
    )
    return bounds * margin
