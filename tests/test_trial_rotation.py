"""Lock-step key rotation: both nodes rotate, the decoded currents do not change."""

from __future__ import annotations

import numpy as np
import pytest

from encbilat.control import SEED_YAW, controller_matrix
from encbilat.control.encrypted import EncryptedJointController
from encbilat.crypto import KeyPair, get_group
from encbilat.errors import ConfigError, KeyEpochError
from encbilat.trial import TRIAL_COLUMNS, TrialConfig, memory_pair, run_trial
from encbilat.trial.rotation import LockStepRotation

CURRENTS = ("i_l_yaw", "i_f_yaw", "i_l_pitch", "i_f_pitch")


class _Spy:
    """An in-memory endpoint pair that records (step, epoch per joint) of every send."""

    def __init__(self) -> None:
        self.sent: dict[str, list[tuple[int, dict[str, int]]]] = {"leader": [], "follower": []}

    def __call__(self):
        a, b = memory_pair()
        return self._wrap(a, "leader"), self._wrap(b, "follower")

    def _wrap(self, ep, role):
        spy = self

        class _Ep:
            def send(self, step, msgs):
                spy.sent[role].append((step, {j: m.epoch for j, m in msgs.items()}))
                ep.send(step, msgs)

            def recv(self):
                return ep.recv()

        return _Ep()


@pytest.fixture(scope="module")
def runs():
    group = get_group("safe-128")  # one fresh prime for both runs: same encodings
    base = dict(scenario="free-motion", mode="encrypted", group="safe-128", duration_s=7.2)
    plain = run_trial(TrialConfig(**base), group=group)
    spy = _Spy()
    rotated = run_trial(TrialConfig(**base, rotate_every_steps=100), group=group, endpoints=spy)
    return plain, rotated, spy


def test_rotation_every_100_steps_gives_bit_identical_currents(runs):
    plain, rotated, _ = runs
    assert len(plain.record) == len(rotated.record) == 360  # ≥ 350 steps
    for col in CURRENTS:
        assert np.array_equal(plain.record[col], rotated.record[col]), col
    for col in TRIAL_COLUMNS:
        if not col.startswith("compute_ms"):
            assert np.array_equal(plain.record[col], rotated.record[col], equal_nan=True), col
    # the currents are real signals, not zeros
    assert max(float(np.max(np.abs(plain.record[c]))) for c in CURRENTS) > 0.01


