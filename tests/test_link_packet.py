"""Packet layout, payload round trips and sizes, plain and encrypted."""

from __future__ import annotations

import hashlib
import hmac
import struct

import pytest

from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.encryptor import Encryptor
from encbilat.crypto.group import generate_group, get_group
from encbilat.crypto.keys import KeyPair
from encbilat.errors import ConfigError
from encbilat.link import (
    HEADER_BYTES,
    TAG_BYTES,
    DataPayload,
    HeartbeatPayload,
    LinkConfig,
    LinkReceiver,
    LinkSender,
    NodeStateCode,
    PacketType,
    StopReason,
    derive_direction_keys,
    new_link_secret,
    new_session_id,
    packet_length,
    payload_length,
)


def enc_config(group, **kw):
    return LinkConfig(session_id=new_session_id(), mode="encrypted", group=group, **kw)


def plain_config(**kw):
    return LinkConfig(session_id=new_session_id(), mode="plain", **kw)


def test_header_is_39_bytes_and_plain_sizes():
    cfg = plain_config()
    assert HEADER_BYTES == 39 and TAG_BYTES == 32
    assert payload_length(PacketType.DATA, cfg) == 32
    assert payload_length(PacketType.HELLO, cfg) == 37
    assert payload_length(PacketType.KEY_ANNOUNCE, cfg) == 45
    assert payload_length(PacketType.KEY_ACK, cfg) == 4
    assert payload_length(PacketType.HEARTBEAT, cfg) == 1
    assert payload_length(PacketType.STOP, cfg) == 2
    assert packet_length(PacketType.DATA, cfg) == 39 + 32 + 32


def test_encrypted_sizes_follow_the_group():
    g = get_group("ffdhe2048")
    cfg = enc_config(g)
    assert g.byte_length == 256
    assert payload_length(PacketType.DATA, cfg) == 4 * 2 * 256
    assert payload_length(PacketType.HELLO, cfg) == 37 + 4 + 256
    assert packet_length(PacketType.DATA, cfg) == 39 + 2048 + 32


def test_wire_layout_matches_the_documented_table():
    secret = new_link_secret()
    cfg = plain_config()
    tx = LinkSender(secret, cfg, "follower", first_seq=77)
    data = tx.pack_data(1234, [1.0, -2.0, 3.5, 0.25], epoch=0)
    assert len(data) == 103
    assert data[0] == 2  # version (2: N joints per data payload)
    assert data[1] == PacketType.DATA
    assert data[2:18] == cfg.session_id
    assert data[18] == 2  # follower
    assert struct.unpack(">Q", data[19:27])[0] == 77
    assert struct.unpack(">Q", data[27:35])[0] == 1234
    assert struct.unpack(">I", data[35:39])[0] == 0
    assert struct.unpack(">4d", data[39:71]) == (1.0, -2.0, 3.5, 0.25)
    key = derive_direction_keys(secret, cfg.session_id).follower_to_leader
    assert data[71:] == hmac.new(key, data[:71], hashlib.sha256).digest()


def test_sequence_numbers_increase_over_all_types():
    tx = LinkSender(new_link_secret(), plain_config(), "leader")
    seqs = []
    for d in (tx.pack_hello(0), tx.pack_data(0, [0.0] * 4), tx.pack_heartbeat(0),
              tx.pack_stop(0)):
        seqs.append(struct.unpack(">Q", d[19:27])[0])
    assert seqs == [1, 2, 3, 4]
    assert tx.next_seq == 5


def test_plain_round_trip_every_type():
    secret, cfg = new_link_secret(), plain_config()
    tx = LinkSender(secret, cfg, "leader")
    rx = LinkReceiver(secret, cfg, "follower")
    p = rx.accept(tx.pack_hello(0))
    assert p.type == PacketType.HELLO and p.payload.role == "leader"
    assert p.payload.public_key is None and p.payload.group_fingerprint == bytes(32)
    p = rx.accept(tx.pack_data(1, [0.1, 0.2, 0.3, 0.4]))
    assert p.payload == DataPayload((0.1, 0.2, 0.3, 0.4)) and p.step == 1 and p.role == "leader"
    p = rx.accept(tx.pack_heartbeat(2, state=NodeStateCode.SAFE_HOLD))
    assert p.payload == HeartbeatPayload(NodeStateCode.SAFE_HOLD)
    p = rx.accept(tx.pack_key_ack(3, epoch=5))
    assert p.payload.epoch == 5 and p.epoch == 5
    p = rx.accept(tx.pack_stop(4, reason=StopReason.ESTOP))
    assert p.payload.reason == StopReason.ESTOP
    assert rx.accepted == 5 and sum(rx.rejections.values()) == 0


