"""PeerChannel: PeerMessage dicts over packets, handshake, key rotation epochs."""

from __future__ import annotations

import pytest

from encbilat.control.interface import PeerMessage
from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.encryptor import Encryptor
from encbilat.crypto.group import get_group
from encbilat.crypto.keys import KeyPair
from encbilat.errors import ConfigError
from encbilat.link import (
    InMemoryTransport,
    LinkConfig,
    NodeStateCode,
    PacketType,
    PeerChannel,
    StepTransport,
    StopReason,
    new_link_secret,
    new_session_id,
)


def make_pair(mode="plain", group=None, keys=None, **cfg):
    secret = new_link_secret()
    config = LinkConfig(session_id=new_session_id(), mode=mode, group=group, **cfg)
    a, b = InMemoryTransport.pair()
    pk = (lambda r: keys[r].public) if keys else (lambda r: None)
    leader = PeerChannel(a, secret=secret, config=config, role="leader", public_key=pk("leader"))
    follower = PeerChannel(b, secret=secret, config=config, role="follower",
                           public_key=pk("follower"))
    return leader, follower


def enc_msgs(enc, values, epoch=None):
    e = enc.epoch if epoch is None else epoch
    return {
        "yaw": PeerMessage(enc.encrypt(values[0]), enc.encrypt(values[1]), e),
        "pitch": PeerMessage(enc.encrypt(values[2]), enc.encrypt(values[3]), e),
    }


def test_is_a_step_transport():
    leader, _ = make_pair()
    assert isinstance(leader, StepTransport)


def test_plain_lock_step_exchange():
    leader, follower = make_pair()
    for k in range(10):
        leader.send(k, {"yaw": PeerMessage(float(k), 0.5), "pitch": PeerMessage(-1.0, 0.25)})
        follower.send(k, {"yaw": PeerMessage(2.0, 0.0), "pitch": PeerMessage(3.0, 0.0)})
        step, msgs = follower.recv()
        assert step == k and msgs["yaw"] == PeerMessage(float(k), 0.5, 0)
        assert msgs["pitch"] == PeerMessage(-1.0, 0.25, 0)
        assert leader.recv()[1]["pitch"].theta == 3.0
    assert follower.recv() is None


@pytest.mark.parametrize("group_name", ["safe-128", "ffdhe2048"])
def test_encrypted_messages_arrive_as_validated_ciphertexts(group_name, group):
    grp = group if group_name == "safe-128" else get_group(group_name)
    keys = {"leader": KeyPair.generate(grp), "follower": KeyPair.generate(grp)}
    leader, follower = make_pair("encrypted", grp, keys)
    to_follower = Encryptor(keys["follower"].public, 1e6)
    sent = enc_msgs(to_follower, [0.1, -0.2, 0.3, -0.4])
    leader.send(0, sent)
    step, got = follower.recv()
    assert step == 0
    for j in ("yaw", "pitch"):
        assert isinstance(got[j].theta, Ciphertext) and isinstance(got[j].tau_e, Ciphertext)
        assert got[j] == sent[j]
        assert grp.is_element(got[j].theta.c2)


def test_handshake_and_key_rotation(group):
    keys = {"leader": KeyPair.generate(group), "follower": KeyPair.generate(group)}
    leader, follower = make_pair("encrypted", group, keys)
    leader.send_hello(0)
    follower.send_hello(0)
    assert follower.recv() is None and leader.recv() is None  # control packets only
    assert follower.peer_keys[0] == keys["leader"].public
    assert leader.peer_keys[0] == keys["follower"].public
    assert [p.type for p in follower.control] == [PacketType.HELLO]

    # the follower rotates: announces epoch 1, switching at step 5
    new = KeyPair.generate(group, epoch=1)
    follower.set_valid_epochs({0, 1})
    follower.send_key_announce(1, public_key=new.public, epoch=1, switch_step=5)
    assert leader.recv() is None
    assert leader.peer_keys[1] == new.public and leader.peer_switch_steps[1] == 5
    leader.send_key_ack(1, epoch=1)
    assert follower.recv() is None and follower.peer_acked == {1}

    old_enc = Encryptor(keys["follower"].public, 1e6)
    new_enc = Encryptor(leader.peer_keys[1], 1e6)
    leader.send(4, enc_msgs(old_enc, [0.0] * 4))
    assert follower.recv()[1]["yaw"].epoch == 0
    leader.send(5, enc_msgs(new_enc, [0.0] * 4))
    assert follower.recv()[1]["yaw"].epoch == 1
    # grace window over: the old epoch is no longer valid
    follower.set_valid_epochs({1})
    leader.send(6, enc_msgs(old_enc, [0.0] * 4))
    assert follower.recv() is None
    assert follower.rejections["epoch"] == 1


