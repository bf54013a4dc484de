"""The trusted plant side of the encrypted controller: encrypt ξ, decrypt and sum.

:class:`PlantSide` holds the secret key. Per control step::

    enc_xi = plant.encrypt_inputs(xi, foreign)     # online: 1 mulmod per own entry
    prods  = controller.multiply(enc_xi)           # untrusted side (2 mulmods / entry)
    psi    = plant.decrypt_sum(prods)              # online: 1 mulmod per product
    plant.refill()                                 # between periods (offline)

Fast path (DESIGN §4). Decrypting product (i, j) needs
:math:`(c_1(\\Phi_{ij})\\,c_1(\\xi_j))^{-s} = M_{ij} N_j` with the per-key mask
:math:`M_{ij} = c_1(\\Phi_{ij})^{-s}` (precomputed once; here it is simply
:math:`h^{-r_{ij}}` from encrypting Φ) and :math:`N_j = c_1(\\xi_j)^{-s}`. For inputs
this plant side encrypted itself :math:`N_j = h^{-r_j}` is known when the randomizer
is drawn, so each pooled *step set* holds ``(g^{r_j}, h^{r_j})`` for every column and the
combined masks :math:`D_{ij} = M_{ij} N_j`, all computed in :meth:`PlantSide.refill`
with fixed-base tables. For a *foreign* input (encrypted by the peer under our key)
:math:`N_j` costs one powmod in :meth:`PlantSide.prepare_foreign`, when its packet
arrives, or, when the peer derived the randomizer ``r`` from the key both plant sides
share (:mod:`encbilat.crypto.cross`), one fixed-base exponentiation ``h^r`` in
:meth:`PlantSide.prepare_foreign_known` (bit for bit the same mask). Online, the
product decrypts as :math:`c_2 D_{ij}`. Columns of Φ without a nonzero entry get no
randomizer and no ciphertext (``None``: no product uses them).

Columns that are always foreign (θ_peer and τ̂_e,peer in the bilateral controller) can
be declared with ``foreign_columns``: step sets then carry no randomizers for them
(two fewer encryptions' worth of exponentiations per step). A step set's exponents come
from one ``secrets`` call, its inverses :math:`h^{-r_j}` from one inversion
(Montgomery's trick), and :meth:`PlantSide.prepare_foreign_many` unmasks several
foreign values in one GIL-free ``gmpy2.powmod_base_list`` call.

Columns declared with ``shared_columns`` (θ_own and τ̂_e,own in the bilateral
controller) take the randomizer ``r`` of the cross value this side sends its peer,
which already has ``g^r``: :meth:`PlantSide.shared_randomizers` adds only ``h^r`` (one
fixed-base exponentiation instead of two per column). Reusing one ``r`` for ciphertexts
under two *different* public keys is multi-recipient ElGamal, IND-CPA secure
(Kurosawa, PKC 2002; Bellare–Boldyreva–Staddon, PKC 2003); each ``r`` serves at most
one ciphertext per key. Since the peer derives that ``r`` too, whoever may read the
cross values (the peer, a holder of the shared key) can read these two ξ entries,
which are the same signals (θ_own,k and τ̂_e,own,k−1 are sent to the peer anyway).

The fast path uses the plant's own record of ``c1`` instead of the ``c1`` the
controller returns; this equals the textbook decryption whenever the controller is
honest (``c1_prod = c1(Φ) c1(ξ)``). A dishonest controller can alter ``c2`` anyway;
that and overflow are caught by the per-product bound check (:class:`DecodeBoundError`).
:meth:`PlantSide.decode_products_reference` decrypts the returned ``(c1, c2)`` with the
slow reference path (tests check both agree bit for bit).

Thread safety: the step methods and :meth:`refill` of one PlantSide must run on the
same thread. Constructing another PlantSide (key rotation: new key, same group) may
run in a background thread while the old one is in use; they share only immutable
tables.

Example:
    >>> import numpy as np
    >>> from encbilat.crypto.group import generate_group
    >>> from encbilat.crypto.keys import KeyPair
    >>> from encbilat.crypto.matrix import ControllerSide
    >>> kp = KeyPair.generate(generate_group(128))
    >>> phi = np.array([[0.5, -1.0, 0.0]])
    >>> plant = PlantSide(kp, phi, gamma_c=1e10, gamma_p=1e10, xi_bound=np.full(3, 10.0))
    >>> ctrl = ControllerSide(plant.encrypted_matrix())
    >>> psi = plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(np.array([4.0, 1.0, 7.0]))))
    >>> round(float(psi[0]), 6)
    1.0
"""

