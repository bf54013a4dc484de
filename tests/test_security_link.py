"""Link attacks on two real ``encbilat node`` processes talking UDP on loopback.

An attacker on the path (the proxy's socket, i.e. the peer's address) replays
captured packets, flips bits, truncates them and forges new ones without the link
secret; another local process sends straight to a node's port. Every datagram is
rejected and counted under its reason — ``foreign`` (not from the peer's address),
``replay``, ``mac``, ``length`` — in the heartbeats and in the record's meta, and the
loop keeps running.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

from encbilat.crypto import Group
from encbilat.link import ImpairmentConfig, ImpairmentProxy, LinkConfig, LinkSender, PacketType
from encbilat.link.packet import HEADER, HEADER_BYTES
from encbilat.link.secret import new_link_secret
from tests.node_helpers import RUN_CODE, NodePair, fresh_group_json, pair_configs

N = 5  # datagrams per attack


def test_forged_replayed_truncated_bitflipped_and_foreign_datagrams(tmp_path: Path) -> None:
    group = fresh_group_json(128)
    grp = Group.from_json(group["json"])
    cfgs = pair_configs(tmp_path, group, duration_s=90.0, watchdog_periods=30)
    host, port = cfgs["follower"]["local"].rsplit(":", 1)
    proxy = ImpairmentProxy(("127.0.0.1", 0), (host, int(port)), ImpairmentConfig(seed=1),
                            max_seconds=120)
    cfgs["leader"]["peer"] = cfgs["follower"]["peer"] = f"127.0.0.1:{proxy.address[1]}"
    leader_addr = cfgs["leader"]["local"].rsplit(":", 1)
    with proxy, NodePair(cfgs, tmp_path) as pair:
        leader, _follower = pair.nodes()
        for node in pair.nodes():
            node.wait_step(100, timeout=30)
        # Genuine follower → leader data packets, as an on-path attacker captures them.
        captured = [d for d in proxy.taps["backward"] if d[1] == PacketType.DATA][-N:]
        assert len(captured) == N
        _, _, sid, _, seq, step, epoch = HEADER.unpack_from(captured[-1], 0)
        forger = LinkSender(new_link_secret(), LinkConfig(session_id=sid, mode="encrypted",
                                                          group=grp), "follower",
                            first_seq=seq + 1000)
        attacks = {
            "replay": list(captured),
            "mac": [_flip(d, len(d) // 2) for d in captured]
            + [forger.pack_heartbeat(step + 5, epoch=epoch) for _ in range(N)],
            "length": [d[:-1] for d in captured[:3]] + [d[:HEADER_BYTES] for d in captured[:2]],
        }
        before = leader.latest_heartbeat()["link"]
        for datagrams in attacks.values():
            for d in datagrams:
                proxy.inject(d, to="client")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stray:
            for d in [*captured, b"\x00" * 8, b""]:
                stray.sendto(d, (leader_addr[0], int(leader_addr[1])))
        expected = {"replay": len(attacks["replay"]), "mac": len(attacks["mac"]),
                    "length": len(attacks["length"]), "foreign": N + 2}

        def settled(link: dict) -> bool:
            # Every attack datagram was counted and genuine traffic went on after them
            # (polled on heartbeats: no assumption about this machine's speed).
            d = {k: link[k] - before.get(k, 0) for k in link}
            return all(d[k] >= v for k, v in expected.items()) and d["accepted"] > 20

        deadline = time.monotonic() + 60
        after = leader.latest_heartbeat()["link"]
        while not settled(after) and time.monotonic() < deadline:
            after = leader.latest_heartbeat()["link"]
        pair.send_both({"cmd": "stop"})
        lrec, frec = pair.wait_done(30)
    delta = {k: after[k] - before.get(k, 0) for k in after}
    # Exactly the attack datagrams were rejected, each under its reason; the foreign
    # ones are dropped before the MAC check but counted.
    assert {k: delta[k] for k in expected} == expected, delta
    assert delta["accepted"] > 20, delta  # the genuine traffic went on
    assert lrec.meta["link"]["foreign"] == N + 2  # and the record says so
    for rec in (lrec, frec):
        assert (rec["safety_state"] == RUN_CODE).all()  # no datagram disturbed the loop
        assert not [e for e in rec.meta["events"] if e["kind"] in ("fault", "safe_hold")]


def _flip(datagram: bytes, index: int) -> bytes:
    b = bytearray(datagram)
    b[index] ^= 0x10
    return bytes(b)
