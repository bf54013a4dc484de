"""Resume after an e-stop: the follower re-synchronizes to the leader at a bounded speed.

Two real node processes over UDP on loopback (as tests/test_node_realtime.py). The
e-stop zeroes the currents while the simulated operator keeps moving the leader, so the
arms are apart at the resume; the follower must then move back at no more than the
documented :data:`encbilat.node.resync.RESYNC_MAX_SPEED_DEG_S`, reach the leader, and
bilateral control must restart (both sides exchange data again).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

from encbilat.node.resync import (
    RESYNC_ARM_TOLERANCE_DEG,
    RESYNC_CRUISE_FRACTION,
    RESYNC_MAX_SPEED_DEG_S,
    ResyncRamp,
)
from tests.node_helpers import (
    ESTOP_CODE,
    RUN_CODE,
    NodePair,
    fresh_group_json,
    pair_configs,
    wall_times,
)


@pytest.fixture(scope="module")
def group() -> dict:
    return fresh_group_json(128)


def test_ramp_profile_respects_speed_and_reaches_the_goal() -> None:
    T = 0.01
    ramp = ResyncRamp(T)
    x = np.array([0.0, 0.3])
    goal = np.radians([25.0, -10.0])
    xs = [x]
    for _ in range(2000):
        x = ramp.step(goal, theta=x)  # an arm that follows its target exactly
        xs.append(x)
        if ramp.done:
            break
    assert ramp.done
    v = np.abs(np.diff(np.array(xs), axis=0)) / T
    assert np.degrees(v.max()) <= RESYNC_MAX_SPEED_DEG_S * RESYNC_CRUISE_FRACTION + 1e-9
    np.testing.assert_allclose(xs[-1], goal, atol=np.radians(0.5))
    # an arm that lags far behind keeps the ramp from finishing
    lagging = ResyncRamp(T)
    for _ in range(500):
        lagging.step(goal, theta=[0.0, 0.3])
    assert not lagging.done
    with pytest.raises(ValueError):
        ResyncRamp(0.0)


def test_follower_resyncs_under_the_speed_limit(tmp_path: Path, group: dict) -> None:
    # the preset operator (±30° yaw at 0.25 Hz: up to 47 °/s) keeps moving meanwhile
    cfgs = pair_configs(tmp_path, group, duration_s=40.0, realtime_priority=10)
    with NodePair(cfgs, tmp_path) as pair:
        for node in pair.nodes():
            node.wait_step(150, timeout=30)
        pair.send_both({"cmd": "estop"})
        for node in pair.nodes():
            node.wait_event("estop", timeout=5)
        time.sleep(1.5)  # currents zero: the follower sags, the operator moves the leader
        t_resume = time.monotonic()
        pair.send_both({"cmd": "resume"})
        pair.follower.wait_event("resynced", timeout=30)
        time.sleep(2.0)
        pair.send_both({"cmd": "stop"})
        leader, follower = pair.wait_done(30)

    tl, tf = wall_times(leader), wall_times(follower)
    st = follower["safety_state"]
    est = np.flatnonzero(st == ESTOP_CODE)
    assert est.size
    after = np.flatnonzero((st == RUN_CODE) & (np.arange(len(st)) > est[-1]))
    assert after.size > 100
    r0 = after[0]
    assert tf[r0] >= t_resume - 0.05
    ev = [e for e in follower.meta["events"] if e["kind"] == "resynced"]
    assert len(ev) == 1
    rec_step = int(re.search(r"record step (\d+)", ev[0]["detail"]).group(1))
    r1 = int(np.searchsorted(follower["step"], rec_step))
    assert r0 < r1 < len(st)
    # the arms really were apart at the resume (else the test shows nothing)
    lead_at = {ax: np.interp(tf[r0], tl, leader[f"theta_{ax}"]) for ax in ("yaw", "pitch")}
    gap = max(abs(np.degrees(lead_at[ax] - follower[f"theta_{ax}"][r0])) for ax in lead_at)
    assert gap > 3.0, gap
    # the documented speed limit holds over the whole re-synchronization
    for ax in ("yaw", "pitch"):
        w = np.degrees(np.abs(follower[f"omega_{ax}"][r0:r1 + 1]))
        assert np.nanmax(w) < RESYNC_MAX_SPEED_DEG_S, (ax, np.nanmax(w))
    # at the end of it the follower is at the leader, and bilateral control is back:
    # both exchange data again (the leader got fresh inputs once the follower restarted)
    for ax in ("yaw", "pitch"):
        lead = np.interp(tf[r1], tl, leader[f"theta_{ax}"])
        # (+0.5°: the leader's angle here is interpolated on wall time, the node saw it
        # one packet later)
        gap_end = abs(np.degrees(lead - follower[f"theta_{ax}"][r1]))
        assert gap_end <= RESYNC_ARM_TOLERANCE_DEG + 0.5, (ax, gap_end)
    tail_l = np.flatnonzero(tl > tf[r1] + 0.5)
    assert tail_l.size > 50 and leader["stale_input"][tail_l].mean() < 0.5
    assert (follower["safety_state"][r0:] == RUN_CODE).all()
