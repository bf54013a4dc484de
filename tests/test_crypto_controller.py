"""The encrypted controller product: accuracy, fast vs reference, trust split, overflow."""

from __future__ import annotations

import gc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encbilat.crypto import (
    ControllerSide,
    EncryptedMatrix,
    Encryptor,
    KeyPair,
    PlantSide,
    Products,
    check_overflow,
    reference,
)
from encbilat.crypto.encoding import signed_decode
from encbilat.crypto.keys import PublicKey
from encbilat.errors import (
    CiphertextError,
    ConfigError,
    DecodeBoundError,
    KeyEpochError,
    OverflowRiskError,
)
from tests._crypto_fixtures import GAMMA, XI_BOUND, group, seed_like_phi, seed_like_xi


def _setup(name: str, seed: int = 0, dense: bool = False):
    rng = np.random.default_rng(seed)
    phi = seed_like_phi(rng, dense=dense)
    kp = KeyPair.generate(group(name))
    plant = PlantSide(kp, phi, gamma_c=GAMMA, gamma_p=GAMMA, xi_bound=XI_BOUND)
    ctrl = ControllerSide(EncryptedMatrix.from_bytes(plant.encrypted_matrix().to_bytes()))
    return rng, phi, kp, plant, ctrl


@pytest.fixture(scope="module")
def setup128():
    return _setup("safe-128", 1)


@pytest.fixture(scope="module")
def setup2048():
    return _setup("ffdhe2048", 2)


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_step_matches_plaintext_within_quantization(name: str, setup128, setup2048) -> None:
    rng, phi, _kp, plant, ctrl = setup128 if name == "safe-128" else setup2048
    for _ in range(20 if name == "safe-128" else 5):
        xi = seed_like_xi(rng)
        psi = plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(xi)))
        assert psi.shape == (7,)
        np.testing.assert_allclose(psi, phi @ xi, rtol=0, atol=1e-12)
        # exactness of the integer pipeline: products are Φ̄_ij ξ̄_j with no wrap
        phi_bar = [plant.encoder_c.quantize(phi[i, j]) for i, j in plant._entries]
        xi_bar = [plant.encoder_p.quantize(v) for v in xi]
        expect = tuple(a * xi_bar[j] for a, (_, j) in zip(phi_bar, plant._entries))
        assert plant.last_decoded_ints == expect
        plant.refill()


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_step_hypothesis_128(setup128, seed: int) -> None:
    _, phi, _, plant, ctrl = setup128
    xi = seed_like_xi(np.random.default_rng(seed))
    psi = plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(xi)))
    np.testing.assert_allclose(psi, phi @ xi, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_fast_path_equals_reference_bit_for_bit(name: str, setup128, setup2048) -> None:
    rng, phi, kp, plant, ctrl = setup128 if name == "safe-128" else setup2048
    xi = seed_like_xi(rng)
    prods = ctrl.multiply(plant.encrypt_inputs(xi))
    psi_fast = plant.decrypt_sum(prods)
    fast_ints = plant.last_decoded_ints
    # 1) same products through the textbook decryption of the returned (c1, c2)
    assert tuple(plant.decode_products_reference(prods)) == fast_ints
    # 2) a fully independent reference step: fresh reference encryptions, own products
    grp = kp.group
    ref_phi = [reference.encrypt(kp.public, plant.encoder_c.encode(phi[i, j]))
               for i, j in plant._entries]
    ref_xi = [reference.encrypt(kp.public, plant.encoder_p.encode(v)) for v in xi]
    ref_ints = tuple(
        signed_decode(reference.decrypt(kp, reference.multiply(c, ref_xi[j], grp)), grp)
        for c, (_, j) in zip(ref_phi, plant._entries)
    )
    assert ref_ints == fast_ints
    assert np.array_equal(plant.decrypt_sum_reference(prods), psi_fast)
    plant.refill()


def test_pool_exhaustion_still_correct(setup128) -> None:
    rng, phi, _, plant, ctrl = setup128
    misses = plant.pool_misses
    for _ in range(plant.pool_steps + 3):  # no refill: the pool runs dry
        xi = seed_like_xi(rng)
        np.testing.assert_allclose(plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(xi))),
                                   phi @ xi, rtol=0, atol=1e-12)
    assert plant.pool_misses >= misses + 3 and plant.pool_size == 0
    assert plant.refill() == plant.pool_steps