def test_epochs_really_advanced_on_both_nodes(runs):
    plain, rotated, _ = runs
    rec = rotated.record
    steps = np.arange(len(rec))
    for col in ("key_epoch_l", "key_epoch_f"):
        np.testing.assert_array_equal(rec[col], steps // 100)
        assert np.all(plain.record[col] == 0)
    for side in ("leader", "follower"):
        node = rotated.nodes[side]
        assert list(np.unique(node["key_epoch"])) == [0, 1, 2, 3]
    ev = [e for e in rotated.events if e["event"].startswith("key_")]
    switches = [(e["step"], e["side"], e["epoch"]) for e in ev if e["event"] == "key_switch"]
    assert switches == [(k, s, k // 100) for k in (100, 200, 300) for s in ("leader", "follower")]
    handovers = sorted((e["step"], e["side"]) for e in ev if e["event"] == "key_handover")
    assert handovers == sorted((k + 1, s) for k in (100, 200, 300) for s in ("leader", "follower"))
    retired = sorted((e["step"], e["side"], e["epoch"]) for e in ev if e["event"] == "key_retired")
    assert retired == sorted((k + 3, s, k // 100 - 1) for k in (100, 200, 300)
                             for s in ("leader", "follower"))  # fmt: skip
    assert not any(e["event"].startswith("key_") for e in plain.events)


def test_values_in_flight_used_the_grace_path(runs):
    """At the switch step the peer still sends under the old epoch (re-encrypted)."""
    _, _, spy = runs
    for role in ("leader", "follower"):
        by_step = dict(spy.sent[role])
        for k in (100, 200, 300):
            e = k // 100
            assert by_step[k - 1] == {"yaw": e - 1, "pitch": e - 1}
            assert by_step[k] == {"yaw": e - 1, "pitch": e - 1}  # peer not handed the key yet
            assert by_step[k + 1] == {"yaw": e, "pitch": e}


def test_rotation_config_validation():
    with pytest.raises(ConfigError, match="rotate_every_steps"):
        TrialConfig(mode="encrypted", rotate_every_steps=2)
    with pytest.raises(ConfigError, match="rotate_every_steps"):
        TrialConfig(mode="encrypted", rotate_every_steps=10.0)
    with pytest.raises(ConfigError, match="needs mode 'encrypted'"):
        TrialConfig(mode="plain", rotate_every_steps=100)
    cfg = TrialConfig(mode="encrypted", rotate_every_steps=100)
    assert TrialConfig.from_dict(cfg.to_dict()) == cfg


def test_lockstep_rotation_refuses_plain_controllers():
    from encbilat.control.factory import build_side_controllers

    phis = {"yaw": controller_matrix(SEED_YAW, 0.02), "pitch": controller_matrix(SEED_YAW, 0.02)}
    ctrls = {r: build_side_controllers("plain", r, phis) for r in ("leader", "follower")}
    with pytest.raises(ConfigError, match="needs mode 'encrypted'"):
        LockStepRotation(get_group("safe-64"), 100, ctrls)


def _pair(group):
    phi = controller_matrix(SEED_YAW, 0.02)
    kl, kf = KeyPair.generate(group), KeyPair.generate(group)
    bound = np.full(11, 100.0)
    lead = EncryptedJointController(phi, "leader", own_keypair=kl, peer_public_key=kf.public,
                                    gamma_c=1e16, gamma_p=1e16, xi_bound=bound)
    foll = EncryptedJointController(phi, "follower", own_keypair=kf, peer_public_key=kl.public,
                                    gamma_c=1e16, gamma_p=1e16, xi_bound=bound)
    return lead, foll


def test_value_under_retired_epoch_is_refused():
    group = get_group("safe-128")
    lead, foll = _pair(group)
    old_msg = foll.outgoing(0.1)  # under the leader's epoch-0 key
    assert old_msg.epoch == 0
    lead.incoming(old_msg)
    lead.step(0.0, 0.0, 0.0)
    lead.prepare_rotation(KeyPair.generate(group, epoch=1))
    assert lead.switch_own_key() == 1 and lead.epoch == 1
    # during the grace window the old-epoch value is accepted (re-encrypted)
    in_flight = foll.outgoing(0.1)
    lead.incoming(in_flight)
    lead.step(0.0, 0.0, 0.0)
    lead.retire_old_key()
    late = foll.outgoing(0.1)
    assert late.epoch == 0
    with pytest.raises(KeyEpochError, match="epoch 0"):
        lead.incoming(late)
    # once handed the new key the peer's values are accepted again
    foll.set_peer_key(lead.public_key)
    fresh = foll.outgoing(0.1)
    assert fresh.epoch == 1
    lead.incoming(fresh)
    assert np.isfinite(lead.step(0.0, 0.0, 0.0).current)


def test_rotated_controller_output_identical_to_unrotated():
    """Same inputs, one controller rotated mid-way: bit-identical decoded outputs."""
    group = get_group("safe-128")
    a_l, a_f = _pair(group)
    b_l, b_f = _pair(group)
    rng = np.random.default_rng(1)
    for k in range(12):
        th, w, f = (float(v) for v in rng.uniform(-0.5, 0.5, 3))
        if k == 5:
            b_l.prepare_rotation(KeyPair.generate(group, epoch=1))
            b_l.switch_own_key()
        if k == 6:
            b_f.set_peer_key(b_l.public_key)
        if k == 8:
            b_l.retire_old_key()
        outs = []
        for lead, foll in ((a_l, a_f), (b_l, b_f)):
            lead.incoming(foll.outgoing(th / 2))
            foll.incoming(lead.outgoing(th))
            outs.append((lead.step(th, w, f), foll.step(th / 2, w, f)))
        (al, af), (bl, bf) = outs
        assert (al.current, al.tau_d, al.tau_e) == (bl.current, bl.tau_d, bl.tau_e)
        assert (af.current, af.tau_d, af.tau_e) == (bf.current, bf.tau_d, bf.tau_e)
    assert b_l.epoch == 1 and b_f.peer_epoch == 1 and a_l.epoch == 0
