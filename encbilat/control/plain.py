"""The plaintext implementation of :class:`~encbilat.control.interface.JointController`.

``ψ_k = Φ ξ_k`` evaluated in float64 by a function compiled for the controller's Φ
(:func:`compile_phi`: one expression per row over Φ's non-zero entries, four times faster
than a loop over them and an order faster than numpy on a 7×11 matrix). The quantization
error δ is ``nan`` (no shadow).

Example:
    >>> from encbilat.control import SEED_YAW, PlainJointController, controller_matrix
    >>> from encbilat.control.interface import PeerMessage
    >>> ctrl = PlainJointController(controller_matrix(SEED_YAW, 0.02), "leader")
    >>> ctrl.outgoing(0.0)
    PeerMessage(theta=0.0, tau_e=0.0, epoch=0)
    >>> ctrl.incoming(PeerMessage(theta=0.01, tau_e=0.0))
    >>> out = ctrl.step(0.0, 0.0, 0.0)
    >>> out.current > 0    # the follower is ahead: the leader is pulled forward
    True
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from encbilat.control.interface import (
    N_PSI,
    N_XI,
    JointOutput,
    PeerMessage,
    Role,
)
from encbilat.errors import ConfigError

__all__ = ["PlainJointController", "check_phi", "check_role", "compile_phi"]

_perf = time.perf_counter
# the names compile_phi gives ξ's entries: x_k = [e, ė, q, z, i], then v
_XI_NAMES = ("x0", "x1", "x2", "x3", "x4", "theta_peer", "theta_own", "omega", "tau_peer",
             "tau_own", "f_hat")
PsiFunction = Callable[[Sequence[float], float, float, float, float, float, float], list[float]]


def check_phi(phi: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Validate Φ: a finite real array of shape (7, 11); returns a float64 copy."""
    arr = np.array(phi, dtype=float)
    if arr.shape != (N_PSI, N_XI):
        raise ConfigError(
            f"phi: expected shape ({N_PSI}, {N_XI}), got {arr.shape}; "
            "fix: build it with encbilat.control.controller_matrix(params, T)"
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError("phi: contains nan or inf; fix: check the parameters and T")
    return arr


def compile_phi(phi: npt.ArrayLike) -> PsiFunction:
    """ψ = Φ ξ as a Python function of (x_k, θ_peer, θ_own, ω, τ̂_e,peer, τ̂_e,own, f̂).

    Each row of Φ becomes one sum over its non-zero entries, with the coefficients written
    as literals (``repr`` of a finite float reads back bit for bit), summed left to right:
    the same value as ``sum(c * ξ_j)`` over those entries. The source is built only from
    the validated, finite Φ and fixed names, so nothing outside reaches ``exec``; the
    trick is the one :mod:`dataclasses` and :func:`collections.namedtuple` use, and here
    it removes the per-entry loop from a function that runs every period on every joint.

    Example:
        >>> import numpy as np
        >>> phi = np.zeros((7, 11)); phi[4, 6] = -2.0; phi[6, 10] = 1.0
        >>> compile_phi(phi)([0.0] * 5, 0.0, 0.5, 0.0, 0.0, 0.0, 3.0)
        [0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 3.0]
    """
    arr = check_phi(phi)
    rows = []
    for r in range(N_PSI):
        terms = [f"{float(arr[r, j])!r} * {_XI_NAMES[j]}" for j in range(N_XI)
                 if arr[r, j] != 0.0]  # fmt: skip
        rows.append(" + ".join(terms) if terms else "0.0")
    src = (f"def psi(x, {', '.join(_XI_NAMES[5:])}):\n"
           f"    {', '.join(_XI_NAMES[:5])} = x\n"
           f"    return [{', '.join(rows)}]\n")  # fmt: skip
    namespace: dict[str, object] = {}
    exec(compile(src, "<compile_phi>", "exec"), namespace)  # noqa: S102 - see the docstring
    fn: PsiFunction = namespace["psi"]  # type: ignore[assignment]
    return fn


def check_role(role: str) -> Role:
    """Validate a side name ("leader" or "follower")."""
    if role not in ("leader", "follower"):
        raise ConfigError(f"role: expected 'leader' or 'follower', got {role!r}")
    return role  # type: ignore[return-value]


class PlainJointController:
    """One joint of one side, plaintext.

    Args:
        phi: Φ (7×11), e.g. from :func:`~encbilat.control.controller_matrix`.
        role: "leader" or "follower" (the same Φ serves both; ξ is [peer, own]).
        x0: initial state [e, ė, q, z, i] (default zeros).
    """

    def __init__(self, phi: npt.ArrayLike, role: Role, x0: npt.ArrayLike | None = None) -> None:
        self.phi = check_phi(phi)
        self.role: Role = check_role(role)
        self.phi.setflags(write=False)  # ψ is compiled from it once
        self._psi = compile_phi(self.phi)
        if x0 is None:
            self._x = [0.0] * 5
        else:
            x = np.asarray(x0, dtype=float).ravel()
            if x.shape != (5,) or not np.all(np.isfinite(x)):
                raise ConfigError(f"x0: expected 5 finite values [e, ė, q, z, i], got {x0!r}")
            self._x = [float(v) for v in x]
        self._tau_own = 0.0  # τ̂_e,own,k−1
        self._theta_peer = math.nan
        self._tau_peer = 0.0
        self._have_peer = False

    @property
    def state(self) -> tuple[float, ...]:
        """The current controller state x_k = [e, ė, q, z, i]."""
        return tuple(self._x)

    def restart(self, theta_own: float, observers: tuple[float, float, float] = (0.0, 0.0, 0.0)
                ) -> None:
        """Bumpless restart after a hold: e = θ_peer − θ_own, ė = 0, (q, z, i) given.

        Needs a peer message (:meth:`incoming`) first. Without it the whole gap between
        the arms would look like a one-step jump of the error to the pseudo-derivative.
        """
        if not self._have_peer:
            raise ConfigError("restart() needs the peer's message first (call incoming())")
        q, z, i = (float(v) for v in observers)
        self._x = [self._theta_peer - float(theta_own), 0.0, q, z, i]

    @property
    def tau_e_own(self) -> float:
        """τ̂_e,own of the last step (what :meth:`outgoing` sends next)."""
        return self._tau_own

    @property
    def peer_theta(self) -> float | None:
        """θ_peer of the latest peer message (None before the first one)."""
        return self._theta_peer if self._have_peer else None

    def outgoing(self, theta_own: float, step: int | None = None) -> PeerMessage:
        """The message for the peer at step k: θ_own,k and τ̂_e,own,k−1."""
        return PeerMessage(float(theta_own), self._tau_own, 0, step)

    def incoming(self, msg: PeerMessage) -> None:
        """Accept the peer's message for this step."""
        self._theta_peer = float(msg.theta)
        self._tau_peer = float(msg.tau_e)
        self._have_peer = True

    def step(self, theta_own: float, omega: float, f_hat: float) -> JointOutput:
        """ψ_k = Φ ξ_k; keeps x_{k+1} and τ̂_e,own,k; returns the joint output."""
        t0 = _perf()
        if not self._have_peer:
            raise ConfigError(
                f"{self.role} controller: step() before incoming(); "
                "fix: call incoming(peer_msg) every step (see the interface docstring)"
            )
        psi = self._psi(self._x, self._theta_peer, theta_own, omega, self._tau_peer,
                        self._tau_own, f_hat)  # fmt: skip
        self._x = psi[:5]
        self._tau_own = psi[6]
        dt = _perf() - t0
        return JointOutput(psi[4], psi[5], psi[6], math.nan, dt)