def test_foreign_inputs(setup2048) -> None:
    """Peer encrypts θ_peer (5) and τ̂_e,peer (8) under our key with its own Encryptor."""
    rng, phi, kp, plant, ctrl = setup2048
    peer = Encryptor(PublicKey.from_bytes(kp.group, kp.public.to_bytes()), GAMMA)
    peer.refill(4)
    xi = seed_like_xi(rng)
    fa = plant.prepare_foreign(peer.encrypt(xi[5]))
    fb = plant.prepare_foreign(peer.encrypt(xi[8]), column=8)
    own = xi.copy()
    own[[5, 8]] = np.nan  # ignored at foreign positions
    enc = plant.encrypt_inputs(own, {5: fa, 8: fb})
    assert enc[5] is fa.ciphertext and enc[8] is fb.ciphertext
    psi = plant.decrypt_sum(ctrl.multiply(enc))
    np.testing.assert_allclose(psi, phi @ xi, rtol=0, atol=1e-12)
    assert tuple(plant.decode_products_reference(ctrl.multiply(enc))) == plant.last_decoded_ints
    with pytest.raises(CiphertextError):
        plant.prepare_foreign(type(fa.ciphertext)(kp.group.p - 1, fa.ciphertext.c2))
    plant.refill()


def test_controller_side_holds_no_secret(setup128) -> None:
    _, _, kp, plant, _ = setup128
    blob = plant.encrypted_matrix().to_bytes()
    ctrl = ControllerSide(EncryptedMatrix.from_bytes(blob))
    secret = int(kp._s)
    seen: set[int] = set()
    stack: list[object] = [ctrl]
    while stack:  # walk everything reachable from the controller side
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, type):
            continue
        seen.add(id(obj))
        assert not isinstance(obj, (KeyPair, PlantSide))
        if isinstance(obj, int) or type(obj).__name__ == "mpz":
            assert int(obj) != secret
        if isinstance(obj, np.ndarray):
            continue
        stack.extend(gc.get_referents(obj))
        for slot in getattr(type(obj), "__slots__", ()):
            if hasattr(obj, slot):
                stack.append(getattr(obj, slot))
    assert len(seen) > 100
    # and it still works with the plant side
    xi = np.zeros(11)
    psi = plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(xi)))
    assert np.all(np.abs(psi) < 1e-13)
    assert secret.to_bytes(16, "big").lstrip(b"\x00") not in blob
    plant.refill()


def test_sparsity_mask_and_serialization(setup128) -> None:
    _, phi, kp, plant, _ = setup128
    em = plant.encrypted_matrix()
    assert np.array_equal(em.mask, phi != 0) and em.nnz == int((phi != 0).sum())
    assert em.epoch == kp.epoch and em.shape == (7, 11)
    back = EncryptedMatrix.from_bytes(em.to_bytes())
    assert back.ciphertexts == em.ciphertexts and back.public_key == em.public_key
    blob = bytearray(em.to_bytes())
    with pytest.raises(CiphertextError, match="expected"):
        EncryptedMatrix.from_bytes(bytes(blob[:-1]))
    n = kp.group.byte_length
    nonres = bytes(blob[: -n]) + int(kp.group.p - 1).to_bytes(n, "big")
    with pytest.raises(CiphertextError, match="quadratic residue"):
        EncryptedMatrix.from_bytes(nonres)
    with pytest.raises(CiphertextError, match="magic"):
        EncryptedMatrix.from_bytes(b"XXXX" + bytes(blob[4:]))


def test_products_bytes_round_trip(setup128) -> None:
    rng, _, kp, plant, ctrl = setup128
    prods = ctrl.multiply(plant.encrypt_inputs(seed_like_xi(rng)))
    back = Products.from_bytes(kp.group, prods.to_bytes(kp.group))
    assert back.c1 == prods.c1 and back.c2 == prods.c2 and back.epoch == prods.epoch
    psi = plant.decrypt_sum(back)
    assert psi.shape == (7,)
    with pytest.raises(CiphertextError, match="bytes"):
        Products.from_bytes(kp.group, prods.to_bytes(kp.group)[:-3])
    plant.refill()


