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
from collections.abc import Generator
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
from encbilat.crypto import ControllerSide, EncryptedMatrix, Encryptor, PlantSide
from encbilat.crypto.cross import CrossKey
from encbilat.crypto.encoding import int_to_real
from encbilat.crypto.fastexp import key_table_steps
from encbilat.errors import ConfigError, DecodeBoundError, KeyEpochError

__all__ = ["SHARED_COLUMNS", "EncryptedJointController"]

_FOREIGN = (XI_THETA_PEER, XI_TAU_PEER)
#: Own ξ columns that are also sent to the peer (θ_own, τ̂_e,own): they reuse the cross
#: values' randomizers r, whose g^r is computed anyway (multi-recipient ElGamal; see
#: :mod:`encbilat.crypto.plant`), in the order of the cross columns (0 = θ, 1 = τ̂_e).
_SHARED: tuple[int, ...] = (XI_THETA_OWN, XI_TAU_OWN)
SHARED_COLUMNS = _SHARED


@dataclass(slots=True)
class _KeyedSides:
    """The plant side (secret) and the controller side (public) for one key epoch."""

    plant: Any  # encbilat.crypto.PlantSide
    controller: Any  # encbilat.crypto.ControllerSide

    @property
    def epoch(self) -> int:
        return int(self.plant.epoch)


#: Window width of the table for the *peer's* key (4 encryptions per period under it):
#: narrow, so a rotated peer key's table builds in the slack of a few periods.
PEER_TABLE_WIDTH = 8


def _build_sides(keypair: Any, phi: np.ndarray, gamma_c: float, gamma_p: float,
                 xi_bound: np.ndarray, pool_steps: int = 4,
                 shared_columns: tuple[int, ...] = _SHARED) -> _KeyedSides:
    gen = _build_sides_steps(keypair, phi, gamma_c, gamma_p, xi_bound, chunk=0,
                             pool_steps=pool_steps, shared_columns=shared_columns)
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value


