"""Impairment layer and UDP proxy: every attack is rejected with the right reason,
the loop keeps running, counts are exposed; seeded runs are deterministic."""

from __future__ import annotations

import select

import pytest

from encbilat.control.interface import PeerMessage
from encbilat.crypto.encryptor import Encryptor
from encbilat.errors import ConfigError
from encbilat.link import (
    Impairment,
    ImpairmentConfig,
    ImpairmentPipeline,
    ImpairmentProxy,
    InMemoryTransport,
    LinkConfig,
    PeerChannel,
    UdpTransport,
    new_link_secret,
    new_session_id,
)


def msgs_plain(k):
    return {"yaw": PeerMessage(0.01 * k, 0.0), "pitch": PeerMessage(-0.01 * k, 0.1)}


class Rig:
    """Leader -> follower over an in-memory pair, impaired on the follower's side."""

    def __init__(self, mode="plain", group=None, keys=None, max_age=4, **impair):
        self.secret = new_link_secret()
        self.cfg = LinkConfig(session_id=new_session_id(), mode=mode, group=group,
                              max_age_steps=max_age)
        a, b = InMemoryTransport.pair()
        self.impair = Impairment(b, seed=impair.pop("seed", 7), group=group, **impair)
        pk = (lambda r: keys[r].public) if keys else (lambda r: None)
        self.leader = PeerChannel(a, secret=self.secret, config=self.cfg, role="leader",
                                  public_key=pk("leader"))
        self.follower = PeerChannel(self.impair, secret=self.secret, config=self.cfg,
                                    role="follower", public_key=pk("follower"))
        self.enc = Encryptor(keys["follower"].public, 1e6) if keys else None

    def msgs(self, k):
        if self.enc is None:
            return msgs_plain(k)
        e = self.enc
        return {"yaw": PeerMessage(e.encrypt(0.01 * k), e.encrypt(0.0)),
                "pitch": PeerMessage(e.encrypt(-0.01 * k), e.encrypt(0.1))}

    def run(self, steps, *, flush=False):
        """Lock-step loop on the follower side; returns the steps delivered.

        Every delivered message must be exactly what the leader sent for that step.
        """
        got = []
        sent = {}

        def drain():
            while (r := self.follower.recv()) is not None:
                step, msgs = r
                assert msgs == sent[step]
                got.append(step)

        for k in range(steps):
            sent[k] = self.msgs(k)
            self.leader.send(k, sent[k])
            self.follower.receiver.current_step = k
            self.impair.tick()
            drain()
        if flush:
            self.impair.flush()
            drain()
        return got


def rejected(rig):
    return {k: v for k, v in rig.follower.rejections.items() if v}


def test_clean_link_delivers_everything():
    rig = Rig()
    assert rig.run(50) == list(range(50))
    assert rejected(rig) == {}


def test_loss_is_counted_and_loop_continues():
    rig = Rig(loss=0.3)
    got = rig.run(200)
    lost = rig.impair.events["lost"]
    assert 0 < lost < 200 and len(got) == 200 - lost
    assert got == sorted(got) and rejected(rig) == {}


def test_bitflip_rejected_mac():
    rig = Rig(bitflip=0.25)
    got = rig.run(200)
    flips = rig.impair.events["bitflip"]
    assert flips > 0
    assert rejected(rig) == {"mac": flips}
    assert len(got) == 200 - flips


def test_bitflip_anywhere_never_accepted():
    rig = Rig(bitflip=1.0, bitflip_region="any")
    assert rig.run(300) == []
    reasons = rejected(rig)
    assert sum(reasons.values()) == 300
    assert set(reasons) <= {"version", "type", "length", "session", "mac"}
    assert reasons["mac"] > 200  # most bits lie in the MAC-covered body


def test_duplicates_rejected_replay():
    rig = Rig(duplicate=0.3)
    got = rig.run(200)
    dups = rig.impair.events["duplicated"]
    assert dups > 0 and rejected(rig) == {"replay": dups}
    assert got == list(range(200))