def test_overflow_check_and_refusal() -> None:
    grp = group("safe-128")
    phi = np.zeros((7, 11))
    phi[4, 7] = 2.0
    phi[1, 1] = 0.5
    rep = check_overflow(phi, GAMMA, GAMMA, XI_BOUND, grp)
    assert rep.fits and rep.margin_bits > 10
    big = XI_BOUND.copy()
    big[7] = 1e8
    rep = check_overflow(phi, GAMMA, GAMMA, big, grp)
    assert not rep.fits and rep.worst_entry == (4, 7) and rep.margin_bits < 0
    assert "Φ[4,7]" in rep.message and "margin" in rep.message
    with pytest.raises(OverflowRiskError, match=r"Φ\[4,7\].*margin"):
        rep.raise_if_unsafe()
    with pytest.raises(OverflowRiskError, match="margin"):
        PlantSide(KeyPair.generate(grp), phi, gamma_c=GAMMA, gamma_p=GAMMA, xi_bound=big)
    # the same configuration fits a 2048-bit group by a wide margin
    assert check_overflow(phi, GAMMA, GAMMA, big, group("ffdhe2048")).margin_bits > 1800
    with pytest.raises(ConfigError, match="shape"):
        check_overflow(phi, GAMMA, GAMMA, XI_BOUND[:5], grp)
    # Φ alone too large for the group
    rep = check_overflow(phi * 1e30, GAMMA, GAMMA, XI_BOUND, grp)
    assert not rep.fits and "alone" in rep.message


def test_margin_bits_is_exact_log2() -> None:
    grp = group("safe-128")
    phi = np.zeros((1, 1))
    phi[0, 0] = 1.0
    rep = check_overflow(phi, 2.0**40, 2.0**40, np.array([2.0**30]), grp)
    expect = np.log2(float(grp.q // 2)) - 110.0
    assert rep.fits and abs(rep.margin_bits - expect) < 1e-6


def test_runtime_bound_fault_never_wraps(setup128) -> None:
    rng, _, kp, plant, ctrl = setup128
    xi = seed_like_xi(rng)
    xi[7] = 25.0  # above its declared bound 20
    with pytest.raises(DecodeBoundError, match=r"ξ\[7\]"):
        plant.encrypt_inputs(xi)
    # a peer (or attacker) sends a value far beyond the bound: the product would wrap
    grp = kp.group
    huge = plant.encoder_p.encode_int(int(grp.q // 4))
    fi = plant.prepare_foreign(reference.encrypt(kp.public, huge))
    cols = [j for _, j in plant._entries]
    col = cols[0]
    enc = plant.encrypt_inputs(seed_like_xi(rng), {col: fi})
    with pytest.raises(DecodeBoundError, match="beyond its declared bound"):
        plant.decrypt_sum(ctrl.multiply(enc))
    # tampered product ciphertext: c2 multiplied by a QR
    enc = plant.encrypt_inputs(seed_like_xi(rng))
    prods = ctrl.multiply(enc)
    prods.c2[3] = prods.c2[3] * 4 ** 60 % grp.p
    with pytest.raises(DecodeBoundError):
        plant.decrypt_sum(prods)
    plant.refill()


def test_step_protocol_errors(setup128) -> None:
    rng, _, _, plant, ctrl = setup128
    prods = ctrl.multiply(plant.encrypt_inputs(seed_like_xi(rng)))
    plant.decrypt_sum(prods)
    with pytest.raises(ConfigError, match="encrypt_inputs"):
        plant.decrypt_sum(prods)
    enc = plant.encrypt_inputs(seed_like_xi(rng))
    with pytest.raises(CiphertextError, match="11"):
        ctrl.multiply(enc[:5])
    with pytest.raises(KeyEpochError):
        plant.decrypt_sum(Products(ctrl.multiply(enc).c1, ctrl.multiply(enc).c2, 9))
    with pytest.raises(ConfigError, match="shape"):
        plant.encrypt_inputs(np.zeros(3))
    other = _setup("safe-128", 5)[3]
    with pytest.raises(KeyEpochError, match="prepare_foreign"):
        plant.encrypt_inputs(np.zeros(11), {5: other.prepare_foreign(enc[0])})
    plant.refill()
