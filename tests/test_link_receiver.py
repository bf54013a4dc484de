"""The receive path: every rejection reason, in order, counted; never raises."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from encbilat.crypto.encryptor import Encryptor
from encbilat.crypto.group import generate_group
from encbilat.crypto.keys import KeyPair
from encbilat.link import (
    HEADER_BYTES,
    REJECTION_REASONS,
    LinkConfig,
    LinkReceiver,
    LinkSender,
    PacketType,
    ReplayWindow,
    derive_direction_keys,
    new_link_secret,
    new_session_id,
)
from encbilat.link.sender import compute_tag


@pytest.fixture(scope="module")
def encryptor(follower_keys):
    return Encryptor(follower_keys.public, 1e6)


class Link:
    """A leader sender and a follower receiver of one session."""

    def __init__(self, config, secret=None):
        self.secret = secret or new_link_secret()
        self.config = config
        self.tx = LinkSender(self.secret, config, "leader")
        self.rx = LinkReceiver(self.secret, config, "follower")
        self.reasons = []
        self.rx.on_reject = self.reasons.append


def plain_link(**kw):
    return Link(LinkConfig(session_id=new_session_id(), mode="plain", **kw))


def enc_link(group, **kw):
    return Link(LinkConfig(session_id=new_session_id(), mode="encrypted", group=group, **kw))


def only(rx, reason):
    assert {k: v for k, v in rx.rejections.items() if v} == {reason: 1}


def test_reasons_are_the_documented_set():
    assert set(REJECTION_REASONS) == {
        "length", "version", "type", "session", "mac", "role", "replay", "stale",
        "ciphertext", "epoch",
    }


@pytest.mark.parametrize("n", [0, 1, 10, 70, 102, 104, 5000])
def test_wrong_length_rejected(n):
    link = plain_link()
    data = link.tx.pack_data(0, [0.0] * 4)
    bad = (data * 60)[:n]
    assert link.rx.accept(bad) is None
    only(link.rx, "length")


def test_not_bytes_rejected_as_length():
    link = plain_link()
    assert link.rx.accept("hello") is None  # type: ignore[arg-type]
    assert link.rx.accept(None) is None  # type: ignore[arg-type]
    assert link.rx.rejections["length"] == 2


def test_version_type_session_rejected_before_mac():
    link = plain_link()
    data = bytearray(link.tx.pack_data(0, [0.0] * 4))
    v = bytearray(data)
    v[0] = 1  # the old two-joint wire format
    assert link.rx.accept(bytes(v)) is None
    t = bytearray(data)
    t[1] = 99
    assert link.rx.accept(bytes(t)) is None
    s = bytearray(data)
    s[5] ^= 0x40
    assert link.rx.accept(bytes(s)) is None
    assert link.reasons == ["version", "type", "session"]


def test_other_session_with_same_secret_rejected():
    link = plain_link()
    other = LinkConfig(session_id=new_session_id(), mode="plain")
    tx2 = LinkSender(link.secret, other, "leader")
    assert link.rx.accept(tx2.pack_data(0, [0.0] * 4)) is None
    only(link.rx, "session")


def test_type_with_other_length_rejected_as_length():
    link = plain_link()
    data = bytearray(link.tx.pack_heartbeat(0))
    data[1] = PacketType.DATA
    assert link.rx.accept(bytes(data)) is None
    only(link.rx, "length")


@pytest.mark.parametrize("offset", [18, 19, 30, 36, 40, 70, 71, 102])
def test_any_flipped_bit_after_session_id_fails_mac(offset):
    link = plain_link()
    data = bytearray(link.tx.pack_data(3, [0.5, 0.5, 0.5, 0.5]))
    data[offset] ^= 0x01
    assert link.rx.accept(bytes(data)) is None
    only(link.rx, "mac")


def test_wrong_secret_fails_mac():
    link = plain_link()
    tx2 = LinkSender(new_link_secret(), link.config, "leader")
    assert link.rx.accept(tx2.pack_data(0, [0.0] * 4)) is None
    only(link.rx, "mac")


def test_reflection_fails_mac():
    """A packet leader->follower fed back to the leader does not verify."""
    secret = new_link_secret()
    cfg = LinkConfig(session_id=new_session_id(), mode="plain")
    leader_tx = LinkSender(secret, cfg, "leader")
    leader_rx = LinkReceiver(secret, cfg, "leader")
    follower_rx = LinkReceiver(secret, cfg, "follower")
    data = leader_tx.pack_data(0, [0.0] * 4)
    assert follower_rx.accept(data) is not None
    assert leader_rx.accept(data) is None
    only(leader_rx, "mac")


def test_authenticated_wrong_role_rejected_as_role():
    # Whoever holds the leader->follower key but claims to be the follower.
    link = plain_link()
    data = bytearray(link.tx.pack_data(0, [0.0] * 4))
    data[18] = 2
    key = derive_direction_keys(link.secret, link.config.session_id).leader_to_follower
    body = bytes(data[:-32])
    forged = body + compute_tag(key, body)
    assert link.rx.accept(forged) is None
    only(link.rx, "role")


def test_duplicate_is_replay_and_window_allows_reordering():
    link = plain_link(max_age_steps=1000)
    packets = [link.tx.pack_data(k, [float(k)] * 4) for k in range(100)]
    assert link.rx.accept(packets[5]) is not None
    assert link.rx.accept(packets[5]) is None  # duplicate
    assert link.rx.accept(packets[3]) is not None  # reordered, inside the window
    assert link.rx.accept(packets[99]) is not None
    assert link.rx.accept(packets[40]) is not None  # 59 behind: still inside
    assert link.rx.accept(packets[30]) is None  # 69 behind: outside the 64-window
    assert link.reasons == ["replay", "replay"]


def test_stale_relative_to_newest_step_and_own_step():
    link = plain_link(max_age_steps=2)
    late = link.tx.pack_data(10, [0.0] * 4)
    ok = link.tx.pack_data(12, [0.0] * 4)
    older = link.tx.pack_data(9, [0.0] * 4)
    assert link.rx.accept(ok) is not None
    assert link.rx.accept(late) is not None  # 12 - 2 = 10: still fresh
    assert link.rx.accept(older) is None
    assert link.reasons == ["stale"]
    link.rx.current_step = 20
    assert link.rx.accept(link.tx.pack_data(17, [0.0] * 4)) is None
    assert link.rx.accept(link.tx.pack_data(18, [0.0] * 4)) is not None
    assert link.rx.rejections["stale"] == 2
    assert link.rx.highest_step == 18


def test_encrypted_data_validated_as_ciphertexts(group, encryptor):
    link = enc_link(group)
    cts = [encryptor.encrypt(0.25) for _ in range(4)]
    n = group.byte_length
    body = b"".join(c.to_bytes(group) for c in cts)
    p = int(group.p)

    def with_c2(i, value):
        off = i * 2 * n + n
        return body[:off] + value.to_bytes(n, "big") + body[off + n :]

    # correctly MACed, c2 replaced by a non-residue (-1 = p - 1, since p = 3 mod 4)
    assert link.rx.accept(link.tx.pack_raw(PacketType.DATA, with_c2(2, p - 1), step=0)) is None
    # out of range: 0 and >= p
    assert link.rx.accept(link.tx.pack_raw(PacketType.DATA, with_c2(0, 0), step=0)) is None
    assert link.rx.accept(link.tx.pack_raw(PacketType.DATA, with_c2(3, p), step=0)) is None
    assert link.reasons == ["ciphertext"] * 3
    assert link.rx.accept(link.tx.pack_raw(PacketType.DATA, body, step=0)) is not None


def test_scaled_c2_without_the_key_fails_mac(group, encryptor):
    link = enc_link(group)
    data = link.tx.pack_data(0, [encryptor.encrypt(0.1) for _ in range(4)])
    n = group.byte_length
    off = HEADER_BYTES + n  # c2 of the first ciphertext
    c2 = int.from_bytes(data[off : off + n], "big") * 4 % int(group.p)  # still a QR
    tampered = data[:off] + c2.to_bytes(n, "big") + data[off + n :]
    assert group.is_element(c2)
    assert link.rx.accept(tampered) is None
    only(link.rx, "mac")


def test_invalid_public_key_and_foreign_group(group):
    link = enc_link(group)
    n = group.byte_length
    fp = link.config.fingerprint
    bad_h = (int(group.p) - 1).to_bytes(n, "big")
    body = struct.pack(">BI", 1, 0) + fp + struct.pack(">I", 0) + bad_h
    assert link.rx.accept(link.tx.pack_raw(PacketType.HELLO, body, step=0)) is None
    wrong_fp = struct.pack(">BI", 1, 0) + bytes(32) + struct.pack(">I", 0) + bad_h
    assert link.rx.accept(link.tx.pack_raw(PacketType.HELLO, wrong_fp, step=0)) is None
    kp = KeyPair.generate(group, epoch=4)
    mismatched = struct.pack(">BI", 1, 3) + fp + kp.public.to_bytes()
    assert link.rx.accept(link.tx.pack_raw(PacketType.HELLO, mismatched, step=0, epoch=3)) is None
    assert link.reasons == ["ciphertext", "session", "epoch"]


def test_plain_non_finite_rejected():
    link = plain_link()
    body = struct.pack(">4d", 0.0, float("inf"), 0.0, 0.0)
    assert link.rx.accept(link.tx.pack_raw(PacketType.DATA, body, step=0)) is None
    only(link.rx, "ciphertext")


def test_epoch_must_be_valid_for_data_only(group, encryptor):
    link = enc_link(group)
    cts = [encryptor.encrypt(0.0) for _ in range(4)]
    assert link.rx.accept(link.tx.pack_data(0, cts, epoch=1)) is None
    only(link.rx, "epoch")
    link.rx.set_valid_epochs({0, 1})
    assert link.rx.accept(link.tx.pack_data(1, cts, epoch=1)) is not None
    link.rx.set_valid_epochs({1})
    assert link.rx.accept(link.tx.pack_data(2, cts, epoch=0)) is None
    # key-ack / heartbeat epochs are not checked against this side's key
    assert link.rx.accept(link.tx.pack_key_ack(3, epoch=7)) is not None
    assert link.rx.accept(link.tx.pack_heartbeat(3, epoch=9)) is not None
    assert link.rx.rejections["epoch"] == 2


def test_checks_run_in_documented_order():
    # A reflected (wrong key) + replayed + stale packet counts as "mac" only once.
    link = plain_link(max_age_steps=0)
    data = link.tx.pack_data(0, [0.0] * 4)
    other = LinkReceiver(link.secret, link.config, "leader")
    assert other.accept(data) is None and other.accept(data) is None
    assert dict(other.rejections) == {"mac": 2}
    # replay before stale: a duplicate of a now-stale packet is a replay
    assert link.rx.accept(data) is not None
    assert link.rx.accept(link.tx.pack_data(5, [0.0] * 4)) is not None
    assert link.rx.accept(data) is None
    assert link.reasons == ["replay"]


def test_faulty_reject_hook_does_not_crash():
    link = plain_link()

    def boom(reason):
        raise RuntimeError("hook failed")

    link.rx.on_reject = boom
    assert link.rx.accept(b"junk") is None
    assert link.rx.rejections["length"] == 1
    assert link.rx.stats()["length"] == 1 and link.rx.stats()["accepted"] == 0


def test_replay_window_unit():
    w = ReplayWindow(64)
    assert not w.is_fresh(0)
    assert w.check_and_commit(1)
    assert w.check_and_commit(65)
    assert not w.check_and_commit(1)  # 64 behind: outside
    assert w.check_and_commit(2)  # 63 behind: inside and unseen
    assert not w.check_and_commit(2)
    assert w.check_and_commit(1000)
    assert not w.check_and_commit(65)
    assert w.highest == 1000


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_accept_never_raises_on_random_bytes(data):
    rx = _HYP_RX
    assert rx.accept(data) is None


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 102), st.integers(1, 255), st.binary(max_size=8))
def test_accept_never_raises_on_mutated_packets(pos, xor, tail):
    link = plain_link()
    data = bytearray(link.tx.pack_data(1, [0.1, 0.2, 0.3, 0.4]))
    data[pos] ^= xor
    assert link.rx.accept(bytes(data)) is None
    assert link.rx.accept(bytes(data) + tail) is None or tail == b""
    assert sum(link.rx.rejections.values()) >= 1


@settings(max_examples=150, deadline=None)
@given(st.binary(min_size=0, max_size=3000), st.sampled_from(list(PacketType)))
def test_encrypted_accept_never_raises_on_random_payloads(body, ptype):
    # Random payloads of the right length, correctly MACed: only validation stands.
    tx, rx, cfg = _HYP_ENC
    from encbilat.link import payload_length

    n = payload_length(ptype, cfg)
    raw = (body * (n // max(len(body), 1) + 1))[:n] if body else bytes(n)
    pkt = rx.accept(tx.pack_raw(ptype, raw, step=0))
    assert pkt is None or pkt.type == ptype


_HYP_RX = LinkReceiver(new_link_secret(), LinkConfig(session_id=new_session_id(), mode="plain"),
                       "follower")


def _make_hyp_enc():
    g = generate_group(64)
    cfg = LinkConfig(session_id=new_session_id(), mode="encrypted", group=g, max_age_steps=10**9)
    s = new_link_secret()
    return LinkSender(s, cfg, "leader"), LinkReceiver(s, cfg, "follower"), cfg


_HYP_ENC = _make_hyp_enc()
