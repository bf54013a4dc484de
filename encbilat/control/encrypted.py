"""Encrypted implementation of :class:`~encbilat.control.interface.JointController`.

One joint of one side, split by trust exactly as the seed's Fig. 6(b):

- the **plant side** (trusted) holds this side's secret key: it encodes and encrypts
  its own entries of ξ_k, pre-decrypts the peer's ciphertexts when they arrive,
  decrypts the products and sums each row (Dec⁺), keeps x_{k+1} for the next step,
  and encrypts θ_own and τ̂_e,own under the *peer's* public key;
- the **controller side** (untrusted) is rebuilt from the serialized public material
  (Enc(Φ̄) and the public key) only, and computes Enc(Φ̄) ⊙ Enc(ξ̄). It never holds a
  reference to a secret.

A shadow plaintext controller fed the same ξ_k gives the seed's quantization error
δ_k = i_k − ĩ_k (plaintext minus encrypted current).

Key rotation is bumpless: :meth:`EncryptedJointController.prepare_rotation` builds the
next key's plant and controller sides (safe to call from a background thread while
steps run), :meth:`switch_own_key` swaps them at the agreed step. A peer value that
arrives under the previous epoch during the grace window is decrypted with the old
key and re-encrypted under the new one *as the same integer plaintext*, so the
decoded controller output does not change at all; after :meth:`retire_old_key` such
values are refused.

Example:
    >>> import numpy as np
    >>> from encbilat.crypto import KeyPair, get_group
    >>> from encbilat.control import SEED_YAW, controller_matrix
    >>> group = get_group("safe-128")
    >>> own, peer = KeyPair.generate(group), KeyPair.generate(group)
    >>> phi = controller_matrix(SEED_YAW, 0.02)
    >>> ctrl = EncryptedJointController(phi, "leader", own_keypair=own,
    ...     peer_public_key=peer.public, xi_bound=np.full(11, 100.0))
    >>> out = ctrl.step(0.0, 0.0, 0.0)
    >>> abs(out.current) < 1e-9
    True
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from encbilat.control.interface import (
    N_XI,
    PSI_CURRENT,
    PSI_TAU_D,
    PSI_TAU_E,
    XI_F,
    XI_OMEGA,
    XI_TAU_OWN,
    XI_TAU_PEER,
    XI_THETA_OWN,
    XI_THETA_PEER,
    JointOutput,
    PeerMessage,
    Role,
)
from encbilat.errors import ConfigError, KeyEpochError

__all__ = ["EncryptedJointController"]

_FOREIGN = (XI_THETA_PEER, XI_TAU_PEER)


@dataclass(slots=True)
class _KeyedSides:
    """The plant side (secret) and the controller side (public) for one key epoch."""

    plant: Any  # encbilat.crypto.PlantSide
    controller: Any  # encbilat.crypto.ControllerSide

    @property
    def epoch(self) -> int:
        return int(self.plant.epoch)


def _build_sides(keypair: Any, phi: np.ndarray, gamma_c: float, gamma_p: float,
                 xi_bound: np.ndarray) -> _KeyedSides:
    from encbilat.crypto import ControllerSide, EncryptedMatrix, PlantSide

    # θ_peer and τ̂_e,peer always come from the peer: no randomizers pooled for them
    plant = PlantSide(keypair, phi, gamma_c=gamma_c, gamma_p=gamma_p, xi_bound=xi_bound,
                      foreign_columns=_FOREIGN)
    # The controller side only ever sees bytes a remote party could have received.
    public_bytes = plant.encrypted_matrix().to_bytes()
    controller = ControllerSide(EncryptedMatrix.from_bytes(public_bytes))
    return _KeyedSides(plant=plant, controller=controller)


class EncryptedJointController:
    """One joint of one side running the encrypted controller ψ_k = Φ ξ_k.

    Parameters
    ----------
    phi : ndarray, shape (7, 11)
        The controller matrix Φ (:func:`encbilat.control.controller_matrix`).
    role : {"leader", "follower"}
        Which side this is; only used for labelling (the input order is the same).
    own_keypair : KeyPair
        This side's key; Φ and ξ are encrypted under it.
    peer_public_key : PublicKey
        The peer's key; :meth:`outgoing` encrypts θ_own and τ̂_e,own under it.
    gamma_c, gamma_p : float
        Scaling of parameters and signals (seed: 1e16 each).
    xi_bound : ndarray, shape (11,)
        Bounds on |ξ_j| used by the overflow check (refused at construction with
        :class:`~encbilat.errors.OverflowRiskError`) and the run-time decode bound.
    shadow : bool
        Also evaluate Φ ξ in plaintext to report δ_k.
    """

    def __init__(
        self,
        phi: np.ndarray,
        role: Role,
        *,
        own_keypair: Any,
        peer_public_key: Any,
        gamma_c: float = 1e16,
        gamma_p: float = 1e16,
        xi_bound: np.ndarray,
        shadow: bool = True,
    ) -> None:
        from encbilat.crypto import Encryptor

        phi = np.asarray(phi, dtype=float)
        if phi.shape != (7, N_XI):
            raise ConfigError(f"phi must have shape (7, 11); got {phi.shape}")
        if role not in ("leader", "follower"):
            raise ConfigError(f"role must be 'leader' or 'follower'; got {role!r}")
        self.role: Role = role
        self._phi = phi
        self._gamma_c = float(gamma_c)
        self._gamma_p = float(gamma_p)
        self._xi_bound = np.asarray(xi_bound, dtype=float)
        self._shadow = bool(shadow)
        self._sides = _build_sides(own_keypair, phi, self._gamma_c, self._gamma_p,
                                   self._xi_bound)
        self._old: _KeyedSides | None = None
        self._next: _KeyedSides | None = None
        self._lock = threading.Lock()
        self._to_peer = Encryptor(peer_public_key, self._gamma_p)
        self._peer_epoch = int(peer_public_key.epoch)
        # Plaintext state as the plant side knows it (decrypted at the previous step).
        self._x = np.zeros(5)
        self._tau_e_own = 0.0
        # Latest peer inputs: prepared ForeignInput objects under the current key,
        # and their plaintext values (the plant side may decrypt them; used by the shadow).
        self._foreign: dict[int, Any] = {}
        self._peer_values = np.zeros(2)

    # -- keys -------------------------------------------------------------------------
    @property
    def epoch(self) -> int:
        """Epoch of this side's key that Φ and ξ are currently encrypted under."""
        return self._sides.epoch

    @property
    def public_key(self) -> Any:
        """This side's current public key (what the peer must encrypt under)."""
        return self._sides.plant.public_key

    @property
    def peer_epoch(self) -> int:
        """Epoch of the peer key :meth:`outgoing` encrypts under."""
        return self._peer_epoch

    def prepare_rotation(self, new_keypair: Any) -> None:
        """Build Enc(Φ) and the fast-path tables for ``new_keypair`` (background-safe)."""
        if new_keypair.public.group != self._sides.plant.public_key.group:
            raise ConfigError("a rotated key must stay in the same group (no new primes)")
        if int(new_keypair.epoch) <= self.epoch:
            raise ConfigError(
                f"new key epoch {new_keypair.epoch} must be greater than current {self.epoch}"
            )
        sides = _build_sides(new_keypair, self._phi, self._gamma_c, self._gamma_p,
                             self._xi_bound)
        with self._lock:
            self._next = sides

    @property
    def rotation_ready(self) -> bool:
        """True once :meth:`prepare_rotation` has finished."""
        return self._next is not None

    def switch_own_key(self) -> int:
        """Switch the controller to the prepared key; returns the new epoch.

        The previous key is kept (for the grace window) until :meth:`retire_old_key`.
        """
        with self._lock:
            if self._next is None:
                raise KeyEpochError("no rotated key prepared; call prepare_rotation first")
            self._old, self._sides, self._next = self._sides, self._next, None
        # Move the latest peer inputs to the new key (same integer plaintexts).
        self._foreign = {j: self._reencrypt_from(self._old, fi) for j, fi in
                         self._foreign.items()}
        return self.epoch

    def retire_old_key(self) -> None:
        """Drop the previous secret; later values under its epoch are refused."""
        self._old = None

    def set_peer_key(self, peer_public_key: Any) -> None:
        """Encrypt what we send under the peer's new key from now on."""
        from encbilat.crypto import Encryptor

        self._to_peer = Encryptor(peer_public_key, self._gamma_p)
        self._peer_epoch = int(peer_public_key.epoch)

    def _reencrypt_from(self, old: _KeyedSides | None, foreign: Any) -> Any:
        if old is None:
            raise KeyEpochError("peer value under a retired key epoch")
        m = old.plant.decrypt_foreign(foreign)
        return self._sides.plant.prepare_own_int(m)

    # -- interface --------------------------------------------------------------------
    def outgoing(self, theta_own: float) -> PeerMessage:
        """θ_own,k and τ̂_e,own,k−1, each encrypted under the peer's public key."""
        enc = self._to_peer
        return PeerMessage(theta=enc.encrypt(theta_own), tau_e=enc.encrypt(self._tau_e_own),
                           epoch=self._peer_epoch)

    def incoming(self, msg: PeerMessage) -> None:
        """Validate and pre-decrypt the peer's ciphertexts (done when the packet arrives)."""
        epoch = int(msg.epoch)
        current = self._sides
        if epoch == current.epoch:
            # both unmasked in one GIL-free call; the column masks are ready for step()
            plant = current.plant
            fis = plant.prepare_foreign_many((msg.theta, msg.tau_e), _FOREIGN)
            prepared = dict(zip(_FOREIGN, fis))
            values = [plant.decrypt_foreign_real(fi) for fi in fis]
        else:
            # Under the previous key (in flight during the grace window) or under the
            # announced next key (the peer switched before we did): decrypt with that
            # key and re-encrypt the same integer under the current one.
            other = next((sides for sides in (self._old, self._next)
                          if sides is not None and sides.epoch == epoch), None)
            if other is None:
                accepted = [current.epoch] + [s_.epoch for s_ in (self._old, self._next)
                                              if s_ is not None]
                raise KeyEpochError(
                    f"peer message under key epoch {epoch}; this side accepts {accepted}")
            prepared, values = {}, []
            for j, ct in ((XI_THETA_PEER, msg.theta), (XI_TAU_PEER, msg.tau_e)):
                fi = other.plant.prepare_foreign(ct)
                prepared[j] = self._reencrypt_from(other, fi)
                values.append(other.plant.decrypt_foreign_real(fi))
        self._foreign = prepared
        self._peer_values[:] = values

    def step(self, theta_own: float, omega: float, f_hat: float) -> JointOutput:
        """Encrypt ξ_k, run the encrypted product, decrypt ψ_k; returns the outputs."""
        t0 = time.perf_counter()
        sides = self._sides
        xi = np.empty(N_XI)
        xi[:5] = self._x
        xi[XI_THETA_PEER] = self._peer_values[0]
        xi[XI_THETA_OWN] = theta_own
        xi[XI_OMEGA] = omega
        xi[XI_TAU_PEER] = self._peer_values[1]
        xi[XI_TAU_OWN] = self._tau_e_own
        xi[XI_F] = f_hat
        if not self._foreign:
            # Before the peer's first message: its inputs are zero, encrypted by us.
            foreign = {}
        else:
            foreign = self._foreign
        enc_xi = sides.plant.encrypt_inputs(xi, foreign)
        products = sides.controller.multiply(enc_xi)
        psi = sides.plant.decrypt_sum(products)
        compute_s = time.perf_counter() - t0
        delta = float("nan")
        if self._shadow:
            delta = float(self._phi[PSI_CURRENT] @ xi - psi[PSI_CURRENT])
        self._x = psi[:5].copy()
        self._tau_e_own = float(psi[PSI_TAU_E])
        return JointOutput(current=float(psi[PSI_CURRENT]), tau_d=float(psi[PSI_TAU_D]),
                           tau_e=float(psi[PSI_TAU_E]), delta=delta, compute_s=compute_s)

    @property
    def state(self) -> tuple[float, ...]:
        """x_k = [e, ė, q, z, i] as the plant side knows it (decrypted at the last step)."""
        return tuple(float(v) for v in self._x)

    @property
    def tau_e_own(self) -> float:
        """τ̂_e,own of the last step (what :meth:`outgoing` sends next)."""
        return self._tau_e_own

    @property
    def peer_theta(self) -> float | None:
        """θ_peer as the plant side decrypted it on arrival (None before the first one)."""
        return float(self._peer_values[0]) if self._foreign else None

    def restart(self, theta_own: float, observers: tuple[float, float, float] = (0.0, 0.0, 0.0)
                ) -> None:
        """Bumpless restart after a hold: e = θ_peer − θ_own, ė = 0, (q, z, i) given.

        Needs a peer message (:meth:`incoming`) first; the state is plant-side data.
        """
        if not self._foreign:
            raise KeyEpochError("restart() needs the peer's message first (call incoming())")
        q, z, i = (float(v) for v in observers)
        self._x = np.array([self._peer_values[0] - float(theta_own), 0.0, q, z, i])

    def refill(self) -> None:
        """Refill randomizer pools between periods (off the critical path)."""
        self._sides.plant.refill()
        self._to_peer.refill()

    def __repr__(self) -> str:
        return (f"EncryptedJointController(role={self.role!r}, epoch={self.epoch}, "
                f"peer_epoch={self._peer_epoch})")