def test_heartbeat_and_stop_are_noted():
    leader, follower = make_pair()
    leader.send_heartbeat(3, state=NodeStateCode.SAFE_HOLD)
    leader.send_stop(4, reason=StopReason.ESTOP)
    leader.send(5, {"yaw": PeerMessage(1.0, 0.0), "pitch": PeerMessage(2.0, 0.0)})
    step, _ = follower.recv()
    assert step == 5
    assert follower.peer_state == NodeStateCode.SAFE_HOLD
    assert follower.peer_stop == StopReason.ESTOP
    assert [p.type for p in follower.control] == [PacketType.HEARTBEAT, PacketType.STOP]


def test_send_refuses_bad_messages(group):
    leader, _ = make_pair()
    with pytest.raises(ConfigError, match="missing \\['pitch'\\]"):
        leader.send(0, {"yaw": PeerMessage(0.0, 0.0)})
    with pytest.raises(ConfigError, match="one key epoch"):
        leader.send(0, {"yaw": PeerMessage(0.0, 0.0, 0), "pitch": PeerMessage(0.0, 0.0, 1)})
    with pytest.raises(ConfigError, match="needs this side's public_key"):
        make_pair("encrypted", group)


def test_garbage_between_packets_is_skipped_and_counted():
    leader, follower = make_pair()
    raw = leader.transport
    raw.send(b"\x00" * 10)
    raw.send(b"\x02\x09" + bytes(101))  # version 2, unknown type 9
    leader.send(0, {"yaw": PeerMessage(1.0, 0.0), "pitch": PeerMessage(2.0, 0.0)})
    assert follower.recv()[0] == 0
    assert follower.rejections["length"] == 1 and follower.rejections["type"] == 1


def test_staleness_uses_own_step_from_send():
    leader, follower = make_pair(max_age_steps=2)
    follower.send(10, {"yaw": PeerMessage(0.0, 0.0), "pitch": PeerMessage(0.0, 0.0)})
    leader.send(7, {"yaw": PeerMessage(0.0, 0.0), "pitch": PeerMessage(0.0, 0.0)})
    leader.send(8, {"yaw": PeerMessage(0.0, 0.0), "pitch": PeerMessage(0.0, 0.0)})
    assert follower.recv()[0] == 8
    assert follower.rejections["stale"] == 1


def test_pair_with_step_delay_follows_send_steps():
    from encbilat.link import ImpairmentConfig

    cfg = LinkConfig(session_id=new_session_id(), mode="plain", max_age_steps=4)
    leader, follower = PeerChannel.pair(
        cfg, follower_impairment=ImpairmentConfig(seed=1, delay_steps=2, duplicate=0.5))
    got = []
    for k in range(30):
        m = {"yaw": PeerMessage(float(k), 0.0), "pitch": PeerMessage(0.0, 0.0)}
        leader.send(k, m)
        follower.send(k, m)
        while (r := follower.recv()) is not None:
            got.append((k, r[0]))
        assert leader.recv()[0] == k  # the other direction is clean
    assert got == [(k, k - 2) for k in range(2, 30)]
    # duplicates delivered so far are replays (the last ones may still be in flight)
    assert 0 < follower.rejections["replay"] <= follower.transport.events["duplicated"]
    assert set(follower.rejections) == {"replay"}