from __future__ import annotations

from collections import deque
from collections.abc import Collection, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gmpy2
import numpy as np
import numpy.typing as npt
from gmpy2 import mpz

from encbilat.crypto import reference
from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.encoding import QR_MAX_STEP, Encoder, int_to_real, signed_decode
from encbilat.crypto.fastexp import batch_invert, key_table, key_table_steps, table_for
from encbilat.crypto.keys import (
    KeyPair,
    PublicKey,
    _resolve_bits,
    random_exponent,
    random_exponents,
)
from encbilat.crypto.matrix import EncryptedMatrix, Products
from encbilat.crypto.overflow import check_overflow, product_bounds
from encbilat.errors import (
    CiphertextError,
    ConfigError,
    DecodeBoundError,
    KeyEpochError,
)

__all__ = ["ForeignInput", "PlantSide", "SharedRandomizers"]


@dataclass(frozen=True, slots=True)
class ForeignInput:
    """A peer's ciphertext under our key, validated, with its decryption mask ready.

    Created by :meth:`PlantSide.prepare_foreign`; only valid for that PlantSide.
    """

    ciphertext: Ciphertext
    epoch: int
    n_inv: Any = field(repr=False)
    owner: int = field(repr=False)
    column: int | None = None
    d_col: tuple[Any, ...] | None = field(default=None, repr=False)


@dataclass(frozen=True, slots=True)
class SharedRandomizers:
    """Randomizers of the shared columns for one step (:meth:`PlantSide.shared_randomizers`).

    ``pairs``: column → ``(g^r, h^r)``; ``d``: entry → combined mask. Secret-derived:
    never logged (hidden from repr).
    """

    epoch: int
    owner: int = field(repr=False)
    pairs: dict[int, tuple[Any, Any]] = field(repr=False)
    d: dict[int, Any] = field(repr=False)