def _build_sides_steps(keypair: Any, phi: np.ndarray, gamma_c: float, gamma_p: float,
                       xi_bound: np.ndarray, chunk: int = 128, pool_steps: int = 4,
                       shared_columns: tuple[int, ...] = _SHARED
                       ) -> Generator[None, None, _KeyedSides]:

    # θ_peer and τ̂_e,peer always come from the peer: no randomizers pooled for them
    kw: dict[str, Any] = dict(gamma_c=gamma_c, gamma_p=gamma_p, xi_bound=xi_bound,
                              foreign_columns=_FOREIGN, shared_columns=shared_columns,
                              pool_steps=pool_steps)
    if chunk:
        plant = yield from PlantSide.build_steps(keypair, phi, chunk=chunk, **kw)
    else:
        plant = PlantSide(keypair, phi, **kw)
    # The controller side only ever sees bytes a remote party could have received.
    public_bytes = plant.encrypted_matrix().to_bytes()
    if chunk:
        yield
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
    joint : str
        Which joint, by name ("yaw", "pitch", "elbow"...; "" for a lone joint): part of
        the cross values' randomizer index, since the joints of a side share keys.
    pool_steps : int
        Randomizer step sets the plant side keeps ready (the refill tops up to it).
    shared_columns : tuple of int
        ``SHARED_COLUMNS`` (default: θ_own and τ̂_e,own reuse the cross values'
        randomizers) or ``()`` (they draw their own; a benchmark lever).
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
        joint: str = "",
        pool_steps: int = 4,
        shared_columns: tuple[int, ...] = _SHARED,
    ) -> None:
        phi = np.asarray(phi, dtype=float)
        if phi.shape != (7, N_XI):
            raise ConfigError(f"phi must have shape (7, 11); got {phi.shape}")
        if role not in ("leader", "follower"):
            raise ConfigError(f"role must be 'leader' or 'follower'; got {role!r}")
        if not (isinstance(joint, str) and (joint == "" or joint.isidentifier())):
            raise ConfigError(f"joint must be a joint name such as 'yaw' (or ''); got {joint!r}")
        self.role: Role = role
        self._peer_role: Role = "follower" if role == "leader" else "leader"
        self.joint = joint
        self._phi = phi
        self._gamma_c = float(gamma_c)
        self._gamma_p = float(gamma_p)
        self._xi_bound = np.asarray(xi_bound, dtype=float)
        self._shadow = bool(shadow)
        self._pool_steps = int(pool_steps)
        # Both or none: the shared columns take the cross values' r in their order.
        if tuple(shared_columns) not in (_SHARED, ()):
            raise ConfigError(f"shared_columns: {list(_SHARED)} (θ_own, τ̂_e,own reuse the "
                              f"cross randomizers) or () (their own); got "
                              f"{list(shared_columns)}")
        self._shared_columns = tuple(shared_columns)
        self._sides = _build_sides(own_keypair, phi, self._gamma_c, self._gamma_p,
                                   self._xi_bound, self._pool_steps, self._shared_columns)
        self._old: _KeyedSides | None = None
        self._next: _KeyedSides | None = None
        self._lock = threading.Lock()
        # Cross values: keys shared with the peer per (own epoch, peer epoch); the
        # peer's public keys seen (newest two: the sender switches at its own time).
        self._cross: dict[tuple[int, int], Any] = {}
        self._peer_keys: dict[int, Any] = {}
        self._peer_ok = int(peer_public_key.epoch)
        self._to_peer = self._peer_encryptor(peer_public_key)
        self._peer_epoch = int(peer_public_key.epoch)
        self._note_peer_key(peer_public_key)
        self._seq = -1  # last cross-value index used (when the caller gives no step)
        self._pre: tuple[int, int, int, list[Any]] | None = None
        self._pre_own: Any = None  # the shared columns' randomizers (SharedRandomizers)
        #: cross-value randomizer pairs computed inside :meth:`outgoing` (not ready)
        self.cross_misses = 0
        #: peer values whose sender key had to be searched (a rotation in progress)
        self.cross_retries = 0
        # Plaintext state as the plant side knows it (decrypted at the previous step).
        self._x = np.zeros(5)
        self._tau_e_own = 0.0
        # Latest peer inputs: prepared ForeignInput objects under the current key,
        # and their plaintext values (the plant side may decrypt them; used by the shadow).
        self._foreign: dict[int, Any] = {}
        self._peer_values = np.zeros(2)
        # The first period's cross pairs and shared randomizers (index 0), so that a
        # step before the first refill draws nothing inside the period either.
        self.refill(0)

    def _peer_encryptor(self, peer_public_key: Any) -> Any:

        return Encryptor(peer_public_key, self._gamma_p, pool_capacity=0,
                         table_width=self._peer_width(peer_public_key))

    @staticmethod
    def _peer_width(pk: Any) -> int | None:
        return PEER_TABLE_WIDTH if pk.group.bits >= 1536 else None

    def _note_peer_key(self, pk: Any) -> None:
        self._peer_keys[int(pk.epoch)] = pk
        for e in sorted(self._peer_keys)[:-2]:
            del self._peer_keys[e]
        keep = set(self._peer_keys)
        for key in [k for k in self._cross if k[1] not in keep]:
            del self._cross[key]

    def _cross_key(self, sides: _KeyedSides, peer_pk: Any) -> Any:

        key = (sides.epoch, int(peer_pk.epoch))
        ck = self._cross.get(key)
        if ck is None:
            ck = CrossKey.derive(sides.plant._kp, peer_pk, self.role,
                                 exponent_bits=sides.plant.exponent_bits)
            self._cross[key] = ck
        return ck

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

    @property
    def pool_misses(self) -> int:
        """Randomizers computed inside a step (plant pool empty or cross pair not ready)."""
        return int(self._sides.plant.pool_misses) + self.cross_misses

    def prepare_rotation(self, new_keypair: Any) -> None:
        """Build Enc(Φ) and the fast-path tables for ``new_keypair`` (background-safe)."""
        gen = self.prepare_rotation_steps(new_keypair, chunk=0)
        for _ in gen:
            pass

    def prepare_rotation_steps(self, new_keypair: Any, chunk: int = 128
                               ) -> Generator[None, None, None]:
        """:meth:`prepare_rotation` in slices: a generator yielding every ~``chunk`` mulmods.

        A real-time loop runs it in the slack of its periods, so the new key's table
        and Enc(Φ) never hold the step thread (or the GIL) for more than one slice.
        """
        if new_keypair.public.group != self._sides.plant.public_key.group:
            raise ConfigError("a rotated key must stay in the same group (no new primes)")
        if int(new_keypair.epoch) <= self.epoch:
            raise ConfigError(
                f"new key epoch {new_keypair.epoch} must be greater than current {self.epoch}"
            )
        sides = yield from _build_sides_steps(new_keypair, self._phi, self._gamma_c,
                                              self._gamma_p, self._xi_bound, chunk,
                                              self._pool_steps, self._shared_columns)
        for pk in list(self._peer_keys.values()):
            if chunk:
                yield
            self._cross_key(sides, pk)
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
        self._pre = None
        # Move the latest peer inputs to the new key (same integer plaintexts).
        self._foreign = {j: self._reencrypt_from(self._old, fi) for j, fi in
                         self._foreign.items()}
        return self.epoch

    def retire_old_key(self) -> list[Any]:
        """Drop the previous secret; later values under its epoch are refused.

        Returns the retired key's fixed-base tables (a real-time loop frees them in
        slices, :meth:`~encbilat.crypto.fastexp.FixedBaseTable.release_steps`).
        """
        old, self._old = self._old, None
        if old is None:
            return []
        for key in [k for k in self._cross if k[0] == old.epoch]:
            del self._cross[key]
        return [old.plant._h_table]

    def note_peer_key(self, peer_public_key: Any) -> None:
        """Accept values the peer encrypts with its (announced) key from now on."""
        self._note_peer_key(peer_public_key)

    def prepare_peer_key_steps(self, peer_public_key: Any, chunk: int = 128
                               ) -> Generator[None, None, Any]:
        """Get ready to encrypt under the peer's rotated key, in slices (see above).

        Builds the key's (narrow) table and the shared cross keys; returns a handle
        for :meth:`set_peer_key` (which is then instantaneous). The peer key is
        accepted for *decryption* (its cross key) at once.
        """

        self._note_peer_key(peer_public_key)
        grp = peer_public_key.group
        table = yield from key_table_steps(peer_public_key.h, grp.p,
                                           self._sides.plant.exponent_bits,
                                           self._peer_width(peer_public_key), chunk)
        for sides in (self._sides, self._next):
            if sides is not None:
                yield
                self._cross_key(sides, peer_public_key)
        return table

    def set_peer_key(self, peer_public_key: Any, ready: Any = None) -> list[Any]:
        """Encrypt what we send under the peer's new key from now on.

        ``ready`` is the handle :meth:`prepare_peer_key_steps` returned (its table);
        without it the table is built here, at once. Returns the previous peer key's
        table (see :meth:`retire_old_key`).
        """
        self._note_peer_key(peer_public_key)
        previous = self._to_peer
        self._to_peer = self._peer_encryptor(peer_public_key)
        self._peer_epoch = int(peer_public_key.epoch)
        self._pre = None
        del ready  # the key-table cache now holds it through the new Encryptor
        return [previous._h_table]

    def _reencrypt_from(self, old: _KeyedSides | None, foreign: Any) -> Any:
        if old is None:
            raise KeyEpochError("peer value under a retired key epoch")
        m = old.plant.decrypt_foreign(foreign)
        return self._sides.plant.prepare_own_int(m)

    # -- cross values -----------------------------------------------------------------
    def _sending_sides(self) -> _KeyedSides:
        # The sender's half of the shared key: the OLDEST own key still held. The peer
        # may not know a just-switched key yet (lock-step: it learns it a few steps
        # later); it knows the old one until that is retired, after the grace window.
        return self._old if self._old is not None else self._sides

    def _cross_pairs(self, index: int) -> list[Any]:
        return self._cross_rs_pairs(index)[1]

    def _cross_rs_pairs(self, index: int) -> tuple[list[int], list[Any]]:
        ck = self._cross_key(self._sending_sides(), self._to_peer.public_key)
        rs = [ck.exponent(self.role, index, self.joint, c) for c in (0, 1)]
        return rs, self._to_peer.randomizer_pairs(rs)

    def _sent_index(self, step: int | None) -> int:
        index = self._seq + 1 if step is None else int(step)
        self._seq = index
        return index

    # -- interface --------------------------------------------------------------------
    def outgoing(self, theta_own: float, step: int | None = None) -> PeerMessage:
        """θ_own,k and τ̂_e,own,k−1, each encrypted under the peer's public key.

        Their randomizers come from the key this side shares with the peer
        (:class:`~encbilat.crypto.cross.CrossKey`), indexed by ``step`` (default: one
        more than the last index used); an index is never used twice per key pair.
        Pairs prepared by :meth:`refill` for this index make it one mulmod per value.
        """
        index = self._sent_index(step)
        sending = self._sending_sides()
        ck = self._cross_key(sending, self._to_peer.public_key)
        ck.claim(self.role, self.joint, index)
        pre = self._pre
        self._pre = None
        if pre is not None and pre[:3] == (index, sending.epoch, self._peer_epoch):
            pairs = pre[3]
        else:
            self.cross_misses += 1
            pairs = self._cross_pairs(index)
        enc = self._to_peer
        return PeerMessage(theta=enc.encrypt_with(theta_own, pairs[0]),
                           tau_e=enc.encrypt_with(self._tau_e_own, pairs[1]),
                           epoch=self._peer_epoch, step=index)

    def incoming(self, msg: PeerMessage) -> None:
        """Validate and unmask the peer's ciphertexts (done when the packet arrives).

        The masks ``h^r`` come from the randomizers the shared key derives for the
        message's step; a ciphertext made without that key decodes out of bounds.

        Raises:
            KeyEpochError: under an epoch this side no longer (or not yet) holds.
            DecodeBoundError: a value beyond its bound (see above).
            ConfigError: the message has no step index.
        """

        epoch = int(msg.epoch)
        if msg.step is None:
            raise ConfigError(
                "peer message without its step: the link must deliver the sender's step "
                "(PeerMessage.step), which indexes the ciphertexts' randomizers"
            )
        index = int(msg.step)
        current = self._sides
        sides = current if epoch == current.epoch else next(
            (sd for sd in (self._old, self._next) if sd is not None and sd.epoch == epoch),
            None)
        if sides is None:
            accepted = [current.epoch] + [s_.epoch for s_ in (self._old, self._next)
                                          if s_ is not None]
            raise KeyEpochError(
                f"peer message under key epoch {epoch}; this side accepts {accepted}")
        plant = sides.plant
        cols = _FOREIGN if sides is current else (None, None)
        bounds = (float(self._xi_bound[XI_THETA_PEER]), float(self._xi_bound[XI_TAU_PEER]))
        cts = (msg.theta, msg.tau_e)
        error: Exception | None = None
        fis: list[Any] = []
        ints: list[int] = []
        # The sender's key that worked last first; the other one while a switch is under
        # way (a wrong guess costs one fixed-base exponentiation per value).
        order = sorted(self._peer_keys, key=lambda e: (e != self._peer_ok, -e))
        for n, peer_epoch in enumerate(order):
            ck = self._cross_key(sides, self._peer_keys[peer_epoch])
            rs = [ck.exponent(self._peer_role, index, self.joint, c) for c in (0, 1)]
            fis = plant.prepare_foreign_known(cts, rs, cols, checked=bool(msg.checked))
            try:
                ints = [plant.decrypt_foreign_int(fi, b) for fi, b in zip(fis, bounds)]
            except DecodeBoundError as exc:
                error = exc
                continue
            if n:
                self.cross_retries += 1
            self._peer_ok = peer_epoch
            break
        else:
            raise error if error is not None else DecodeBoundError("no peer key known")
        if sides is current:
            prepared = dict(zip(_FOREIGN, fis))
        else:
            # Under the previous key (in flight during the grace window) or under the
            # announced next key (the peer switched before we did): re-encrypt the same
            # integer under the current one.
            prepared = {j: self._reencrypt_from(sides, fi) for j, fi in zip(_FOREIGN, fis)}
        self._foreign = prepared
        self._peer_values[:] = [int_to_real(v, plant.encoder_p.gamma) for v in ints]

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
        shared, self._pre_own = self._pre_own, None  # each r once under our key
        if shared is not None and shared.epoch != sides.epoch:
            shared = None  # prepared before a key switch
        enc_xi = sides.plant.encrypt_inputs(xi, foreign, shared)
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

    def refill(self, next_step: int | None = None) -> None:
        """Refill randomizer pools between periods (off the critical path).

        Also prepares the cross-value randomizer pairs for the next :meth:`outgoing`
        (index ``next_step``, default one more than the last index used).
        """
        self._sides.plant.refill()
        index = self._seq + 1 if next_step is None else int(next_step)
        pre = self._pre
        key = (index, self._sending_sides().epoch, self._peer_epoch)
        if pre is None or pre[:3] != key:
            rs, pairs = self._cross_rs_pairs(index)
            self._pre = (*key, pairs)
            # θ_own and τ̂_e,own of our next ξ reuse these r (their g^r is in the pairs)
            plant = self._sides.plant
            if plant.shared_columns:
                self._pre_own = plant.shared_randomizers(
                    self._shared_columns, rs, [gr for gr, _ in pairs])

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise TypeError("EncryptedJointController holds secret keys; it cannot be pickled")

    def __repr__(self) -> str:
        return (f"EncryptedJointController(role={self.role!r}, epoch={self.epoch}, "
                f"peer_epoch={self._peer_epoch})")
