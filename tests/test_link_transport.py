"""In-memory and UDP transports (real sockets on 127.0.0.1 and ::1)."""

from __future__ import annotations

import select

import pytest

from encbilat.control.interface import PeerMessage
from encbilat.errors import ConfigError
from encbilat.link import (
    DatagramTransport,
    InMemoryTransport,
    LinkConfig,
    PeerChannel,
    UdpTransport,
    new_link_secret,
    new_session_id,
)

LOOPBACKS = ["127.0.0.1", "::1"]


def wait_recv(t, timeout=2.0):
    """recv() with a select-based wait (no sleeps, no timing assertions)."""
    data = t.recv()
    while data is None:
        r, _, _ = select.select([t.fileno()], [], [], timeout)
        if not r:
            return None
        data = t.recv()
    return data


def udp_pair(host):
    a = UdpTransport((host, 0))
    b = UdpTransport((host, 0), peer=a.local_address)
    a.peer = b.local_address
    return a, b


def test_in_memory_pair_is_ordered_and_bidirectional():
    a, b = InMemoryTransport.pair()
    assert isinstance(a, DatagramTransport)
    for i in range(5):
        a.send(bytes([i]))
    b.send(b"back")
    assert [b.recv() for _ in range(6)] == [bytes([i]) for i in range(5)] + [None]
    assert a.recv() == b"back" and a.recv() is None


def test_in_memory_bounded_and_close():
    a, b = InMemoryTransport.pair(maxlen=3)
    for i in range(5):
        a.send(bytes([i]))
    assert b.pending() == 3 and b.dropped == 2
    assert b.recv() == b"\x02"
    b.close()
    a.send(b"x")
    assert a.dropped == 1 and b.recv() is None


@pytest.mark.parametrize("host", LOOPBACKS)
def test_udp_round_trip(host):
    a, b = udp_pair(host)
    try:
        assert isinstance(a, DatagramTransport)
        assert a.recv() is None  # non-blocking
        a.send(b"ping")
        assert wait_recv(b) == b"ping"
        b.send(b"pong" * 100)
        assert wait_recv(a) == b"pong" * 100
        assert a.local_address[0] == host
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("host", LOOPBACKS)
def test_udp_drops_foreign_sources(host):
    a, b = udp_pair(host)
    stranger = UdpTransport((host, 0), peer=b.local_address)
    try:
        stranger.send(b"intruder")
        a.send(b"friend")
        assert wait_recv(b) == b"friend"
        # loopback delivers synchronously: the intruder's datagram was queued first,
        # read and dropped by the recv() that returned the friend's
        assert b.recv() is None
        assert b.foreign == 1
    finally:
        for t in (a, b, stranger):
            t.close()


def test_udp_send_to_closed_port_does_not_raise():
    a = UdpTransport(("127.0.0.1", 0))
    dead = UdpTransport(("127.0.0.1", 0))
    a.peer = dead.local_address
    dead.close()
    try:
        for _ in range(3):
            a.send(b"x")
            assert a.recv() is None  # ICMP port-unreachable is swallowed
    finally:
        a.close()


def test_udp_config_errors():
    with pytest.raises(ConfigError, match="cannot resolve"):
        UdpTransport(("no.such.host.invalid", 0))
    a = UdpTransport(("127.0.0.1", 0))
    try:
        with pytest.raises(ConfigError, match="cannot bind"):
            UdpTransport(a.local_address)
        with pytest.raises(ConfigError, match="no peer address"):
            a.send(b"x")
    finally:
        a.close()
    a.close()  # idempotent
    assert a.recv() is None


@pytest.mark.parametrize("host", LOOPBACKS)
def test_peer_channel_over_real_udp(host):
    secret = new_link_secret()
    cfg = LinkConfig(session_id=new_session_id(), mode="plain")
    a, b = udp_pair(host)
    leader = PeerChannel(a, secret=secret, config=cfg, role="leader")
    follower = PeerChannel(b, secret=secret, config=cfg, role="follower")
    try:
        for k in range(20):
            leader.send(k, {"yaw": PeerMessage(k * 0.1, -k * 0.1),
                            "pitch": PeerMessage(k * 0.2, 0.0)})
            wait_recv_channel(follower)
            follower.send(k, {"yaw": PeerMessage(1.0, 2.0), "pitch": PeerMessage(3.0, 4.0)})
            step, msgs = wait_recv_channel(leader)
            assert step == k and msgs["pitch"].tau_e == 4.0
        assert follower.receiver.accepted == 20 and leader.receiver.accepted == 20
        assert sum(leader.rejections.values()) == 0
    finally:
        leader.close()
        follower.close()


def wait_recv_channel(ch, timeout=2.0):
    got = ch.recv()
    while got is None:
        r, _, _ = select.select([ch.transport.fileno()], [], [], timeout)
        if not r:
            raise AssertionError("nothing arrived")
        got = ch.recv()
    return got