def test_encrypted_round_trip_data_and_keys(group, leader_keys, follower_keys):
    secret, cfg = new_link_secret(), enc_config(group)
    tx = LinkSender(secret, cfg, "leader")
    rx = LinkReceiver(secret, cfg, "follower")
    enc = Encryptor(follower_keys.public, 1e6)
    cts = [enc.encrypt(x) for x in (0.1, -0.2, 0.3, -0.4)]
    p = rx.accept(tx.pack_data(9, cts, epoch=0))
    assert p is not None
    assert all(isinstance(c, Ciphertext) for c in p.payload.values)
    assert list(p.payload.values) == cts

    p = rx.accept(tx.pack_hello(9, public_key=leader_keys.public, epoch=0))
    assert p.payload.public_key == leader_keys.public
    assert p.payload.public_key_bytes == leader_keys.public.to_bytes()

    new = KeyPair.generate(group, epoch=1)
    p = rx.accept(tx.pack_key_announce(10, public_key=new.public, epoch=1, switch_step=50))
    assert p.type == PacketType.KEY_ANNOUNCE
    assert p.payload.public_key == new.public and p.payload.switch_step == 50 and p.epoch == 1


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda tx: tx.pack_data(0, [0.0] * 3), "4 values"),
        (lambda tx: tx.pack_data(0, [float("nan")] * 4), "finite"),
        (lambda tx: tx.pack_data(-1, [0.0] * 4), "step must be an int"),
        (lambda tx: tx.pack_data(0, [0.0] * 4, epoch=2**32), "epoch must be an int"),
        (lambda tx: tx.pack(PacketType.DATA, HeartbeatPayload(), step=0), "needs a DataPayload"),
        (lambda tx: tx.pack_raw(PacketType.STOP, b"\x00", step=0), "must be 2 bytes"),
        (lambda tx: tx.pack_heartbeat(0, state=300), "state must be an int in 0..255"),
        (lambda tx: tx.pack_hello(0, public_key=object()), "plain mode sends no public key"),
    ],
)
def test_sender_refuses_bad_fields(call, match):
    tx = LinkSender(new_link_secret(), plain_config(), "leader")
    with pytest.raises(ConfigError, match=match):
        call(tx)


def test_encrypted_sender_refuses_floats_and_foreign_keys(group):
    cfg = enc_config(group)
    tx = LinkSender(new_link_secret(), cfg, "leader")
    with pytest.raises(ConfigError, match="needs Ciphertext values"):
        tx.pack_data(0, [0.0] * 4)
    other = KeyPair.generate(generate_group(96))
    with pytest.raises(ConfigError, match="session's group"):
        tx.pack_hello(0, public_key=other.public)
    mine = KeyPair.generate(group, epoch=3)
    with pytest.raises(ConfigError, match="epoch 3"):
        tx.pack_hello(0, public_key=mine.public, epoch=0)
    with pytest.raises(ConfigError, match="needs the sender's PublicKey"):
        tx.pack_hello(0)


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"session_id": b"x", "mode": "plain"}, "16 bytes"),
        ({"session_id": bytes(16), "mode": "fast"}, "'plain' or 'encrypted'"),
        ({"session_id": bytes(16), "mode": "encrypted"}, "group is required"),
        ({"session_id": bytes(16), "mode": "plain", "max_age_steps": -1}, "max_age_steps"),
    ],
)
def test_link_config_refuses_bad_values(kw, match):
    with pytest.raises(ConfigError, match=match):
        LinkConfig(**kw)


def test_roles_are_checked():
    with pytest.raises(ConfigError, match="'leader' or 'follower'"):
        LinkSender(new_link_secret(), plain_config(), "boss")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="'leader' or 'follower'"):
        LinkReceiver(new_link_secret(), plain_config(), "boss")  # type: ignore[arg-type]