def test_replayed_packets_rejected_replay():
    rig = Rig(replay=0.3, replay_depth=8, max_age=1000)
    got = rig.run(200)
    replays = rig.impair.events["replayed"]
    assert replays > 0 and rejected(rig) == {"replay": replays}
    assert got == list(range(200))


def test_forged_packets_rejected_mac():
    rig = Rig(forge=0.3)
    got = rig.run(200)
    forged = rig.impair.events["forged"]
    assert forged > 0 and rejected(rig) == {"mac": forged}
    assert got == list(range(200))


def test_reordered_within_age_is_accepted_beyond_is_stale():
    # depth 2 < max age 4: late packets are still fresh and delivered out of order
    rig = Rig(reorder=0.2, reorder_depth=2, max_age=4)
    got = rig.run(200, flush=True)
    assert rig.impair.events["reordered"] > 0
    assert sorted(got) == list(range(200)) and got != list(range(200))
    assert rejected(rig) == {}
    # depth 5 > max age 2: every reordered packet arrives stale
    rig = Rig(reorder=0.2, reorder_depth=5, max_age=2)
    got = rig.run(200, flush=True)
    stale = rejected(rig).get("stale", 0)
    held = rig.impair.events["reordered"]
    assert stale > 0 and rejected(rig) == {"stale": stale}
    assert stale + len(got) == 200 and stale <= held


def test_delay_steps_and_stale():
    rig = Rig(delay_steps=2, max_age=4)
    got = rig.run(50)
    assert got == list(range(48))  # the last two are still in flight
    assert rejected(rig) == {}
    rig = Rig(delay_steps=6, max_age=4)
    rig.run(50)
    assert rejected(rig) == {"stale": 44}


def test_jitter_with_fake_clock_is_deterministic():
    def run(seed):
        now = [0.0]
        a, b = InMemoryTransport.pair()
        imp = Impairment(b, seed=seed, delay_s=0.010, jitter_s=0.020, clock=lambda: now[0])
        order = []
        for i in range(100):
            a.send(i.to_bytes(2, "big"))
            now[0] += 0.005
            while (d := imp.recv()) is not None:
                order.append(int.from_bytes(d, "big"))
        now[0] += 1.0
        while (d := imp.recv()) is not None:
            order.append(int.from_bytes(d, "big"))
        return order

    first = run(3)
    assert sorted(first) == list(range(100)) and first != list(range(100))
    assert run(3) == first
    assert run(4) != first


def test_seeded_runs_are_identical():
    def run():
        rig = Rig(loss=0.1, duplicate=0.1, bitflip=0.1, forge=0.1, replay=0.1, reorder=0.1,
                  seed=42)
        got = rig.run(150)
        return got, dict(rig.impair.events), dict(rig.follower.rejections)

    assert run() == run()


def test_encrypted_scale_c2_rejected_mac_and_data_validated(group, keys):
    rig = Rig(mode="encrypted", group=group, keys=keys, scale_c2=0.3)
    got = rig.run(60)
    scaled = rig.impair.events["scale_c2"]
    assert scaled > 0 and rejected(rig) == {"mac": scaled}
    assert len(got) == 60 - scaled


def test_encrypted_everything_at_once(group, keys):
    rig = Rig(mode="encrypted", group=group, keys=keys, seed=11, loss=0.05, duplicate=0.1,
              bitflip=0.1, scale_c2=0.1, forge=0.1, replay=0.1, reorder=0.1, reorder_depth=1)
    got = rig.run(120)
    ev = rig.impair.events
    rej = rejected(rig)
    assert set(rej) <= {"mac", "replay", "stale"}
    # every tampered datagram fails the MAC (duplicated/replayed copies of tampered
    # datagrams fail it too); run() checked that all delivered messages are authentic
    assert rej["mac"] >= ev["bitflip"] + ev["scale_c2"] + ev["forged"]
    assert rej["replay"] >= 1
    assert len(set(got)) == len(got)  # nothing delivered twice
    assert len(got) > 60
    ch = rig.follower
    assert ch.receiver.accepted == len(got)


