"""Issue 9: cross-value randomness from the shared key, pool misses, slice-built rotation.

No timing asserts: these check what the budget work must not change (bit-exact
decryption, never-reused randomizers, counters that count, rotation built in slices
giving the same decoded values).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from encbilat.control import controller_matrix, signal_bounds
from encbilat.control.encrypted import EncryptedJointController
from encbilat.control.interface import PeerMessage
from encbilat.crypto import Encryptor, KeyPair, PlantSide, get_group, reference
from encbilat.crypto.cross import CrossKey
from encbilat.crypto.group import generate_group
from encbilat.errors import ConfigError, DecodeBoundError
from encbilat.plant.arm import DEFAULT_ARM
from encbilat.trial.runner import CONTROLLER_PARAMS

T = 0.01


def _phi_bound(joint: str = "yaw") -> tuple[np.ndarray, np.ndarray]:
    prm = CONTROLLER_PARAMS[joint]
    bound = signal_bounds(prm, T, **DEFAULT_ARM.limits[joint].signal_bound_kwargs(f_max=2.0))
    return controller_matrix(prm, T), bound


def _pair(group, *, pool_steps: int = 4, joint: str = "yaw"):
    phi, bound = _phi_bound(joint)
    kl, kf = KeyPair.generate(group), KeyPair.generate(group)
    lead = EncryptedJointController(phi, "leader", own_keypair=kl, peer_public_key=kf.public,
                                    xi_bound=bound, joint=joint, pool_steps=pool_steps)
    foll = EncryptedJointController(phi, "follower", own_keypair=kf,
                                    peer_public_key=kl.public, xi_bound=bound, joint=joint,
                                    pool_steps=pool_steps)
    return lead, foll, kl, kf


@pytest.fixture(scope="module")
def g128():
    return generate_group(128)


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_fast_unmask_equals_c1_s_path_bit_for_bit(name: str, g128) -> None:
    group = g128 if name == "safe-128" else get_group(name)
    lead, foll, _, kf = _pair(group)
    for k in range(3):
        lead.refill(k)
        msg = lead.outgoing(0.1 + 0.01 * k, k)
        assert msg.step == k
        foll.incoming(msg)
        plant = foll._sides.plant
        fast = foll._foreign
        for col, ct in ((5, msg.theta), (8, msg.tau_e)):
            slow = plant.prepare_foreign(ct, column=col)  # c1^s, variable base
            assert fast[col].n_inv == slow.n_inv
            assert fast[col].d_col == slow.d_col
            assert plant.decrypt_foreign(fast[col]) == plant.decrypt_foreign(slow)
            # an ordinary ElGamal ciphertext: the textbook decryption agrees
            assert reference.decrypt(kf, ct) == plant.decrypt_foreign(slow)
        assert foll._peer_values[0] == pytest.approx(0.1 + 0.01 * k, abs=1e-12)


def test_ciphertext_without_shared_key_fails_to_decode(g128) -> None:
    lead, foll, _, kf = _pair(g128)
    # a sender that knows the follower's PUBLIC key but not the shared secret: fresh r
    outsider = Encryptor(kf.public, 1e16)
    outsider.refill(4)
    forged = PeerMessage(outsider.encrypt(0.1), outsider.encrypt(0.0), kf.public.epoch, 7)
    with pytest.raises(DecodeBoundError, match="shares with its peer"):
        foll.incoming(forged)
    # a node with another key pair (not the leader's) derives another shared key
    stranger = KeyPair.generate(g128)
    phi, bound = _phi_bound()
    other = EncryptedJointController(phi, "leader", own_keypair=stranger,
                                     peer_public_key=kf.public, xi_bound=bound, joint="yaw")
    with pytest.raises(DecodeBoundError):
        foll.incoming(other.outgoing(0.1, 8))
    # the genuine peer still decodes (nothing was consumed by the failures)
    foll.incoming(lead.outgoing(0.2, 9))
    assert foll._peer_values[0] == pytest.approx(0.2, abs=1e-12)
    with pytest.raises(ConfigError, match="step"):
        foll.incoming(PeerMessage(forged.theta, forged.tau_e, kf.public.epoch))


def test_cross_key_is_shared_secret_and_never_reuses(g128) -> None:
    a, b = KeyPair.generate(g128), KeyPair.generate(g128, epoch=2)
    ka = CrossKey.derive(a, b.public, "leader")
    kb = CrossKey.derive(b, a.public, "follower")
    assert ka.epochs == kb.epochs == (0, 2)
    rs = {ka.exponent(d, i, j, c) for d in ("leader", "follower") for i in (-1, 0, 1)
          for j in ("yaw", "pitch") for c in (0, 1)}
    assert len(rs) == 24  # direction, index, joint and column all separate
    assert all(kb.exponent(d, 3, "yaw", 1) == ka.exponent(d, 3, "yaw", 1)
               for d in ("leader", "follower"))
    # another epoch pair (a rotated key) gives other randomizers
    a1 = KeyPair.generate(g128, epoch=1)
    assert CrossKey.derive(a1, b.public, "leader").exponent("leader", 3, "yaw", 1) != \
        ka.exponent("leader", 3, "yaw", 1)
    ka.claim("leader", "yaw", 5)
    ka.claim("leader", "pitch", 5)
    with pytest.raises(ConfigError, match="reused"):
        ka.claim("leader", "yaw", 5)
    assert "hidden" in repr(ka) and str(ka._key) not in repr(ka)
    with pytest.raises(TypeError):
        pickle.dumps(ka)
    # the controller refuses to send twice with one index
    lead, _, _, _ = _pair(g128)
    lead.outgoing(0.0, 4)
    with pytest.raises(ConfigError, match="reused"):
        lead.outgoing(0.0, 4)


def test_pool_miss_counter_counts(g128) -> None:
    phi, bound = _phi_bound()
    kp = KeyPair.generate(g128)
    plant = PlantSide(kp, phi, gamma_c=1e16, gamma_p=1e16, xi_bound=bound, pool_steps=0,
                      foreign_columns=(5, 8))
    assert plant.pool_size == 0
    plant.encrypt_inputs(np.zeros(11))
    plant.encrypt_inputs(np.zeros(11))
    assert plant.pool_misses == 2
    # a pooled plant side does not miss while it is refilled every period
    lead, foll, _, _ = _pair(g128)
    for k in range(5):
        foll.incoming(lead.outgoing(0.01 * k, k))
        lead.incoming(foll.outgoing(0.0, k))
        lead.step(0.0, 0.0, 0.0)
        foll.step(0.0, 0.0, 0.0)
        lead.refill(k + 1)
        foll.refill(k + 1)
    # step 0 comes before any refill: the constructor prepared its cross pair and the
    # randomizers of θ_own and τ̂_e,own (which reuse the cross pair's r)
    assert lead.pool_misses == 0 and foll.pool_misses == 0
    # a shrunk pool misses every step; so does a step whose cross pair was not prepared
    lead0, foll0, _, _ = _pair(g128, pool_steps=0)
    for k in range(3):
        foll0.incoming(lead0.outgoing(0.0, k))
        foll0.step(0.0, 0.0, 0.0)
        foll0.refill(k + 1)
    assert foll0.pool_misses == 3
    lead0.refill(10)
    lead0.outgoing(0.0, 11)  # 10 was prepared, 11 is sent
    assert lead0.pool_misses == 3  # outgoing at steps 1, 2 had no pair (0 had), plus this one


def test_node_counts_pool_misses_and_logs_events(g128) -> None:
    from encbilat.node.loop import RealtimeNode

    node = RealtimeNode.__new__(RealtimeNode)  # only the accounting under test
    from collections import Counter

    from encbilat.node.safety import SafetyMonitor

    node.counters = Counter()
    node.phase_ns = Counter()
    node.monitor = SafetyMonitor(node="follower")
    node.channel = None
    node._k = 3
    node._pool_misses_seen = 0
    node._pool_miss_events = 0
    lead, foll, _, _ = _pair(g128, pool_steps=0)
    node._ctrl = {"yaw": foll}
    node._pooled = [foll]  # what _build_controllers lists with _ctrl
    for k in range(3):
        foll.incoming(lead.outgoing(0.0, k))
        foll.step(0.0, 0.0, 0.0)
        node._k = k
        node._refill(k + 1)
    assert node.counters["pool_misses"] == 3
    events = [e for e in node.monitor.events if e.kind == "pool_miss"]
    assert len(events) == 3 and "inside step" in events[0].detail
    assert node.phase_ns["refill"] > 0


def _drive(lead, foll, k: int, th: float) -> tuple[float, float]:
    ml, mf = lead.outgoing(th, k), foll.outgoing(-th / 2, k)
    foll.incoming(ml)
    lead.incoming(mf)
    out_l = lead.step(th, 0.1 * th, 0.01)
    out_f = foll.step(-th / 2, 0.0, -0.01)
    lead.refill(k + 1)
    foll.refill(k + 1)
    return out_l.current, out_f.current


def _run_slices(gen) -> object:
    n = 0
    while True:
        try:
            next(gen)
            n += 1
        except StopIteration as stop:
            return n, stop.value


def test_slice_built_rotation_gives_bit_identical_decoded_values(g128) -> None:
    """The node's rotation sequence, built in slices, changes no decoded value."""
    ref_l, ref_f, _, _ = _pair(g128)
    rot_l, rot_f, _, _ = _pair(g128)
    group = g128
    events = []
    for k in range(60):
        th = 0.2 * np.sin(0.1 * k)
        if k in (10, 35):  # the leader rotates, then the follower (as in the node)
            side, peer = (rot_l, rot_f) if k == 10 else (rot_f, rot_l)
            kp = KeyPair.generate(group, epoch=side.epoch + 1)
            slices, _ = _run_slices(side.prepare_rotation_steps(kp, chunk=16))
            assert slices > 1  # it was built in slices, not in one go
            peer.note_peer_key(kp.public)  # the announce arrives
            _, handle = _run_slices(peer.prepare_peer_key_steps(kp.public, chunk=16))
            side.switch_own_key()  # at the switch step
            events.append((k, "switched"))
        if k in (13, 38):  # the peer's table is ready a few periods later
            side, peer = (rot_l, rot_f) if k == 13 else (rot_f, rot_l)
            peer.set_peer_key(side.public_key, handle)
        if k in (25, 50):  # after the grace window
            (rot_l if k == 25 else rot_f).retire_old_key()
        assert _drive(ref_l, ref_f, k, th) == _drive(rot_l, rot_f, k, th), k
    assert rot_l.epoch == 1 and rot_f.epoch == 1 and ref_l.epoch == 0
    assert rot_l.peer_epoch == 1 and rot_f.peer_epoch == 1


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_own_theta_and_tau_reuse_the_cross_randomizers(name: str, g128) -> None:
    """θ_own and τ̂_e,own in ξ take the r of the cross values (one g^r for two keys)."""
    from encbilat.control.interface import XI_TAU_OWN, XI_THETA_OWN

    group = g128 if name == "safe-128" else get_group(name)
    lead, foll, kl, _ = _pair(group)
    plant = lead._sides.plant
    assert plant.shared_columns == {XI_THETA_OWN, XI_TAU_OWN}
    assert all(g is None for g in (plant._pool[0][0][XI_THETA_OWN],
                                   plant._pool[0][0][XI_TAU_OWN]))  # not pooled
    seen = []
    real = plant.encrypt_inputs

    def spy(xi, foreign=None, shared=None):
        out = real(xi, foreign, shared)
        seen.append(out)
        return out

    plant.encrypt_inputs = spy
    ref_l, ref_f, _, _ = _pair(group)
    for k in range(4):
        th = 0.1 + 0.02 * k
        msg = lead.outgoing(th, k)
        foll.incoming(msg)
        lead.incoming(foll.outgoing(-th, k))
        ref_f.incoming(ref_l.outgoing(th, k))
        ref_l.incoming(ref_f.outgoing(-th, k))
        out = lead.step(th, 0.0, 0.0)
        ref = ref_l.step(th, 0.0, 0.0)
        foll.step(-th, 0.0, 0.0)
        ref_f.step(-th, 0.0, 0.0)
        assert plant.last_decoded_ints == ref_l._sides.plant.last_decoded_ints  # bit-exact
        assert out.current == ref.current
        enc = seen[-1]
        # the same g^r as this step's cross values (step 0: prepared by the constructor)
        assert enc[XI_THETA_OWN].c1 == msg.theta.c1
        assert enc[XI_TAU_OWN].c1 == msg.tau_e.c1
        # an ordinary ElGamal ciphertext under our key: the secret key decrypts it
        m = reference.decrypt(kl, enc[XI_THETA_OWN])
        assert plant.encoder_p.decode_real(m) == pytest.approx(th, abs=1e-12)
        lead.refill(k + 1)
        foll.refill(k + 1)
        ref_l.refill(k + 1)
        ref_f.refill(k + 1)
    assert lead.pool_misses == 0  # nothing drawn inside a step


