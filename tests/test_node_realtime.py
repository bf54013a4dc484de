"""Issue 4 acceptance: two real-time node processes over real UDP on loopback.

Each test starts a leader and a follower process (``encbilat node ... --supervised``,
safe-128 shared by ``{"json": ...}``, T = 10 ms, SCHED_FIFO when available), drives
them over their JSON-lines channel as the lab server does, and checks their records.
Assertions use the seed's free-motion bounds (±1° yaw, ±2° pitch) and step counts,
never tighter timing.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from encbilat.crypto import Group
from encbilat.link import (
    HEADER_BYTES,
    TAG_BYTES,
    ImpairmentConfig,
    ImpairmentProxy,
    LinkConfig,
    LinkReceiver,
    LinkSender,
    PacketType,
)
from encbilat.link.packet import HEADER
from tests.node_helpers import (
    BOUND_DEG,
    ESTOP_CODE,
    HOLD_CODE,
    RUN_CODE,
    NodePair,
    assert_completed,
    fresh_group_json,
    pair_configs,
    realtime_mask,
    tracking_error_deg,
    wall_times,
)

PRIO = 10  # SCHED_FIFO priority of the step loops (the machine is shared and loaded)


@pytest.fixture(scope="module")
def group() -> dict:
    return fresh_group_json(128)


def _proxy_pair(tmp: Path, group: dict, **kw: object) -> tuple[dict, ImpairmentProxy]:
    """Configs whose nodes both talk to a proxy (leader = client, follower = server)."""
    cfgs = pair_configs(tmp, group, realtime_priority=PRIO, **kw)
    host, port = cfgs["follower"]["local"].rsplit(":", 1)
    proxy = ImpairmentProxy(("127.0.0.1", 0), (host, int(port)), ImpairmentConfig(seed=1),
                            max_seconds=120)
    paddr = f"127.0.0.1:{proxy.address[1]}"
    cfgs["leader"]["peer"] = paddr
    cfgs["follower"]["peer"] = paddr
    return cfgs, proxy


def assert_tracks(leader: Any, follower: Any, *, min_steps: int = 100) -> dict:
    """Free-motion bounds on the steps that ran in real time; loosely on all steps."""
    mask = realtime_mask(leader, follower)
    assert mask.sum() >= min_steps, f"only {mask.sum()} real-time steps (machine stalls)"
    err = tracking_error_deg(leader, follower, mask)
    for ax, bound in BOUND_DEG.items():
        assert err[ax] <= bound, (ax, err, int(mask.sum()))
    # Even across stalls the loop stays stable (no runaway).
    err_all = tracking_error_deg(leader, follower)
    assert max(err_all.values()) < 15.0, err_all
    return err


def _summed(*stats: dict) -> dict:
    out: dict = {}
    for s in stats:
        for k, v in s.items():
            out[k] = out.get(k, 0) + v
    return out


def test_loopback_free_motion_tracks_within_bounds(tmp_path: Path, group: dict) -> None:
    cfgs = pair_configs(tmp_path, group, duration_s=4.0, realtime_priority=PRIO)
    with NodePair(cfgs, tmp_path) as pair:
        leader, follower = pair.wait_done(40)
    # Every period of the 4 s is accounted for: run and recorded in order, or skipped
    # after a stall of the machine (counted, and then also a deadline miss).
    assert_completed(leader, follower, 400)
    for rec in (leader, follower):
        skipped = rec.meta["counters"].get("skipped_periods", 0)
        assert skipped <= rec.meta["counters"].get("deadline_misses", 0)
        assert rec.meta["config"]["local"][0] == "127.0.0.1"  # bound where configured
    assert_tracks(leader, follower, min_steps=150)
    for rec in (leader, follower):
        assert (rec["safety_state"] == RUN_CODE).all()
        link = rec.meta["link"]
        assert link["accepted"] >= 250
        assert sum(v for k, v in link.items() if k != "accepted") == 0, link
        # Encrypted: δ (plaintext shadow − decrypted current) is quantization-sized.
        delta = np.concatenate([rec["delta_yaw"], rec["delta_pitch"]])
        delta = delta[np.isfinite(delta)]
        assert delta.size > 400 and np.abs(delta).max() < 1e-9


def test_impairment_proxy_rejections_are_counted(tmp_path: Path, group: dict) -> None:
    grp = Group.from_json(group["json"])
    # A 300 ms watchdog: a ~100 ms VM stall (steal time) must not hold the loop here.
    cfgs, proxy = _proxy_pair(tmp_path, group, duration_s=40.0, watchdog_periods=30)
    phases = [  # name, impairment, expected reason (link) or node counter
        ("bitflip", {"bitflip": 0.25}, "mac"),
        ("scale_c2", {"scale_c2": 0.25, "group": grp}, "mac"),
        ("replayed", {"replay": 0.25}, "replay"),
        ("forged", {"forge": 0.25}, "mac"),
        ("reordered", {"reorder": 0.2, "reorder_depth": 2}, "out_of_order_data"),
        ("duplicated", {"duplicate": 0.25}, "replay"),
        ("stale", {"reorder": 0.1, "reorder_depth": 45}, "stale"),
    ]
    results = {}
    with proxy, NodePair(cfgs, tmp_path) as pair:
        for node in pair.nodes():
            node.wait_step(100, timeout=20)

        def snapshot() -> tuple[dict, dict]:
            hb = [n.latest_heartbeat() for n in pair.nodes()]
            return _summed(*(h["link"] for h in hb)), _summed(*(h["counters"] for h in hb))

        link0, cnt0 = snapshot()
        for i, (name, opts, _) in enumerate(phases):
            proxy.reconfigure(ImpairmentConfig(seed=10 + i, **opts))
            time.sleep(0.6)
            fwd, bwd = proxy.reconfigure(ImpairmentConfig(seed=50 + i))
            time.sleep(0.35)  # everything in flight arrives; a heartbeat reports it
            link1, cnt1 = snapshot()
            events = _summed(dict(fwd.events), dict(bwd.events))
            dlink = {k: link1[k] - link0.get(k, 0) for k in link1}
            dcnt = {k: cnt1.get(k, 0) - cnt0.get(k, 0) for k in set(cnt1) | set(cnt0)}
            results[name] = (events, dlink, dcnt)
            link0, cnt0 = link1, cnt1
        pair.send_both({"cmd": "stop"})
        leader, follower = pair.wait_done(20)

    rejected = ("length", "version", "type", "session", "mac", "role", "replay", "stale",
                "ciphertext", "epoch")
    for name, _, reason in phases:
        events, dlink, dcnt = results[name]
        expected_zero = [r for r in rejected if r != reason]
        assert all(dlink[r] == 0 for r in expected_zero), (name, dlink)
        assert dlink["accepted"] > 50, (name, dlink)  # the loop kept running
        if name in ("bitflip", "scale_c2", "forged", "replayed", "duplicated"):
            # One impaired datagram, one rejection with the right reason.
            assert events[name] >= 3, (name, events)
            assert dlink[reason] == events[name], (name, events, dlink)
        elif name == "reordered":
            # Late but within the window and fresh: the link accepts it, the node sees
            # it is older than the newest data it used and ignores it.
            assert 1 <= dcnt[reason] <= events["reordered"], (name, events, dcnt)
        else:  # stale: held back 45 packets > stale_steps (30), < replay window (64)
            assert 1 <= dlink[reason] <= events["reordered"], (name, events, dlink)
    for rec in (leader, follower):
        assert (rec["safety_state"] == RUN_CODE).all()  # never held, never faulted
        assert not [e for e in rec.meta["events"] if e["kind"] in ("fault", "safe_hold")]
    final = _summed(leader.meta["link"], follower.meta["link"])
    for reason in ("mac", "replay", "stale"):
        assert final[reason] == sum(results[n][1][reason] for n, _, _ in phases) > 0
    assert final["ciphertext"] == final["epoch"] == 0


def test_link_cut_holds_until_resume(tmp_path: Path, group: dict) -> None:
    # A slower operator (±10°/±8°): after the hold the error must stay within the
    # controller's signal bounds, or the resumed loop faults on ė (see the report).
    cfgs, proxy = _proxy_pair(tmp_path, group, duration_s=30.0, overrides={
        "yaw_amplitude_deg": 10.0, "pitch_amplitude_deg": 8.0})
    wd = 10
    with proxy, NodePair(cfgs, tmp_path) as pair:
        for node in pair.nodes():
            node.wait_step(150, timeout=20)
        # A stall of this shared machine may already have held the pair before the cut
        # (the watchdog doing its job); resume it first, so the hold under test is the cut's.
        for _ in range(5):
            if all(len(n.events("safe_hold")) <= len(n.events("resume")) for n in pair.nodes()):
                break
            pair.send_both({"cmd": "resume"})
            time.sleep(0.5)
        holds_before = {n.role: len(n.events("safe_hold")) for n in pair.nodes()}
        proxy.cut.set()
        t_cut = time.monotonic()
        deadline = time.monotonic() + 5
        while any(len(n.events("safe_hold")) <= holds_before[n.role] for n in pair.nodes()):
            assert time.monotonic() < deadline, "no safe hold within 5 s of the cut"
            time.sleep(0.02)
        time.sleep(max(0.0, 1.0 - (time.monotonic() - t_cut)))
        proxy.cut.clear()
        t_restore = time.monotonic()
        time.sleep(0.5)
        assert not [e for n in pair.nodes() for e in n.events("resume")]
        t_resume = time.monotonic()
        pair.send_both({"cmd": "resume"})
        for node in pair.nodes():
            node.wait_event("resume", timeout=5)
        time.sleep(2.0)
        pair.send_both({"cmd": "stop"})
        leader, follower = pair.wait_done(20)

    for rec in (leader, follower):
        state = rec["safety_state"]
        tw = wall_times(rec)
        steps = np.asarray(rec["step"], np.int64)
        assert state[tw < t_cut][-1] == RUN_CODE, rec.role  # running when the link was cut
        held = np.flatnonzero((state == HOLD_CODE) & (tw >= t_cut))
        assert held.size, rec.role
        h = held[0]
        fresh_before = np.flatnonzero(rec["stale_input"][:h] == 0)
        # SAFE_HOLD within the watchdog: the last fresh peer input, wd periods of
        # silence, the fault between periods, held from the next step.
        assert h - fresh_before[-1] <= wd + 2, (rec.role, h, fresh_before[-1])
        # Held without interruption until the resume command, also after the link
        # came back (t_restore): nothing resumes by itself.
        until = (tw >= tw[h]) & (tw < t_resume)
        assert (state[until] == HOLD_CODE).all()
        assert ((tw > t_restore) & (tw < t_resume) & (state == HOLD_CODE)).sum() >= 10
        r = np.flatnonzero((state == RUN_CODE) & (np.arange(len(state)) > h))
        assert r.size >= 100, rec.role  # the trial continued after resume
        # The resume sticks: a later hold only ever comes from the watchdog's own rule
        # (at least wd periods without fresh peer input: a stall of this shared machine),
        # never from the resume itself.
        after = np.arange(len(state)) >= r[0]
        onsets = np.flatnonzero(after[1:] & (state[1:] != RUN_CODE) & (state[:-1] == RUN_CODE)) + 1
        for k in onsets:
            assert state[k] == HOLD_CODE, (rec.role, k, state[k])
            fresh = np.flatnonzero(rec["stale_input"][:k] == 0)
            assert steps[k] - steps[fresh[-1]] >= wd, (rec.role, k, steps[k], steps[fresh[-1]])
        if rec.role == "follower":
            seg = slice(h, r[0])
            for ax in ("yaw", "pitch"):
                drift = np.degrees(np.abs(rec[f"theta_{ax}"][seg] - rec[f"theta_{ax}"][h]))
                assert drift.max() < 0.5, (ax, drift.max())
    # After resume both exchange data again. How many periods arrive late depends on
    # this machine (the proxy runs in the test process, unprivileged, so on a loaded
    # host it forwards late); what the link guarantees is that fresh inputs keep
    # coming once the pair runs again.
    for rec in (leader, follower):
        state, stale = rec["safety_state"], rec["stale_input"]
        h = np.flatnonzero((state == HOLD_CODE) & (wall_times(rec) >= t_cut))[0]
        after = np.flatnonzero((state == RUN_CODE) & (np.arange(len(state)) > h))
        assert after.size and (stale[after] == 0).sum() >= 20, rec.role


def test_rotation_mid_run_and_old_epoch_rejected(tmp_path: Path, group: dict) -> None:
    grp = Group.from_json(group["json"])
    cfgs, proxy = _proxy_pair(tmp_path, group, duration_s=30.0, watchdog_periods=30)
    with proxy, NodePair(cfgs, tmp_path) as pair:
        leader, follower = pair.nodes()
        for node in pair.nodes():
            node.wait_step(120, timeout=20)
        # An old-epoch (0) data packet from the follower to the leader, as captured.
        old = next(d for d in reversed(proxy.taps["backward"]) if d[1] == PacketType.DATA)
        assert HEADER.unpack_from(old, 0)[6] == 0
        leader.send({"cmd": "rotate"})
        for kind in ("key_rotation_started", "key_announced", "key_switched", "key_retired"):
            leader.wait_event(kind, timeout=10)
        follower.wait_event("peer_key", timeout=5)
        time.sleep(0.2)
        # After the grace window: a FRESH, correctly MACed data packet (new sequence
        # number, current step, valid ciphertexts) under the retired epoch 0 — only
        # the epoch check can reject it.
        cur = next(d for d in reversed(proxy.taps["backward"]) if d[1] == PacketType.DATA)
        _, _, sid, _, seq, step, epoch = HEADER.unpack_from(cur, 0)
        assert epoch == 1  # the follower already encrypts under the new key
        link_cfg = LinkConfig(session_id=sid, mode="encrypted", group=grp, max_age_steps=30)
        forger = LinkSender(pair.secret, link_cfg, "follower", first_seq=seq + 20)
        body = old[HEADER_BYTES:-TAG_BYTES]
        crafted = [forger.pack_raw(PacketType.DATA, body, step=step + 1, epoch=0)
                   for _ in range(3)]
        # Control: the same bytes are accepted by a receiver that still takes epoch 0.
        check = LinkReceiver(pair.secret, link_cfg, "leader", valid_epochs={0})
        assert check.accept(crafted[0]) is not None
        check1 = LinkReceiver(pair.secret, link_cfg, "leader", valid_epochs={1})
        assert check1.accept(crafted[1]) is None and check1.rejections["epoch"] == 1
        before = leader.latest_heartbeat()["link"]["epoch"]
        for d in crafted:
            proxy.inject(d, to="client")
        time.sleep(0.3)
        after = leader.latest_heartbeat()["link"]
        time.sleep(0.5)
        pair.send_both({"cmd": "stop"})
        lrec, frec = pair.wait_done(20)
    assert after["epoch"] - before == 3
    for rec in (lrec, frec):
        assert (rec["safety_state"] == RUN_CODE).all()
        assert not [e for e in rec.meta["events"] if e["kind"] in ("fault", "safe_hold",
                                                                   "key_rotation_failed")]
    assert set(np.unique(lrec["key_epoch"])) == {0, 1}
    assert lrec["key_epoch"][-1] == 1
    kinds = [e["kind"] for e in lrec.meta["events"]]
    assert kinds.index("key_announced") < kinds.index("key_switched") < \
        kinds.index("key_retired")
    assert [k["epoch"] for k in lrec.meta["keys"]] == [0, 1]
    assert lrec.meta["keys"][0]["retired"] is not None
    assert_tracks(lrec, frec)


def test_estop_zero_current_from_next_period(tmp_path: Path, group: dict) -> None:
    cfgs = pair_configs(tmp_path, group, duration_s=30.0, realtime_priority=PRIO,
                        watchdog_periods=30)
    with NodePair(cfgs, tmp_path) as pair:
        for node in pair.nodes():
            node.wait_step(120, timeout=20)
        pair.follower.send({"cmd": "estop"})
        ev = pair.follower.wait_event("estop", timeout=5)
        time.sleep(0.5)
        pair.send_both({"cmd": "stop"})
        _, follower = pair.wait_done(20)
    pre = follower.meta["preroll_steps"]
    # The step at which the node took the command (its own event log; the channel
    # event is sent a little later, between periods).
    k_cmd = min(e["step"] for e in follower.meta["events"] if e["kind"] == "estop")
    assert k_cmd <= ev["step"]
    s = k_cmd - pre  # record step of the command
    steps = follower["step"]
    after = steps > s
    assert after.sum() >= 20
    assert (follower["i_yaw"][after] == 0).all() and (follower["i_pitch"][after] == 0).all()
    assert (follower["safety_state"][after] == ESTOP_CODE).all()
    assert np.abs(follower["i_yaw"][steps < s]).max() > 0  # it was driving before
