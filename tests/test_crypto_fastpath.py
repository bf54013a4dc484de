"""The performance paths: window widths, shared key tables, batch inversion, batched
randomness, foreign columns and batched foreign unmasking — all bit-exact."""

from __future__ import annotations

import gc
import secrets
import weakref

import gmpy2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encbilat.control import SEED_YAW, controller_matrix
from encbilat.control.encrypted import EncryptedJointController
from encbilat.crypto import (
    ControllerSide,
    EncryptedMatrix,
    Encryptor,
    KeyPair,
    PlantSide,
    fastexp,
    reference,
)
from encbilat.crypto.encoding import signed_decode
from encbilat.crypto.fastexp import (
    TABLE_BUDGET_BYTES,
    FixedBaseTable,
    batch_invert,
    default_width,
    key_table,
)
from encbilat.crypto.keys import random_exponents
from encbilat.errors import CiphertextError, ConfigError
from tests._crypto_fixtures import GAMMA, XI_BOUND, group, group128, seed_like_phi, seed_like_xi

G2048 = group("ffdhe2048")
FOREIGN = (5, 8)


# -- window tables ----------------------------------------------------------------------

@pytest.mark.parametrize("width", [1, 3, 7, 8, 9, 12])
def test_every_width_matches_powmod(width: int) -> None:
    grp = group128()
    bits = 127
    t = FixedBaseTable(grp.g, grp.p, bits, width)
    assert t.width == width
    assert t.multiplications == -(-bits // width)
    # the last window holds only the digits a 127-bit exponent can reach
    assert len(t._rows[-1]) == 1 << (bits - width * (t.multiplications - 1))
    es = [0, 1, 2, (1 << width) - 1, 1 << width, (1 << bits) - 1, 1 << (bits - 1),
          int.from_bytes(b"\xff\x00" * 8, "little") & ((1 << bits) - 1)]
    es += [secrets.randbits(bits) for _ in range(20)]
    want = [gmpy2.powmod(grp.g, e, grp.p) for e in es]
    assert [t.pow(e) for e in es] == want
    assert t.pow_many(es) == want
    with pytest.raises(ValueError, match="exponent"):
        t.pow(1 << bits)
    with pytest.raises(ValueError, match="exponent"):
        t.pow_many([1, -1])


@settings(max_examples=25, deadline=None)
@given(e=st.integers(min_value=0, max_value=2**256 - 1))
def test_default_2048_table_matches_powmod(e: int) -> None:
    t = fastexp.table_for(G2048.g, G2048.p, 256)  # the shared default-width table
    assert t.width == 12
    assert t.pow(e) == gmpy2.powmod(G2048.g, e, G2048.p)
    assert t.pow_many([e, e ^ 1]) == [gmpy2.powmod(G2048.g, x, G2048.p) for x in (e, e ^ 1)]


def test_width_validation_and_defaults() -> None:
    grp = group128()
    for bad in (0, 17):
        with pytest.raises(ValueError, match="width"):
            FixedBaseTable(grp.g, grp.p, 64, bad)
    assert default_width(256, 2048) == 12
    assert default_width(320, 3072) == 11
    assert default_width(384, 4096) == 10
    assert default_width(700, 2048) == 4
    assert default_width(127, 128) == default_width(511, 512) == 8  # small: cache-bound
    # defaults stay within the memory budget (estimate of the actual table layout)
    for bits, mod in ((256, 2048), (320, 3072), (384, 4096), (127, 128), (511, 512)):
        w = default_width(bits, mod)
        assert fastexp._table_bytes(bits, mod, w) <= TABLE_BUDGET_BYTES
    t = fastexp.table_for(G2048.g, G2048.p, 256)
    assert t.memory_bytes == fastexp._table_bytes(256, 2048, 12)
    assert 20e6 < t.memory_bytes < 32e6 and t.entries == 21 * 4096 + 16


def test_key_tables_are_shared_and_freed() -> None:
    kp = KeyPair.generate(group128())
    a = Encryptor(kp.public, 1e6)
    b = Encryptor(kp.public, 1e6)
    plant = PlantSide(kp, [[1.0, 2.0]], gamma_c=1e6, gamma_p=1e6, xi_bound=[5.0, 5.0])
    assert a._h_table is b._h_table is plant._h_table
    other = Encryptor(KeyPair.generate(kp.group).public, 1e6)
    assert other._h_table is not a._h_table
    ref = weakref.ref(a._h_table)
    del a, b, plant
    gc.collect()
    assert ref() is None  # a retired key's table goes with its last user
    assert key_table(other.public_key.h, kp.group.p, other.exponent_bits) is other._h_table


# -- batch inversion and randomness -----------------------------------------------------

def test_batch_invert_matches_invert() -> None:
    p = G2048.p
    xs = [gmpy2.mpz(secrets.randbelow(int(p) - 2) + 2) for _ in range(9)]
    assert batch_invert(xs, p) == [gmpy2.invert(x, p) for x in xs]
    assert batch_invert(xs[:1], p) == [gmpy2.invert(xs[0], p)]
    assert batch_invert([], p) == []
    with pytest.raises(ZeroDivisionError):
        batch_invert([3, 0, 5], 7)


def test_random_exponents_ranges_and_source(monkeypatch) -> None:
    grp = G2048
    rs = random_exponents(grp, 256, 64)
    assert len(rs) == 64 and len(set(rs)) == 64
    assert all(0 < r < 2**256 for r in rs)
    assert max(r.bit_length() for r in rs) == 256  # top bits are used
    odd = random_exponents(grp, 100, 200)  # not a whole number of bytes: masked
    assert all(0 < r < 2**100 for r in odd) and max(r.bit_length() for r in odd) == 100
    full = random_exponents(group128(), 127, 50)  # full length: 1 <= r < q
    assert all(1 <= r < int(group128().q) for r in full)
    assert random_exponents(grp, 256, 0) == []
    calls: list[int] = []
    real = secrets.token_bytes

    def spy(n: int) -> bytes:
        calls.append(n)
        return bytes(n) if len(calls) == 1 else real(n)  # first draw all zero

    monkeypatch.setattr(secrets, "token_bytes", spy)
    rs = random_exponents(grp, 256, 9)
    assert calls[0] == 9 * 32  # one call for the whole step set
    assert all(0 < r < 2**256 for r in rs) and len(set(rs)) == 9  # zeros redrawn


# -- foreign columns ----------------------------------------------------------------------

def _plant(name: str, seed: int, **kw):
    rng = np.random.default_rng(seed)
    phi = seed_like_phi(rng)
    phi[:, list(FOREIGN)] = rng.uniform(0.5, 1.0, size=(7, 2))  # used columns
    kp = KeyPair.generate(group(name))
    plant = PlantSide(kp, phi, gamma_c=GAMMA, gamma_p=GAMMA, xi_bound=XI_BOUND, **kw)
    ctrl = ControllerSide(EncryptedMatrix.from_bytes(plant.encrypted_matrix().to_bytes()))
    return rng, phi, kp, plant, ctrl


def _reference_ints(kp, plant, enc):
    grp = kp.group
    prods = ControllerSide(plant.encrypted_matrix()).multiply(enc)
    return tuple(signed_decode(reference.decrypt(kp, ct), grp) for ct in prods.ciphertexts())


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_foreign_columns_bit_exact(name: str) -> None:
    rng, phi, kp, plant, ctrl = _plant(name, 3, foreign_columns={5, 8})
    assert plant.foreign_columns == frozenset(FOREIGN)
    grs, hrs, d = plant._pool[0]
    assert grs[5] is grs[8] is hrs[5] is hrs[8] is None  # nothing pooled for them
    assert all(g is not None for j, g in enumerate(grs) if j not in FOREIGN)
    assert all(d[k] is None for j in FOREIGN for k in plant._col_entries[j])
    peer = Encryptor(kp.public, GAMMA)
    seen: set = set()
    for _ in range(3):
        xi = seed_like_xi(rng)
        fis = plant.prepare_foreign_many([peer.encrypt(xi[5]), peer.encrypt(xi[8])], FOREIGN)
        enc = plant.encrypt_inputs(xi, dict(zip(FOREIGN, fis)))
        seen.update(ct.c1 for ct in enc)
        prods = ctrl.multiply(enc)
        psi = plant.decrypt_sum(prods)
        assert tuple(plant.decode_products_reference(prods)) == plant.last_decoded_ints
        assert _reference_ints(kp, plant, enc) == plant.last_decoded_ints
        np.testing.assert_allclose(psi, phi @ xi, rtol=0, atol=1e-12)
        plant.refill()
    assert len(seen) == 3 * 11  # every ciphertext has its own randomizer
    assert plant.pool_misses == 0 and plant.foreign_fallbacks == 0


def test_declared_foreign_column_encrypted_locally_falls_back() -> None:
    rng, phi, kp, plant, ctrl = _plant("safe-128", 4, foreign_columns=[5, 8], pool_steps=2)
    xi = seed_like_xi(rng)
    enc = plant.encrypt_inputs(xi)  # no foreign inputs (before the peer's first message)
    assert plant.foreign_fallbacks == 2
    assert all(reference.decrypt(kp, enc[j]) == plant.encoder_p.encode(xi[j]) for j in FOREIGN)
    psi = plant.decrypt_sum(ctrl.multiply(enc))
    np.testing.assert_allclose(psi, phi @ xi, rtol=0, atol=1e-12)
    assert _reference_ints(kp, plant, enc) == plant.last_decoded_ints
    # only one of them foreign this time; the pool runs dry too
    for _ in range(3):
        xi = seed_like_xi(rng)
        fa = plant.prepare_foreign(Encryptor(kp.public, GAMMA).encrypt(xi[5]), column=5)
        psi = plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(xi, {5: fa})))
        np.testing.assert_allclose(psi, phi @ xi, rtol=0, atol=1e-12)
    assert plant.foreign_fallbacks == 5 and plant.pool_misses >= 1