def test_shared_randomizers_are_used_once_and_checked(g128) -> None:
    from encbilat.errors import KeyEpochError

    phi, bound = _phi_bound()
    kp, other = KeyPair.generate(g128), KeyPair.generate(g128)
    kw = dict(gamma_c=1e16, gamma_p=1e16, xi_bound=bound, foreign_columns=(5, 8),
              shared_columns=(6, 9))
    plant = PlantSide(kp, phi, **kw)
    plant2 = PlantSide(other, phi, **kw)
    enc = Encryptor(other.public, 1e16, pool_capacity=0)
    rs = [12345, 67890]
    pairs = enc.randomizer_pairs(rs)
    sh = plant.shared_randomizers((6, 9), rs, [g for g, _ in pairs])
    with pytest.raises(KeyEpochError):
        plant2.encrypt_inputs(np.zeros(11), None, sh)  # another plant side's set
    with pytest.raises(ConfigError, match="not shared_columns"):
        plant.shared_randomizers((7,), rs[:1], [pairs[0][0]])
    with pytest.raises(ConfigError, match="declared foreign too"):
        PlantSide(kp, phi, **{**kw, "shared_columns": (5,)})
    before = plant.pool_misses
    out = plant.encrypt_inputs(np.full(11, 0.5), None, sh)
    assert plant.pool_misses == before and out[6].c1 == pairs[0][0]
    assert plant.encoder_p.decode_real(reference.decrypt(kp, out[9])) == pytest.approx(0.5)
