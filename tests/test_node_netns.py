"""Issue 4 acceptance: a real two-host run, each node in its own network namespace.

Two namespaces joined by a veth pair (addresses from a private /30 that exists only
inside them, no default route), one ``encbilat node ... --supervised`` process in each
(``ip netns exec NS python -m encbilat.cli node ...``), bound to its namespace address,
safe-128 encrypted, T = 10 ms, free-motion. The assertions are those of the loopback
test (free-motion bounds on the steps that ran in real time, step counts, link stats)
plus where the traffic went: each node's socket is bound to its own namespace address,
its datagrams crossed the veth, and the namespaces have no route anywhere else.

Needs root and iproute2 (``ip``); CI runs as root and ``scripts/test.sh`` installs
iproute2. Without them the test FAILS (it is an acceptance test, not an optional one).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.node_helpers import (
    BOUND_DEG,
    NodePair,
    assert_completed,
    assert_never_faulted,
    fresh_group_json,
    pair_configs,
    realtime_mask,
    run,
    tracking_error_deg,
)

PRIO = 10  # SCHED_FIFO priority of the step loops, as in the loopback test
PORT = 47301  # any port: each namespace has its own port space


@dataclass(frozen=True)
class NetnsPair:
    """Two namespaces joined by a veth pair; ``ns[i]`` owns ``dev[i]`` with ``addr[i]``."""

    ns: tuple[str, str]
    dev: tuple[str, str]
    addr: tuple[str, str]


def _ip(*args: str) -> str:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} failed ({res.returncode}): "
                           f"{res.stderr.strip()}")
    return res.stdout


def _kill_leftovers(ns: str) -> None:
    """Kill processes still inside one of OUR namespaces (only ones this test started)."""
    res = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True,
                         timeout=10)
    for pid in res.stdout.split():
        with contextlib.suppress(ProcessLookupError, ValueError, PermissionError):
            os.kill(int(pid), 9)


@pytest.fixture
def netns() -> Iterator[NetnsPair]:
    """Create the namespaces and the veth; delete them afterwards, even on failure."""
    missing = []
    if os.geteuid() != 0:
        missing.append(f"root (running as uid {os.geteuid()})")
    if shutil.which("ip") is None:
        missing.append("iproute2's `ip` on PATH")
    if missing:
        pytest.fail("the two-namespace node test needs " + " and ".join(missing)
                    + "; fix: run the suite as root via scripts/test.sh (it installs "
                    "iproute2), e.g. in CI", pytrace=False)
    tag = f"{os.getpid()}-{secrets.token_hex(3)}"
    ns = (f"encb-{tag}-a", f"encb-{tag}-b")
    short = secrets.token_hex(4)  # interface names are at most 15 characters
    dev = (f"eb{short}a", f"eb{short}b")
    third = secrets.randbelow(256)
    base = 4 * secrets.randbelow(64)
    addr = (f"10.231.{third}.{base + 1}", f"10.231.{third}.{base + 2}")
    created: list[str] = []
    try:
        for name in ns:
            run(["ip", "netns", "add", name])
            created.append(name)
        # Both ends are created directly inside their namespaces: nothing of this pair
        # ever exists in the host's namespace.
        run(["ip", "link", "add", dev[0], "netns", ns[0], "type", "veth",
             "peer", "name", dev[1], "netns", ns[1]])
        for name, d, a in zip(ns, dev, addr, strict=True):
            run(["ip", "-n", name, "addr", "add", f"{a}/30", "dev", d])
            run(["ip", "-n", name, "link", "set", "lo", "up"])
            run(["ip", "-n", name, "link", "set", d, "up"])
        yield NetnsPair(ns=ns, dev=dev, addr=addr)
    finally:
        for name in created:
            _kill_leftovers(name)
            # Deleting a namespace also deletes the veth end inside it.
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                              timeout=10).stdout
        assert not any(name in left for name in created), left


def _udp_bound(ns: str, pid: int) -> list[str]:
    """Local addresses of the UDP sockets of process ``pid`` inside namespace ``ns``."""
    out = _ip("netns", "exec", ns, "ss", "-H", "-u", "-a", "-n", "-p")
    return [line.split()[3] for line in out.splitlines() if f"pid={pid}," in line]


def _veth_packets(ns: str, dev: str) -> tuple[int, int]:
    """(rx, tx) packet counters of one veth end."""
    info = json.loads(_ip("-n", ns, "-s", "-j", "link", "show", "dev", dev))[0]
    st = info["stats64"]
    return int(st["rx"]["packets"]), int(st["tx"]["packets"])


def test_two_namespaces_free_motion(tmp_path: Path, netns: NetnsPair) -> None:
    ns_l, ns_f = netns.ns
    a_l, a_f = netns.addr
    # Isolation: only lo and the veth end, only the /30 and no default route.
    for name, dev in zip(netns.ns, netns.dev, strict=True):
        links = {ln["ifname"] for ln in json.loads(_ip("-n", name, "-j", "link", "show"))}
        assert links == {"lo", dev}, (name, links)
        v4 = {(ln["ifname"], f"{a['local']}/{a['prefixlen']}")
              for ln in json.loads(_ip("-n", name, "-4", "-j", "addr", "show"))
              for a in ln["addr_info"]}
        assert v4 == {("lo", "127.0.0.1/8"), (dev, f"{netns.addr[netns.ns.index(name)]}/30")}, v4
        assert _ip("-n", name, "route", "show", "default").strip() == "", name
        for outside in ("1.1.1.1", "10.0.0.1", "192.168.1.1"):
            res = subprocess.run(["ip", "-n", name, "route", "get", outside],
                                 capture_output=True, text=True, timeout=10)
            assert res.returncode != 0 and "unreachable" in res.stderr.lower(), \
                (name, outside, res.stdout, res.stderr)
    rx0 = {name: _veth_packets(name, dev) for name, dev in zip(netns.ns, netns.dev,
                                                                strict=True)}

    group = fresh_group_json(128)
    # A 300 ms watchdog: a ~100 ms VM stall (steal time) must not hold the loop here.
    cfgs = pair_configs(tmp_path, group, duration_s=4.0, realtime_priority=PRIO,
                        watchdog_periods=30,
                        leader_local=f"{a_l}:{PORT}", follower_local=f"{a_f}:{PORT}")
    assert cfgs["leader"]["peer"] == f"{a_f}:{PORT}"
    assert cfgs["follower"]["peer"] == f"{a_l}:{PORT}"
    prefixes = {"leader": ("ip", "netns", "exec", ns_l),
                "follower": ("ip", "netns", "exec", ns_f)}
    bound: dict[str, list[str]] = {}
    with NodePair(cfgs, tmp_path, prefixes=prefixes) as pair:
        for node in pair.nodes():
            node.wait_event("handshake", timeout=20)
        for node, name in zip(pair.nodes(), (ns_l, ns_f), strict=True):
            hello = node.wait_for(lambda m: m.get("type") == "hello", 5, "hello")
            # `ip netns exec` execs the node: the process we started IS the node.
            assert hello["pid"] == node.proc.pid
            bound[node.role] = _udp_bound(name, node.proc.pid)
        leader, follower = pair.wait_done(40)

    # Each node's socket was bound to its namespace address (not 0.0.0.0, not lo).
    assert bound == {"leader": [f"{a_l}:{PORT}"], "follower": [f"{a_f}:{PORT}"]}, bound
    written = {r: json.loads((tmp_path / f"{r}.json").read_text())["local"]
               for r in ("leader", "follower")}
    assert written == {"leader": f"{a_l}:{PORT}", "follower": f"{a_f}:{PORT}"}

    assert_completed(leader, follower, 400)
    assert_never_faulted(leader, follower)
    mask = realtime_mask(leader, follower)
    assert mask.sum() >= 150, f"only {mask.sum()} real-time steps (machine stalls)"
    err = tracking_error_deg(leader, follower, mask)
    for ax, bound_deg in BOUND_DEG.items():
        assert err[ax] <= bound_deg, (ax, err, int(mask.sum()))
    err_all = tracking_error_deg(leader, follower)
    assert max(err_all.values()) < 15.0, err_all

    for rec in (leader, follower):
        assert rec.meta["config"]["mode"] == "encrypted"
        link = rec.meta["link"]
        # The transport takes datagrams only from the configured peer address (the
        # other namespace's), so every accepted packet came from there.
        assert link["accepted"] >= 250, link
        assert sum(v for k, v in link.items() if k != "accepted") == 0, link
        delta = np.concatenate([rec["delta_yaw"], rec["delta_pitch"]])
        delta = delta[np.isfinite(delta)]
        assert delta.size > 400 and np.abs(delta).max() < 1e-9

    # The datagrams crossed the veth: each end received at least what its node accepted
    # and sent at least what the other node accepted.
    acc = {ns_l: leader.meta["link"]["accepted"], ns_f: follower.meta["link"]["accepted"]}
    other = {ns_l: ns_f, ns_f: ns_l}
    for name, dev in zip(netns.ns, netns.dev, strict=True):
        rx, tx = _veth_packets(name, dev)
        assert rx - rx0[name][0] >= acc[name], (name, rx, rx0[name], acc)
        assert tx - rx0[name][1] >= acc[other[name]], (name, tx, rx0[name], acc)