@pytest.mark.parametrize("bad", [[11], [-1], ["5"], [True], [5.0]])
def test_foreign_columns_validated(bad) -> None:
    kp = KeyPair.generate(group128())
    with pytest.raises(ConfigError, match="foreign_columns"):
        PlantSide(kp, np.ones((7, 11)), gamma_c=GAMMA, gamma_p=GAMMA, xi_bound=XI_BOUND,
                  foreign_columns=bad)


def test_prepare_foreign_many_equals_single() -> None:
    _, _, kp, plant, _ = _plant("ffdhe2048", 5)
    peer = Encryptor(kp.public, GAMMA)
    cts = [peer.encrypt(v) for v in (0.25, -1.5, 2.0)]
    many = plant.prepare_foreign_many(cts, [5, None, 8])
    single = [plant.prepare_foreign(ct, col) for ct, col in zip(cts, [5, None, 8])]
    for a, b in zip(many, single):
        assert (a.ciphertext, a.n_inv, a.column, a.d_col) == (b.ciphertext, b.n_inv,
                                                               b.column, b.d_col)
        assert plant.decrypt_foreign(a) == reference.decrypt(kp, a.ciphertext)
    assert [plant.decrypt_foreign_real(f) for f in many] == pytest.approx([0.25, -1.5, 2.0],
                                                                          abs=1e-14)
    assert plant.prepare_foreign_many([]) == []
    with pytest.raises(ConfigError, match="one column per ciphertext"):
        plant.prepare_foreign_many(cts, [5])
    bad = type(cts[0])(kp.group.p - 1, cts[0].c2)  # −1 is not a QR
    with pytest.raises(CiphertextError):
        plant.prepare_foreign_many([cts[0], bad])
    with pytest.raises(CiphertextError):
        plant.prepare_foreign_many([cts[0], b"not a ciphertext"])  # type: ignore[list-item]
    with pytest.raises(ConfigError, match="column"):
        plant.prepare_foreign_many(cts[:1], [11])


