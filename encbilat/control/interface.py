"""The controller interface shared by the plaintext and the encrypted implementation.

A :class:`JointController` is one joint (yaw or pitch) on one side (leader or
follower). Per control step k the side does, in this order::

    msg = ctrl.outgoing(theta_k)          # θ_own,k and τ̂_e,own,k−1 for the peer
    ... send msg, receive the peer's message for step k ...
    ctrl.incoming(peer_msg)               # validate / pre-decrypt (off the critical path)
    out = ctrl.step(theta_k, omega_k, f_hat_k)   # ψ_k = Φ ξ_k, state advances
    arm current <- out.current            # i_{k+1} = ψ₅

so the input vector is (DESIGN §2, with own/peer swapped for the follower)

.. math::

    \\xi_k = [e_k, \\dot e_k, q_k, z_k, i_k,\\;
             \\theta_{peer,k}, \\theta_{own,k}, \\omega_k,
             \\hat\\tau^e_{peer,k-1}, \\hat\\tau^e_{own,k-1}, \\hat f(\\theta_k, \\omega_k)]

Switching plaintext ↔ encrypted is a configuration value; callers only see this
interface. In encrypted mode the message fields are :class:`~encbilat.crypto.Ciphertext`
objects under the *receiver's* public key; in plaintext mode they are floats.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, runtime_checkable

from encbilat.types import Role

__all__ = [
    "N_PSI",
    "N_XI",
    "PSI_CURRENT",
    "PSI_TAU_D",
    "PSI_TAU_E",
    "XI_F",
    "XI_OMEGA",
    "XI_TAU_OWN",
    "XI_TAU_PEER",
    "XI_THETA_OWN",
    "XI_THETA_PEER",
    "JointController",
    "JointOutput",
    "KeyedController",
    "PeerMessage",
    "PooledController",
    "ResumableController",
    "Role",
]


N_XI = 11
N_PSI = 7
# ξ indices: x = [e, ė, q, z, i] occupy 0..4, then v.
XI_THETA_PEER = 5
XI_THETA_OWN = 6
XI_OMEGA = 7
XI_TAU_PEER = 8
XI_TAU_OWN = 9
XI_F = 10
# ψ indices: x_{k+1} occupies 0..4 (ψ₅ = i_{k+1} is index 4), then u = [τ̂_d, τ̂_e,own].
PSI_CURRENT = 4
PSI_TAU_D = 5
PSI_TAU_E = 6


@dataclass(frozen=True, slots=True)
class PeerMessage:
    """What one side sends its peer for one joint at step k.

    Attributes:
        theta: θ_own,k — float (plaintext mode) or Ciphertext under the receiver's key.
        tau_e: τ̂_e,own,k−1 — float or Ciphertext under the receiver's key.
        epoch: key epoch of the receiver's key the ciphertexts are under (0 in plaintext).
        step: the sender's step k (None if unknown). In encrypted mode it indexes the
            ciphertexts' randomizers (:class:`~encbilat.crypto.cross.CrossKey`), so the
            link must deliver it (the packet header's step field).
    """

    theta: Any
    tau_e: Any
    epoch: int = 0
    step: int | None = field(default=None, repr=False, compare=False)
    #: the ciphertexts were parsed and validated as group elements by the link already
    checked: bool = field(default=False, repr=False, compare=False)


class JointOutput(NamedTuple):
    """Result of one controller step for one joint (a named tuple: one is made per joint
    and period, and a frozen dataclass costs three times as much to build).

    Attributes:
        current: i_{k+1} = ψ₅ in A, *before* plant-side saturation.
        tau_d: τ̂_d,k (DOB disturbance estimate) in Nm.
        tau_e: τ̂_e,own,k (RFOB reaction-torque estimate) in Nm; sent to the peer at k+1.
        delta: quantization error δ_k = i_k − ĩ_k against the shadow plaintext
            controller fed the same ξ (A); ``nan`` when no shadow runs.
        compute_s: wall time of the step (encrypt ξ, products, decrypt) in seconds.
    """

    current: float
    tau_d: float
    tau_e: float
    delta: float
    compute_s: float


@runtime_checkable
class JointController(Protocol):
    """One joint of one side; see the module docstring for the call order."""

    role: Role

    def outgoing(self, theta_own: float, step: int | None = None) -> PeerMessage:
        """The message for the peer at step k: θ_own,k and the latest τ̂_e,own."""
        ...

    def incoming(self, msg: PeerMessage) -> None:
        """Accept the peer's message; the next :meth:`step` uses it."""
        ...

    def step(self, theta_own: float, omega: float, f_hat: float) -> JointOutput:
        """Evaluate ψ_k = Φ ξ_k, keep x_{k+1}, return the joint's outputs."""
        ...


@runtime_checkable
class PooledController(JointController, Protocol):
    """A controller with precomputed randomizers, refilled off the critical path
    (:class:`~encbilat.control.encrypted.EncryptedJointController`)."""

    @property
    def pool_misses(self) -> int:
        """Periods that had to compute a randomizer online (the pool ran dry)."""
        ...

    def refill(self, next_step: int | None = None) -> None:
        """Precompute the randomizers of the coming period(s)."""
        ...


@runtime_checkable
class KeyedController(JointController, Protocol):
    """A controller whose Φ and ξ are under a key with an epoch (the encrypted one); a
    plaintext controller has none (its records carry epoch 0)."""

    @property
    def epoch(self) -> int:
        """Epoch of this side's key that Φ and ξ are currently encrypted under."""
        ...


@runtime_checkable
class ResumableController(JointController, Protocol):
    """A controller a node can hold and resume bumplessly (both implementations): its
    decrypted state, the latest peer angle and a restart from given observers."""

    @property
    def state(self) -> tuple[float, ...]:
        """The controller state x_k = [e, ė, q, z, i] (decrypted on the plant side)."""
        ...

    @property
    def peer_theta(self) -> float | None:
        """θ_peer of the latest peer message (None before the first one)."""
        ...

    def restart(self, theta_own: float, observers: tuple[float, float, float] = (0.0, 0.0, 0.0)
                ) -> None:
        """Bumpless restart after a hold: e = θ_peer − θ_own, ė = 0, (q, z, i) given."""
        ...