def test_impairment_send_direction():
    a, b = InMemoryTransport.pair()
    tx = Impairment(a, seed=1, direction="send", delay_steps=1, duplicate=1.0)
    tx.send(b"x")
    assert b.recv() is None
    tx.tick()
    assert [b.recv(), b.recv(), b.recv()] == [b"x", b"x", None]


def test_flush_releases_held_packets():
    a, b = InMemoryTransport.pair()
    imp = Impairment(b, seed=1, reorder=1.0, delay_steps=3)
    a.send(b"1")
    a.send(b"2")
    assert imp.recv() is None
    imp.flush()
    assert {imp.recv(), imp.recv()} == {b"1", b"2"}


def test_queue_is_bounded():
    pipe = ImpairmentPipeline(ImpairmentConfig(delay_steps=10, max_queue=5))
    for i in range(8):
        pipe.push(bytes([i]), 0)
    assert pipe.in_flight() == 5 and pipe.events["overflow"] == 3


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"loss": 1.5}, "probability"),
        ({"delay_steps": -1}, "int >= 0"),
        ({"delay_steps": 1, "delay_s": 0.1}, "not both"),
        ({"scale_c2": 0.5}, "needs the session's group"),
        ({"bogus": 1}, "unknown impairment option"),
    ],
)
def test_impairment_config_errors(kw, match):
    a, _ = InMemoryTransport.pair()
    with pytest.raises(ConfigError, match=match):
        Impairment(a, **kw)


def _wait(ch, timeout=2.0):
    got = ch.recv()
    while got is None:
        r, _, _ = select.select([ch.transport.fileno()], [], [], timeout)
        if not r:
            return None
        got = ch.recv()
    return got


@pytest.mark.parametrize("host", ["127.0.0.1", "::1"])
def test_udp_proxy_tampering_rejected(host):
    secret = new_link_secret()
    cfg = LinkConfig(session_id=new_session_id(), mode="plain", max_age_steps=10**6)
    follower_t = UdpTransport((host, 0))
    impair = ImpairmentConfig(seed=5, duplicate=1.0, forge=1.0)
    with ImpairmentProxy((host, 0), follower_t.local_address, impair,
                         directions="forward", max_seconds=30) as proxy:
        leader_t = UdpTransport((host, 0), peer=proxy.address)
        follower_t.peer = proxy.address
        leader = PeerChannel(leader_t, secret=secret, config=cfg, role="leader")
        follower = PeerChannel(follower_t, secret=secret, config=cfg, role="follower")
        try:
            for k in range(10):
                leader.send(k, msgs_plain(k))
                step, _ = _wait(follower)
                assert step == k
                # backward direction is clean
                follower.send(k, msgs_plain(k))
                assert _wait(leader)[0] == k
            # drain: each forwarded packet came with one duplicate and one forgery
            for _ in range(100):
                if sum(follower.rejections.values()) >= 20:
                    break
                select.select([follower_t.fileno()], [], [], 0.1)
                assert follower.recv() is None
            assert dict(follower.rejections) == {"replay": 10, "mac": 10}
            assert sum(leader.rejections.values()) == 0
            assert proxy.forward.events["forged"] == 10
        finally:
            leader.close()
            follower.close()
    assert not proxy.running


def test_udp_proxy_stops_by_itself():
    target = UdpTransport(("127.0.0.1", 0))
    proxy = ImpairmentProxy(("127.0.0.1", 0), target.local_address, max_seconds=0.05)
    proxy._thread.join(5)
    assert not proxy.running
    proxy.close()
    target.close()


def test_udp_proxy_refuses_step_delays():
    with pytest.raises(ConfigError, match="wall time"):
        ImpairmentProxy(("127.0.0.1", 0), ("127.0.0.1", 9), ImpairmentConfig(delay_steps=1))


def test_jitter_alias_follows_the_delay_unit():
    a, _ = InMemoryTransport.pair()
    assert Impairment(a, delay_steps=1, jitter=2).config.jitter_steps == 2
    assert Impairment(a, delay_s=0.01, jitter=0.005).config.jitter_s == 0.005