def test_encryptor_batched_refill_distinct_and_decrypts() -> None:
    kp = KeyPair.generate(G2048)
    enc = Encryptor(kp.public, GAMMA, pool_capacity=6)
    assert enc.refill() == 6 and enc.refill() == 0
    cts = [enc.encrypt(v) for v in (1.0, -2.0, 0.5, 3.0, -0.125, 7.0)]
    assert enc.pool_misses == 0 and len({c.c1 for c in cts}) == 6
    assert [enc.encoder.decode_real(reference.decrypt(kp, c)) for c in cts] == \
        pytest.approx([1.0, -2.0, 0.5, 3.0, -0.125, 7.0], abs=1e-14)


def test_joint_controller_pools_no_foreign_randomizers() -> None:
    grp = group128()
    own, peer = KeyPair.generate(grp), KeyPair.generate(grp)
    phi = controller_matrix(SEED_YAW, 0.02)
    a = EncryptedJointController(phi, "leader", own_keypair=own, peer_public_key=peer.public,
                                 xi_bound=np.full(11, 100.0))
    b = EncryptedJointController(phi, "follower", own_keypair=peer, peer_public_key=own.public,
                                 xi_bound=np.full(11, 100.0))
    plant = a._sides.plant
    assert plant.foreign_columns == frozenset(FOREIGN)
    for k in range(5):
        ma, mb = a.outgoing(0.01 * k), b.outgoing(-0.01 * k)
        a.incoming(mb)
        b.incoming(ma)
        oa, ob = a.step(0.01 * k, 0.0, 0.0), b.step(-0.01 * k, 0.0, 0.0)
        assert abs(oa.delta) < 1e-9 and abs(ob.delta) < 1e-9  # shadow plaintext agrees
        a.refill()
        b.refill()
    assert plant.foreign_fallbacks == 0 and plant.pool_misses == 0
    assert a._foreign[5].d_col is not None  # column masks prepared on arrival
