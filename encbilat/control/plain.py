"""The plaintext implementation of :class:`~encbilat.control.interface.JointController`.

``ψ_k = Φ ξ_k`` evaluated in float64 (pure Python over Φ's non-zero entries, which is
faster than numpy for an 7×11 matrix). The quantization error δ is ``nan`` (no shadow).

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

__all__ = ["PlainJointController", "check_phi", "check_role"]

_perf = time.perf_counter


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
        self._rows = tuple(
            tuple((j, float(self.phi[r, j])) for j in range(N_XI) if self.phi[r, j] != 0.0)
            for r in range(N_PSI)
        )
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

    def xi(self, theta_own: float, omega: float, f_hat: float) -> list[float]:
        """ξ_k for the given plant signals and the latest peer message."""
        x = self._x
        return [
            x[0], x[1], x[2], x[3], x[4],
            self._theta_peer, theta_own, omega, self._tau_peer, self._tau_own, f_hat,
        ]  # fmt: skip

    def step(self, theta_own: float, omega: float, f_hat: float) -> JointOutput:
        """ψ_k = Φ ξ_k; keeps x_{k+1} and τ̂_e,own,k; returns the joint output."""
        t0 = _perf()
        if not self._have_peer:
            raise ConfigError(
                f"{self.role} controller: step() before incoming(); "
                "fix: call incoming(peer_msg) every step (see the interface docstring)"
            )
        xi = self.xi(theta_own, omega, f_hat)
        psi = [sum([c * xi[j] for j, c in row]) for row in self._rows]
        self._x = psi[:5]
        self._tau_own = psi[6]
        dt = _perf() - t0
        return JointOutput(psi[4], psi[5], psi[6], math.nan, dt)