class PlantSide:
    """Secret-key holder: Enc(Φ), encrypt ξ, decrypt-and-sum ψ = Φ ξ.

    Args:
        keypair: this plant's key pair.
        phi: controller matrix Φ (rows × cols, e.g. 7 × 11); structural zeros skipped.
        gamma_c: scaling of Φ.
        gamma_p: scaling of the signals ξ.
        xi_bound: declared bound on |ξ_j| for every column (own and foreign inputs).
        exponent_bits: randomizer length (None = group default).
        pool_steps: step sets :meth:`refill` keeps ready by default (filled in __init__).
        encrypted_phi: an existing Enc(Φ) under ``keypair`` (e.g. moved there with
            :func:`encbilat.crypto.dynamic.update_encrypted_matrix`) to adopt instead
            of encrypting Φ afresh; it is checked by decryption.
        foreign_columns: ξ columns that are always supplied as :class:`ForeignInput`
            (default none). Pooled step sets skip them; if such a column is
            nevertheless encrypted here (no foreign input given), its randomizer is
            drawn on the spot (counted in ``foreign_fallbacks``).
        shared_columns: own ξ columns whose randomizers the caller supplies per step
            (:meth:`shared_randomizers`, passed to :meth:`encrypt_inputs`); pooled step
            sets skip them, and a step without them draws them on the spot (a pool miss).

    Raises:
        OverflowRiskError: the configuration can overflow (see :func:`check_overflow`).
        ConfigError: bad shapes/values or an ``encrypted_phi`` that does not match.
    """

    def __init__(self, keypair: KeyPair, phi: npt.ArrayLike, *, gamma_c: float,
                 gamma_p: float, xi_bound: npt.ArrayLike, exponent_bits: int | None = None,
                 pool_steps: int = 4, encrypted_phi: EncryptedMatrix | None = None,
                 foreign_columns: Collection[int] = (),
                 shared_columns: Collection[int] = ()) -> None:
        for _ in self._init(keypair, phi, gamma_c=gamma_c, gamma_p=gamma_p,
                            xi_bound=xi_bound, exponent_bits=exponent_bits,
                            pool_steps=pool_steps, encrypted_phi=encrypted_phi,
                            foreign_columns=foreign_columns,
                            shared_columns=shared_columns, chunk=0):
            pass

    @classmethod
    def build_steps(cls, keypair: KeyPair, phi: npt.ArrayLike, *, chunk: int = 128,
                    **kwargs: Any) -> Generator[None, None, PlantSide]:
        """Construct a PlantSide in slices (same arguments as the constructor).

        A generator that yields after about ``chunk`` modular multiplications (table
        entries, Enc(Φ) entries, pooled step sets); the PlantSide is its return value.
        Used by key rotation in a real-time loop: the new key's tables and Enc(Φ) are
        built in the slack of the periods instead of in one long stall.
        """
        obj = cls.__new__(cls)
        yield from obj._init(keypair, phi, chunk=max(1, int(chunk)), **kwargs)
        return obj

    def _init(self, keypair: KeyPair, phi: npt.ArrayLike, *, gamma_c: float,
              gamma_p: float, xi_bound: npt.ArrayLike, exponent_bits: int | None = None,
              pool_steps: int = 4, encrypted_phi: EncryptedMatrix | None = None,
              foreign_columns: Collection[int] = (),
              shared_columns: Collection[int] = (), chunk: int = 0
              ) -> Generator[None, None, None]:
        if not isinstance(keypair, KeyPair):
            raise ConfigError(f"keypair: expected a KeyPair, got {type(keypair).__name__}")
        grp = keypair.group
        phi_a = np.array(phi, dtype=np.float64)
        bound = np.array(xi_bound, dtype=np.float64)
        report = check_overflow(phi_a, gamma_c, gamma_p, bound, grp)
        report.raise_if_unsafe()
        self.overflow_report = report
        self._kp = keypair
        self.group = grp
        self.phi = phi_a
        self.phi.setflags(write=False)
        self.xi_bound = bound
        self._bound_list = [float(b) for b in bound.ravel()]
        self.encoder_c = Encoder(grp, gamma_c)
        self.encoder_p = Encoder(grp, gamma_p)
        self.scale = self.encoder_c.gamma * self.encoder_p.gamma
        self.exponent_bits = _resolve_bits(grp, exponent_bits)
        self.pool_steps = int(pool_steps)
        self.shape: tuple[int, int] = (int(phi_a.shape[0]), int(phi_a.shape[1]))
        mask = phi_a != 0
        rows_idx, cols_idx = np.nonzero(mask)
        self._entries = [(int(i), int(j)) for i, j in zip(rows_idx, cols_idx)]
        self._cols = [j for _, j in self._entries]
        self._col_entries: list[list[int]] = [[] for _ in range(self.shape[1])]
        for k, (_, j) in enumerate(self._entries):
            self._col_entries[j].append(k)
        counts = np.bincount(rows_idx, minlength=self.shape[0]) if len(rows_idx) else \
            np.zeros(self.shape[0], dtype=int)
        ends = np.cumsum(counts)
        self._row_slices = [(int(e - c), int(e)) for c, e in zip(counts, ends)]
        self.foreign_columns: frozenset[int] = self._foreign_set(foreign_columns)
        self.shared_columns: frozenset[int] = self._foreign_set(shared_columns,
                                                                "shared_columns")
        if self.shared_columns & self.foreign_columns:
            raise ConfigError(
                f"shared_columns: {sorted(self.shared_columns & self.foreign_columns)} "
                "are declared foreign too; a column is either the peer's or our own"
            )
        # Columns of Φ without a nonzero entry are never multiplied: no randomizer for
        # them (e.g. ė at T = 10 ms, where the pseudo-derivative's a = 0).
        self._own_cols = [j for j in range(self.shape[1])
                          if j not in self.foreign_columns and j not in self.shared_columns
                          and self._col_entries[j]]
        phi_bar = {(i, j): self.encoder_c.quantize(float(phi_a[i, j])) for i, j in self._entries}
        bounds = product_bounds(phi_bar, self.encoder_p.gamma, bound)
        self._bounds = [bounds[e] for e in self._entries]
        p = grp.p
        self._g_table = table_for(grp.g, p, self.exponent_bits)
        if chunk:
            yield from key_table_steps(keypair.public.h, p, self.exponent_bits, chunk=chunk)
            # take it from the cache's hand-off (this side holds it; nothing else would)
            self._h_table = key_table(keypair.public.h, p, self.exponent_bits)
        else:
            self._h_table = key_table(keypair.public.h, p, self.exponent_bits)
        plain = [mpz(phi_bar[e]) % p for e in self._entries]
        if encrypted_phi is None:
            rs = random_exponents(grp, self.exponent_bits, len(plain))
            hrs: list[Any] = []
            c1s: list[Any] = []
            per = max(1, chunk // (2 * self._h_table.multiplications)) if chunk else len(rs)
            for a in range(0, len(rs), per):
                hrs += self._h_table.pow_many(rs[a:a + per])
                c1s += self._g_table.pow_many(rs[a:a + per])
                if chunk:
                    yield
            cts = [Ciphertext(c1, m * hr % p) for c1, m, hr in zip(c1s, plain, hrs)]
            masks = batch_invert(hrs, p)
            if chunk:
                yield
        else:
            cts, masks = self._adopt(encrypted_phi, mask, plain)
        self._M = masks
        # own-column entries k, the position of their column in _own_cols, and M_k
        pos = {j: t for t, j in enumerate(self._own_cols)}
        own_k = [k for k, j in enumerate(self._cols) if j in pos]
        self._own_entries = [(k, pos[self._cols[k]], masks[k]) for k in own_k]
        self.foreign_fallbacks = 0
        self._enc_matrix = EncryptedMatrix(keypair.public, mask, cts)
        self._pool: deque[tuple[list[Any], list[Any], list[Any]]] = deque()
        self._pending: list[Any] | None = None
        self.pool_misses = 0
        self.last_decoded_ints: tuple[int, ...] = ()
        self.last_row_sums: tuple[int, ...] = ()
        while len(self._pool) < self.pool_steps:
            if chunk:
                step_set = yield from self._step_set_steps(chunk)
                self._pool.append(step_set)
            else:
                self._pool.append(self._step_set())

    def _adopt(self, em: EncryptedMatrix, mask: npt.NDArray[np.bool_],
               plain: list[Any]) -> tuple[list[Ciphertext], list[Any]]:
        pk = self._kp.public
        if em.public_key.h != pk.h or em.group.p != self.group.p:
            raise ConfigError(
                f"encrypted_phi: under key {em.public_key.fingerprint}, expected "
                f"{pk.fingerprint}; update it to this key first"
            )
        if em.shape != self.shape or not np.array_equal(em.mask, mask):
            raise ConfigError("encrypted_phi: shape or nonzero mask differs from phi")
        p = self.group.p
        c1s = [ct.c1 for ct in em.ciphertexts]
        pw = self._kp.powers(c1s)
        masks = batch_invert(pw, p)
        for k, (ct, mk, m) in enumerate(zip(em.ciphertexts, masks, plain)):
            if ct.c2 * mk % p != m:
                i, j = self._entries[k]
                raise ConfigError(
                    f"encrypted_phi: entry ({i},{j}) does not decrypt to the encoded Φ; "
                    "it is for another Φ, γ_c or key"
                )
        return list(em.ciphertexts), masks

    # -- public material ---------------------------------------------------------------

    @property
    def epoch(self) -> int:
        """Key epoch."""
        return self._kp.epoch

    @property
    def public_key(self) -> PublicKey:
        """This plant's public key (what the peer encrypts under)."""
        return self._kp.public

    @property
    def nnz(self) -> int:
        """Number of products per step (nonzero entries of Φ)."""
        return len(self._entries)

    @property
    def pool_size(self) -> int:
        """Step sets ready in the randomizer pool."""
        return len(self._pool)

    def encrypted_matrix(self) -> EncryptedMatrix:
        """Enc(Φ) with the public key: everything the controller side needs."""
        return self._enc_matrix

    def __repr__(self) -> str:
        return (f"PlantSide({self.group.name}, epoch={self.epoch}, shape={self.shape}, "
                f"nnz={self.nnz}, key={self._kp.fingerprint})")

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise TypeError("PlantSide holds a secret key and cannot be pickled or copied")

    def _foreign_set(self, cols: Collection[int],
                     what: str = "foreign_columns") -> frozenset[int]:
        ncols = self.shape[1]
        out: set[int] = set()
        for j in cols:
            if isinstance(j, bool) or not isinstance(j, (int, np.integer)) \
                    or not 0 <= int(j) < ncols:
                raise ConfigError(
                    f"{what}: expected column indices 0..{ncols - 1}, got {j!r}; "
                    "pass the ξ positions the peer supplies, e.g. {5, 8}"
                )
            out.add(int(j))
        return frozenset(out)

    # -- offline work ------------------------------------------------------------------

    def _step_set_steps(self, chunk: int
                        ) -> Generator[None, None, tuple[list[Any], list[Any], list[Any]]]:
        """:meth:`_step_set` in slices of about ``chunk`` multiplications."""
        rs = random_exponents(self.group, self.exponent_bits, len(self._own_cols))
        per = max(1, chunk // (2 * self._h_table.multiplications))
        g_r: list[Any] = []
        h_r: list[Any] = []
        for a in range(0, len(rs), per):
            g_r += self._g_table.pow_many(rs[a:a + per])
            h_r += self._h_table.pow_many(rs[a:a + per])
            yield
        return self._finish_step_set(g_r, h_r)

    def _step_set(self) -> tuple[list[Any], list[Any], list[Any]]:
        """Fresh randomizers for the own columns and the combined masks D of their entries.

        Returns column-indexed ``g^r`` and ``h^r`` lists (None at declared foreign
        columns) and the nnz-long mask list (None at foreign-column entries).
        """
        rs = random_exponents(self.group, self.exponent_bits, len(self._own_cols))
        return self._finish_step_set(self._g_table.pow_many(rs), self._h_table.pow_many(rs))

    def _finish_step_set(self, g_r: list[Any], h_r: list[Any]
                         ) -> tuple[list[Any], list[Any], list[Any]]:
        p = self.group.p
        cols = self._own_cols
        ninv = batch_invert(h_r, p)
        ncols = self.shape[1]
        grs: list[Any] = [None] * ncols
        hrs: list[Any] = [None] * ncols
        for t, j in enumerate(cols):
            grs[j] = g_r[t]
            hrs[j] = h_r[t]
        d: list[Any] = [None] * len(self._entries)
        for k, t, mk in self._own_entries:
            d[k] = mk * ninv[t] % p
        return grs, hrs, d

    def shared_randomizers(self, columns: Sequence[int], exponents: Sequence[int],
                           g_r: Sequence[Any]) -> SharedRandomizers:
        """Randomizers for ``shared_columns`` from exponents whose ``g^r`` is known.

        ``g_r[t]`` must be ``g^exponents[t]`` (the caller computed it for the cross
        value it sends under the peer's key). Adds ``h^r`` from this key's table, the
        inverses (one inversion) and the combined masks of the columns' entries. Use
        the result in one :meth:`encrypt_inputs` call only (each ``r`` once per key).

        Raises:
            ConfigError: a column not declared shared, or lengths differ.
        """
        cols = [int(j) for j in columns]
        exps = [int(r) for r in exponents]
        grs = list(g_r)
        if not len(cols) == len(exps) == len(grs):
            raise ConfigError(
                f"shared_randomizers: expected one exponent and g^r per column ({len(cols)}), "
                f"got {len(exps)} and {len(grs)}"
            )
        bad = [j for j in cols if j not in self.shared_columns]
        if bad:
            raise ConfigError(f"shared_randomizers: columns {bad} are not shared_columns")
        used = [t for t, j in enumerate(cols) if self._col_entries[j]]
        p = self.group.p
        hrs = self._h_table.pow_many([exps[t] for t in used])
        ninv = batch_invert(hrs, p)
        pairs: dict[int, tuple[Any, Any]] = {}
        d: dict[int, Any] = {}
        for n, t in enumerate(used):
            j = cols[t]
            pairs[j] = (grs[t], hrs[n])
            for k in self._col_entries[j]:
                d[k] = self._M[k] * ninv[n] % p
        return SharedRandomizers(self.epoch, id(self), pairs, d)

    def _fallback_column(self, j: int, grs: list[Any], hrs: list[Any],
                         d: list[Any]) -> None:
        """Randomizer for a declared foreign or shared column not supplied this step."""
        grp = self.group
        p = grp.p
        r = random_exponent(grp, self.exponent_bits)
        hr = self._h_table.pow(r)
        grs[j] = self._g_table.pow(r)
        hrs[j] = hr
        ninv = gmpy2.invert(hr, p)
        for k in self._col_entries[j]:
            d[k] = self._M[k] * ninv % p
        if j not in self.shared_columns:  # (a missing shared set: one pool miss per step)
            self.foreign_fallbacks += 1

    def refill(self, n: int | None = None) -> int:
        """Top the pool up to ``n`` step sets (default ``pool_steps``); returns sets added.

        One step set = fresh randomizers for every column plus the combined masks;
        call between control periods.
        """
        target = self.pool_steps if n is None else int(n)
        added = 0
        while len(self._pool) < target:
            self._pool.append(self._step_set())
            added += 1
        return added

    def prepare_foreign(self, ct: Ciphertext, column: int | None = None) -> ForeignInput:
        """Validate a peer's ciphertext under our key and compute its mask ``c1^(−s)``.

        Call when the peer's packet arrives (off the critical path; one powmod).
        ``column``, if given, also precomputes the combined masks for that ξ column.

        Raises:
            CiphertextError: a component is not in the group.
        """
        if not isinstance(ct, Ciphertext):
            raise CiphertextError(f"prepare_foreign: expected a Ciphertext, got {type(ct)!r}")
        grp = self.group
        ct = ct.validated(grp)
        p = grp.p
        n_inv = gmpy2.invert(self._kp.power(ct.c1), p)
        return self._foreign(ct, n_inv, column)

    def _foreign(self, ct: Ciphertext, n_inv: Any, column: int | None) -> ForeignInput:
        d_col = None
        if column is not None:
            self._check_column(column)
            p = self.group.p
            d_col = tuple(self._M[k] * n_inv % p for k in self._col_entries[column])
        return ForeignInput(ct, self.epoch, n_inv, id(self), column, d_col)

    def prepare_foreign_many(self, cts: Sequence[Ciphertext],
                             columns: Sequence[int | None] | None = None
                             ) -> list[ForeignInput]:
        """:meth:`prepare_foreign` for several ciphertexts at once (same results).

        All ``c1^s`` are computed in one ``gmpy2.powmod_base_list`` call (which releases
        the GIL) and inverted together with one inversion.

        Args:
            cts: the peer's ciphertexts under our key.
            columns: per ciphertext the ξ column (or None), as ``column`` of
                :meth:`prepare_foreign`; default all None.

        Raises:
            CiphertextError: a component is not in the group (nothing is prepared).
            ConfigError: ``columns`` has another length or a bad column.

        Example:
            >>> import numpy as np
            >>> from encbilat.crypto.group import generate_group
            >>> from encbilat.crypto.keys import KeyPair
            >>> from encbilat.crypto.encryptor import Encryptor
            >>> kp = KeyPair.generate(generate_group(128))
            >>> plant = PlantSide(kp, [[1.0, 2.0]], gamma_c=1e6, gamma_p=1e6,
            ...                   xi_bound=[10.0, 10.0])
            >>> peer = Encryptor(kp.public, 1e6)
            >>> fa, fb = plant.prepare_foreign_many([peer.encrypt(1.5), peer.encrypt(-2.0)])
            >>> [round(plant.decrypt_foreign_real(f), 3) for f in (fa, fb)]  # QR rounding
            [1.5, -2.0]
        """
        cts = list(cts)
        cols: list[int | None] = [None] * len(cts) if columns is None else list(columns)
        if len(cols) != len(cts):
            raise ConfigError(
                f"prepare_foreign_many: expected one column per ciphertext ({len(cts)}), "
                f"got {len(cols)}"
            )
        grp = self.group
        checked = []
        for ct in cts:
            if not isinstance(ct, Ciphertext):
                raise CiphertextError(
                    f"prepare_foreign_many: expected Ciphertexts, got {type(ct)!r}"
                )
            checked.append(ct.validated(grp))
        if not checked:
            return []
        p = grp.p
        pw = self._kp.powers([ct.c1 for ct in checked])
        return [self._foreign(ct, n_inv, col)
                for ct, n_inv, col in zip(checked, batch_invert(pw, p), cols)]

    def prepare_foreign_known(self, cts: Sequence[Ciphertext], exponents: Sequence[int],
                              columns: Sequence[int | None] | None = None, *,
                              checked: bool = False) -> list[ForeignInput]:
        """:meth:`prepare_foreign_many` for ciphertexts whose randomizers ``r`` we know.

        The peer derived ``r`` from the key both plant sides share
        (:class:`~encbilat.crypto.cross.CrossKey`), so the mask is ``h^r`` from this
        key's fixed-base table (≈ 19 multiplications at ffdhe2048) instead of the
        variable-base ``c1^s`` (≈ 200). If ``c1 = g^r`` the result is bit for bit the
        one of :meth:`prepare_foreign`; a ciphertext made with another ``r`` (a sender
        without the shared key) decrypts to garbage, which the caller's bound check
        (:meth:`decrypt_foreign_int`) refuses.

        Args:
            cts: the peer's ciphertexts under our key.
            exponents: their randomizers, one per ciphertext.
            columns: per ciphertext the ξ column (or None), as in :meth:`prepare_foreign`.
            checked: the components were validated for this group already (parsed by
                :meth:`Ciphertext.from_bytes`); skips a second Jacobi symbol each.

        Raises:
            CiphertextError: a component is not in the group.
            ConfigError: lengths differ or a bad column.
        """
        cts = list(cts)
        exps = [int(r) for r in exponents]
        cols: list[int | None] = [None] * len(cts) if columns is None else list(columns)
        if not len(cols) == len(exps) == len(cts):
            raise ConfigError(
                f"prepare_foreign_known: expected one exponent and column per ciphertext "
                f"({len(cts)}), got {len(exps)} and {len(cols)}"
            )
        grp = self.group
        for ct in cts:
            if not isinstance(ct, Ciphertext):
                raise CiphertextError(
                    f"prepare_foreign_known: expected Ciphertexts, got {type(ct)!r}"
                )
        if not checked:
            cts = [ct.validated(grp) for ct in cts]
        if not cts:
            return []
        hr = self._h_table.pow_many(exps)
        return [self._foreign(ct, n_inv, col)
                for ct, n_inv, col in zip(cts, batch_invert(hr, grp.p), cols)]

    def decrypt_foreign_int(self, fi: ForeignInput, bound: float | None = None) -> int:
        """The peer's value as the signed integer ``γ_p x`` (exact), bound-checked.

        Args:
            fi: a prepared foreign input.
            bound: the declared bound on ``|x|``; None = the bound of ``fi.column``
                (no check when neither is known).

        Raises:
            DecodeBoundError: ``|x|`` beyond the bound: not encrypted with the shared
                cross-value key (or with another key), or tampered with.
        """
        m = self.decrypt_foreign(fi)
        q = self.group.q
        v = int(m) if m <= q else int(m - self.group.p)
        if bound is None and fi.column is not None:
            bound = self._bound_list[fi.column]
        if bound is not None:
            limit = int(bound * self.encoder_p.gamma) + QR_MAX_STEP + 1
            if not -limit <= v <= limit:
                raise DecodeBoundError(
                    f"peer value decoded to {v.bit_length()} bits, beyond its declared "
                    f"bound {bound:.6g}: not encrypted with the key this side shares with "
                    "its peer, under another key, or tampered with; refused"
                )
        return v

    def decrypt_foreign(self, fi: ForeignInput) -> Any:
        """Plaintext ``m`` (QR in ``[1, p)``) of a prepared foreign input (one mulmod)."""
        self._check_owner(fi, "decrypt_foreign")
        return fi.ciphertext.c2 * fi.n_inv % self.group.p

    def decrypt_foreign_real(self, fi: ForeignInput) -> float:
        """The peer's value as a real: ``decode(m) / γ_p`` (the plant side is trusted)."""
        return self.encoder_p.decode_real(self.decrypt_foreign(fi))

    def prepare_own_int(self, m: Any) -> ForeignInput:
        """Encrypt an already-encoded plaintext ``m`` under this key, as a ForeignInput.

        Used on key rotation: a peer value decrypted with the old key is re-encrypted
        under the new key as the *same integer plaintext*, so the decoded output does not
        change. ``m`` must be a group element (CiphertextError otherwise).
        """
        grp = self.group
        m = grp.validate_element(m, "plaintext")
        r = random_exponent(grp, self.exponent_bits)
        hr = self._h_table.pow(r)
        ct = Ciphertext(self._g_table.pow(r), m * hr % grp.p)
        return ForeignInput(ct, self.epoch, gmpy2.invert(hr, grp.p), id(self))

    def _check_owner(self, fi: ForeignInput, what: str) -> None:
        if not isinstance(fi, ForeignInput):
            raise ConfigError(
                f"{what}: expected a ForeignInput from prepare_foreign, got {type(fi).__name__}"
            )
        if fi.owner != id(self) or fi.epoch != self.epoch:
            raise KeyEpochError(
                f"{what}: input prepared for key epoch {fi.epoch} by another PlantSide; "
                f"this one is epoch {self.epoch}. Call prepare_foreign on this PlantSide"
            )

    def _check_column(self, j: int) -> None:
        if not 0 <= int(j) < self.shape[1]:
            raise ConfigError(f"column: expected 0..{self.shape[1] - 1}, got {j}")

    # -- online work -------------------------------------------------------------------

    def encrypt_inputs(self, xi: npt.ArrayLike,
                       foreign: Mapping[int, ForeignInput] | None = None,
                       shared: SharedRandomizers | None = None) -> list[Ciphertext]:
        """Encrypt ξ for one step; entries in ``foreign`` are the peer's ciphertexts as given.

        Args:
            xi: the input vector (values at foreign positions are ignored).
            foreign: column → :class:`ForeignInput` from :meth:`prepare_foreign`.
            shared: randomizers of the ``shared_columns`` from
                :meth:`shared_randomizers` (consumed; without them those columns'
                randomizers are drawn here, counted as pool misses).

        Raises:
            DecodeBoundError: an own entry exceeds its declared bound (the overflow
                guarantee would not hold; clip it or fault).
            KeyEpochError: a foreign input was prepared by another key/PlantSide.
        """
        x = np.asarray(xi, dtype=np.float64)
        ncols = self.shape[1]
        if x.shape != (ncols,):
            raise ConfigError(f"xi: expected shape ({ncols},), got {x.shape}")
        fmap = foreign or {}
        own = [j for j in range(ncols) if j not in fmap]
        xl = x.tolist()
        bound = self._bound_list
        over = [j for j in own if not abs(xl[j]) <= bound[j]]
        if over:
            j = over[0]
            raise DecodeBoundError(
                f"encrypt_inputs: |ξ[{j}]| = {abs(x[j]):.6g} exceeds its declared bound "
                f"{self.xi_bound[j]:.6g}; clip the signal or declare a larger bound"
            )
        if self._pool:
            grs, hrs, d = self._pool.popleft()
            if shared is None and any(self._col_entries[j] and j not in fmap
                                      for j in self.shared_columns):
                self.pool_misses += 1  # the shared columns' randomizers drawn in the step
        else:
            self.pool_misses += 1
            grs, hrs, d = self._step_set()
        if shared is not None:
            if shared.owner != id(self) or shared.epoch != self.epoch:
                raise KeyEpochError(
                    f"encrypt_inputs: shared randomizers for key epoch {shared.epoch} of "
                    f"another PlantSide; this one is epoch {self.epoch}"
                )
            for j, (gr, hr) in shared.pairs.items():
                if j not in fmap:
                    grs[j], hrs[j] = gr, hr
            for k, v in shared.d.items():
                d[k] = v
        p = self.group.p
        encode = self.encoder_p.encode
        out: list[Ciphertext | None] = [None] * ncols
        col_entries = self._col_entries
        for j in own:
            if grs[j] is None:
                if not col_entries[j]:
                    continue  # no product uses this column: nothing to encrypt (None)
                self._fallback_column(j, grs, hrs, d)
            out[j] = Ciphertext(grs[j], encode(xl[j]) * hrs[j] % p)
        for j, fi in fmap.items():
            self._check_owner(fi, f"foreign[{j}]")
            self._check_column(j)
            ks = self._col_entries[j]
            if fi.column == j and fi.d_col is not None:
                vals: Sequence[Any] = fi.d_col
            else:
                vals = [self._M[k] * fi.n_inv % p for k in ks]
            for k, v in zip(ks, vals):
                d[k] = v
            out[j] = fi.ciphertext
        self._pending = d
        return out  # type: ignore[return-value]

    def decrypt_sum(self, products: Products) -> npt.NDArray[np.float64]:
        """Decrypt every product, check its bound, sum rows exactly, scale by 1/(γ_c γ_p).

        Decrypts the products of the most recent :meth:`encrypt_inputs` call.

        Raises:
            KeyEpochError: products under another key epoch.
            CiphertextError: wrong number of products.
            DecodeBoundError: a decoded product beyond ``|Φ̄_ij| B_j`` (overflow or tampering).
        """
        d = self._pending
        if d is None:
            raise ConfigError("decrypt_sum: call encrypt_inputs for this step first")
        if products.epoch != self.epoch:
            raise KeyEpochError(
                f"decrypt_sum: products are under key epoch {products.epoch}, "
                f"this plant side is epoch {self.epoch}"
            )
        if len(products) != len(d):
            raise CiphertextError(
                f"decrypt_sum: expected {len(d)} products (nonzeros of Φ), got {len(products)}"
            )
        p = self.group.p
        q = self.group.q
        ms = [c * dk % p for c, dk in zip(products.c2, d)]
        vals = [int(m) if m <= q else int(m - p) for m in ms]
        self._pending = None
        return self._finish(vals)

    def _finish(self, vals: list[int]) -> npt.NDArray[np.float64]:
        for k, (v, b) in enumerate(zip(vals, self._bounds)):
            if not -b <= v <= b:
                i, j = self._entries[k]
                raise DecodeBoundError(
                    f"decrypt_sum: product ({i},{j}) decoded to {v.bit_length()} bits, "
                    f"beyond its declared bound ({b.bit_length()} bits): overflow or a "
                    "tampered ciphertext; the step is refused"
                )
        self.last_decoded_ints = tuple(vals)
        sums = tuple(sum(vals[a:b]) for a, b in self._row_slices)
        self.last_row_sums = sums
        scale = self.scale
        return np.array([int_to_real(s, scale) for s in sums], dtype=np.float64)

    def decode_products_reference(self, products: Products) -> list[int]:
        """Decoded ints of ``products`` by the slow reference decryption of (c1, c2)."""
        grp = self.group
        return [signed_decode(reference.decrypt(self._kp, ct), grp)
                for ct in products.ciphertexts()]

    def decrypt_sum_reference(self, products: Products) -> npt.NDArray[np.float64]:
        """Reference counterpart of :meth:`decrypt_sum` (one powmod per product)."""
        if products.epoch != self.epoch:
            raise KeyEpochError(f"products epoch {products.epoch} != {self.epoch}")
        return self._finish(self.decode_products_reference(products))
