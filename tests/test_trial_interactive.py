"""The ``interactive`` preset: the leader's hand follows a target set from outside."""

from __future__ import annotations

import math

from encbilat.trial import TrialConfig, get_scenario, run_trial
from encbilat.trial.nodescene import make_sim_arm


def test_interactive_preset_holds_still_until_a_target_is_set() -> None:
    sc = get_scenario("interactive")
    assert sc.trajectory == "interactive" and sc.environment == "soft"
    res = run_trial(TrialConfig(scenario="interactive", mode="plain", duration_s=1.0))
    m = res.metrics
    assert m["tracking_error_max_deg"]["yaw"] < 1.0    # the free-motion bounds
    assert m["tracking_error_max_deg"]["pitch"] < 2.0
    theta_l = res.record["theta_l_yaw"]
    assert abs(theta_l[-1] - theta_l[0]) < 0.01  # no target set: the hand holds still


def test_target_moves_the_simulated_leader() -> None:
    arm = make_sim_arm("leader", "interactive", {}, 0)
    arm.enable()
    start = arm.read_angles()
    arm.set_operator_target(0.5, math.radians(60))
    for _ in range(200):  # 2 s of plant time with zero motor current: the hand pulls
        arm.write_currents(0.0, 0.0)
        arm.advance(0.01)
    yaw, pitch = arm.read_angles()
    # The soft hand (0.08 Nm/rad) against the cable spring (0.06 Nm/rad): it settles
    # near 0.29 rad with no motor current; after 2 s it is well on its way.
    assert yaw > start[0] + 0.1
    assert pitch > start[1]      # toward 60°
    follower = make_sim_arm("follower", "interactive", {}, 0)
    assert not hasattr(follower, "_hands") or not follower._hands  # no hand on the follower
