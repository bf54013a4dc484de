"""Issue 9: key rotations during a real-time pair at ffdhe2048, without a hold.

Two node processes over real UDP on loopback (ffdhe2048, T = 10 ms). The leader
rotates, then the follower, then both at once. The new key's tables and Enc(Φ)
and the peer's new key table are built in slack slices on the loop thread. The
test checks the protocol's outcome, not timing: no SAFE_HOLD or fault, both
epochs advance, the decoded currents agree with the plaintext shadow controller
on every step (a wrong key or mask would decode to garbage, not to a slightly
different value), and the randomizer pools are counted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.node_helpers import RUN_CODE, NodePair, pair_configs

PRIO = 10


def test_two_rotations_at_ffdhe2048_no_hold(tmp_path: Path) -> None:
    cfgs = pair_configs(tmp_path, "ffdhe2048", duration_s=40.0, realtime_priority=PRIO,
                        watchdog_periods=30)
    with NodePair(cfgs, tmp_path) as pair:
        leader, follower = pair.nodes()
        for node in pair.nodes():
            node.wait_step(150, timeout=60)
        leader.send({"cmd": "rotate"})
        for kind in ("key_rotation_started", "key_announced", "key_switched", "key_retired"):
            leader.wait_event(kind, timeout=30)
        follower.wait_event("peer_key_in_use", timeout=30)
        follower.send({"cmd": "rotate"})
        for kind in ("key_rotation_started", "key_announced", "key_switched", "key_retired"):
            follower.wait_event(kind, timeout=30)
        leader.wait_event("peer_key_in_use", timeout=30)
        # then both at once (the console's "both"): each builds its new key and the
        # other's new key table in the same periods
        pair.send_both({"cmd": "rotate"})
        for node in pair.nodes():
            node.wait_for(lambda m: m.get("kind") == "key_retired"
                          and "epoch 1 " in str(m.get("detail")), 30, "second retirement")
        step = leader.latest_heartbeat(timeout=10)["step"]
        leader.wait_step(step + 100, timeout=30)
        pair.send_both({"cmd": "stop"})
        lrec, frec = pair.wait_done(60)
    for rec in (lrec, frec):
        kinds = [e["kind"] for e in rec.meta["events"]]
        bad = [e for e in rec.meta["events"] if e["kind"] in ("safe_hold", "fault")]
        assert not bad, (rec.role, bad)
        assert "key_rotation_failed" not in kinds and "peer_key_failed" not in kinds
        assert (rec["safety_state"] == RUN_CODE).all()
        assert set(np.unique(rec["key_epoch"])) == {0, 1, 2}
        assert rec["key_epoch"][-1] == 2
        # decoded = plaintext Φ ξ up to the encoding's quantization (γ = 1e16), on every
        # step, including those around both switches
        running = np.asarray(rec["safety_state"]) == RUN_CODE
        for ax in ("yaw", "pitch"):
            d = np.asarray(rec[f"delta_{ax}"])[running]
            d = d[np.isfinite(d)]
            assert d.size > 100 and np.max(np.abs(d)) < 1e-9, (ax, np.max(np.abs(d)))
        stats = rec.meta["rt_stats"]
        assert stats["periods"] >= len(rec)  # recorded steps + the pre-roll
        assert stats["phase_ns"]["rotation"] > 0  # the builds ran as slack slices
        assert 0 < stats["cpu_fraction"] <= 2.0
        assert rec.meta["counters"].get("pool_misses", 0) == stats["pool_misses"]
    # each node's own key went 0 → 1 → 2 and the old ones were retired
    for rec in (lrec, frec):
        assert [k["epoch"] for k in rec.meta["keys"]] == [0, 1, 2]
        assert all(k["retired"] is not None for k in rec.meta["keys"][:2])
