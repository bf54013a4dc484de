"""Key rotation (new key, same group, epochs) and dynamic keys (Teranishi update)."""

from __future__ import annotations

import pickle
import threading

import numpy as np
import pytest

from encbilat.crypto import (
    ControllerSide,
    Encoder,
    EncryptedMatrix,
    KeyPair,
    PlantSide,
    dynamic,
    reference,
)
from encbilat.errors import ConfigError, KeyEpochError
from tests._crypto_fixtures import GAMMA, XI_BOUND, group, seed_like_phi, seed_like_xi


def _plant(kp: KeyPair, phi: np.ndarray, **kw) -> PlantSide:
    return PlantSide(kp, phi, gamma_c=GAMMA, gamma_p=GAMMA, xi_bound=XI_BOUND, **kw)


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_rotation_same_group_new_epoch(name: str) -> None:
    rng = np.random.default_rng(3)
    phi = seed_like_phi(rng)
    grp = group(name)
    kp0 = KeyPair.generate(grp)
    old = _plant(kp0, phi)
    ctrl_old = ControllerSide(old.encrypted_matrix())
    box: dict[str, PlantSide] = {}

    def build() -> None:  # rotation: built in the background while the old one runs
        box["new"] = _plant(KeyPair.generate(grp, epoch=kp0.epoch + 1), phi)

    th = threading.Thread(target=build)
    th.start()
    for _ in range(5):
        xi = seed_like_xi(rng)
        np.testing.assert_allclose(old.decrypt_sum(ctrl_old.multiply(old.encrypt_inputs(xi))),
                                   phi @ xi, rtol=0, atol=1e-12)
        old.refill()
    th.join()
    new = box["new"]
    assert new.group is grp or new.group.p == grp.p  # never new primes
    assert new.epoch == 1 and new.encrypted_matrix().epoch == 1
    assert new.public_key.fingerprint != old.public_key.fingerprint
    ctrl_new = ControllerSide(EncryptedMatrix.from_bytes(new.encrypted_matrix().to_bytes()))
    xi = seed_like_xi(rng)
    prods = ctrl_new.multiply(new.encrypt_inputs(xi))
    np.testing.assert_allclose(new.decrypt_sum(prods), phi @ xi, rtol=0, atol=1e-12)
    with pytest.raises(KeyEpochError, match="epoch 1"):
        old.encrypt_inputs(xi)
        old.decrypt_sum(prods)
    # the old key does not decrypt the new key's ciphertexts
    enc_c = Encoder(grp, GAMMA)
    m = enc_c.encode(1.5)
    ct_new = reference.encrypt(new.public_key, m)
    kp1_ref = reference.decrypt(kp0, ct_new)
    assert kp1_ref != m


def test_dynamic_key_update_ciphertext() -> None:
    grp = group("ffdhe2048")
    kp = KeyPair.generate(grp)
    enc = Encoder(grp, GAMMA)
    msgs = [enc.encode(v) for v in (0.25, -3.0, 0.0, 1e-9)]
    cts = [reference.encrypt(kp.public, m) for m in msgs]
    kp2, upd = dynamic.update_key(kp)
    assert kp2.epoch == kp.epoch + 1 and kp2.group is grp
    assert kp2.public.h == kp.public.h * pow(grp.g, upd._t, grp.p) % grp.p
    for ct, m in zip(cts, msgs):
        ct2 = dynamic.update_ciphertext(ct, upd, kp2.public)
        assert ct2 != ct and ct2.c1 != ct.c1  # re-randomized
        assert grp.is_element(ct2.c1) and grp.is_element(ct2.c2)
        assert reference.decrypt(kp2, ct2) == reference.decrypt(kp, ct) == m
        assert reference.decrypt(kp, ct2) != m  # the old key no longer decrypts
    # chains of updates
    kp3, upd2 = dynamic.update_key(kp2, t=12345)
    ct3 = dynamic.update_ciphertext(dynamic.update_ciphertext(cts[0], upd, kp2.public),
                                    upd2, kp3.public)
    assert reference.decrypt(kp3, ct3) == msgs[0]
    with pytest.raises(KeyEpochError):
        dynamic.update_ciphertext(cts[0], upd, kp3.public)
    assert "hidden" in repr(upd) and str(int(upd._t)) not in repr(upd)
    with pytest.raises(TypeError):
        pickle.dumps(upd)


def test_dynamic_update_of_encrypted_matrix_adopted_by_plant() -> None:
    rng = np.random.default_rng(4)
    phi = seed_like_phi(rng)
    grp = group("safe-128")
    kp = KeyPair.generate(grp)
    plant = _plant(kp, phi)
    kp2, upd = dynamic.update_key(kp)
    em2 = dynamic.update_encrypted_matrix(plant.encrypted_matrix(), upd)
    assert em2.epoch == 1 and em2.public_key == kp2.public
    plant2 = _plant(kp2, phi, encrypted_phi=em2)
    assert plant2.encrypted_matrix().ciphertexts == em2.ciphertexts
    ctrl = ControllerSide(EncryptedMatrix.from_bytes(em2.to_bytes()))
    xi = seed_like_xi(rng)
    np.testing.assert_allclose(plant2.decrypt_sum(ctrl.multiply(plant2.encrypt_inputs(xi))),
                               phi @ xi, rtol=0, atol=1e-12)
    # adopting a matrix under the wrong key, or for another Φ, is refused
    with pytest.raises(ConfigError, match="key"):
        _plant(KeyPair.generate(grp), phi, encrypted_phi=em2)
    with pytest.raises(ConfigError, match="decrypt"):
        _plant(kp2, np.where(phi != 0, phi * 2.0, 0.0), encrypted_phi=em2)
    with pytest.raises(KeyEpochError):
        dynamic.update_encrypted_matrix(em2, upd)


def test_foreign_value_moved_across_rotation_as_same_integer() -> None:
    """Grace window: a peer value under the old key is re-encrypted under the new key."""
    rng = np.random.default_rng(6)
    phi = seed_like_phi(rng)
    grp = group("safe-128")
    kp0 = KeyPair.generate(grp)
    old, new = _plant(kp0, phi), _plant(KeyPair.generate(grp, epoch=1), phi)
    xi = seed_like_xi(rng)
    peer_ct = reference.encrypt(kp0.public, old.encoder_p.encode(xi[5]))
    fi_old = old.prepare_foreign(peer_ct)
    m = old.decrypt_foreign(fi_old)
    assert abs(old.decrypt_foreign_real(fi_old) - xi[5]) < 1e-15
    fi_new = new.prepare_own_int(m)
    assert new.decrypt_foreign(fi_new) == m
    with pytest.raises(KeyEpochError):
        new.decrypt_foreign(fi_old)
    ctrl = ControllerSide(new.encrypted_matrix())
    psi = new.decrypt_sum(ctrl.multiply(new.encrypt_inputs(xi, {5: fi_new})))
    np.testing.assert_allclose(psi, phi @ xi, rtol=0, atol=1e-12)
